import argparse
from dataclasses import dataclass

import pytest

from relay.config import ConfigError, add_arguments, load, setting


@dataclass(frozen=True)
class Demo:
    rate_hz: float = setting(10.0, "rate (Hz)")
    cams: tuple[str, ...] = setting(("3",), "camera ids")
    name: str = setting("x", "name")
    verbose: bool = setting(False, "chatty")
    limit: int | None = setting(None, "optional limit")

    def __post_init__(self):
        if self.rate_hz <= 0:
            raise ValueError(f"rate_hz must be > 0 Hz, got {self.rate_hz}")


def parse(argv):
    p = argparse.ArgumentParser()
    add_arguments(p, Demo)
    return load(Demo, p.parse_args(argv))


def test_defaults_flags_and_file(tmp_path):
    assert parse([]) == Demo()
    assert parse(["--rate-hz", "5", "--cams", "7", "8", "--verbose"]) == Demo(
        rate_hz=5.0, cams=("7", "8"), verbose=True)
    f = tmp_path / "s.json5"
    f.write_text("{ rate_hz: 2, // comment\n name: 'file', limit: 3 }")
    assert parse(["--settings", str(f), "--name", "flag"]) == Demo(rate_hz=2.0, name="flag",
                                                                   limit=3)


def test_validation_errors_name_the_field(tmp_path):
    with pytest.raises(ConfigError, match="rate_hz must be > 0"):
        parse(["--rate-hz", "-1"])
    f = tmp_path / "s.json5"
    f.write_text("{ rat_hz: 2 }")
    with pytest.raises(ConfigError, match=r"unknown setting.*rat_hz"):
        parse(["--settings", str(f)])
    f.write_text("{ rate_hz: 'fast' }")
    with pytest.raises(ConfigError, match="rate_hz: expected float"):
        parse(["--settings", str(f)])
    f.write_text("{ rate_hz: ")
    with pytest.raises(ConfigError, match="not valid json5"):
        parse(["--settings", str(f)])
    with pytest.raises(ConfigError, match="does not exist"):
        parse(["--settings", str(tmp_path / "missing.json5")])


def test_mutable_defaults_are_refused():
    with pytest.raises(TypeError):
        setting([], "a list")
