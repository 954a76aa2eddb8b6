"""Operator settings as dataclasses: command-line flags and json5 files, validated on load.

A settings class is a frozen dataclass whose fields are declared with :func:`setting` (a help
text that states the unit) and whose ``__post_init__`` raises ``ValueError`` for bad values.
:func:`add_arguments` turns the fields into ``--flags``; :func:`load` merges a json5 file
(``--settings FILE``) with the flags given on the command line (flags win) and validates.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import types
import typing
from pathlib import Path
from typing import Any, TypeVar

import json5

T = TypeVar("T")


class ConfigError(ValueError):
    """Settings that cannot be used; the message names the field or file."""


def setting(default: Any, help: str, **kwargs: Any) -> Any:
    """A settings field with a help text (state the unit in it)."""
    if isinstance(default, list | dict | set):
        raise TypeError("use a tuple for sequence defaults (settings are frozen)")
    return dataclasses.field(default=default, metadata={"help": help, **kwargs})


def require_finite(obj: Any, *names: str, above: float | None = None,
                   at_least: float | None = None, unit: str = "") -> None:
    """Raise ValueError naming the first of ``obj``'s fields that is not finite and in range.

    For ``__post_init__`` of settings classes: ``above`` is an exclusive lower bound,
    ``at_least`` an inclusive one.
    """
    for name in names:
        value = getattr(obj, name)
        ok = isinstance(value, int | float) and math.isfinite(value)
        if ok and above is not None:
            ok = value > above
        if ok and at_least is not None:
            ok = value >= at_least
        if not ok:
            bound = f" > {above:g}" if above is not None else (
                f" >= {at_least:g}" if at_least is not None else "")
            raise ValueError(f"{name} must be finite and{bound}{unit}, got {value}")


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def _base_type(tp: Any) -> tuple[Any, bool]:
    """(inner type, optional?) of a field annotation."""
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        return args[0], True
    return tp, False


def add_arguments(parser: argparse.ArgumentParser, cls: type) -> None:
    hints = typing.get_type_hints(cls)
    group = parser.add_argument_group(f"{cls.__name__} settings")
    group.add_argument("--settings", metavar="FILE",
                       help="json5 file with these settings (flags given here override it)")
    for f in dataclasses.fields(cls):
        tp, _optional = _base_type(hints[f.name])
        text = f.metadata.get("help", "")
        default = f.default if f.default is not dataclasses.MISSING else None
        text = f"{text} (default: {default})" if default not in (None, ()) else text
        text = text.replace("%", "%%")  # argparse formats help with %
        kwargs: dict[str, Any] = {"dest": f.name, "default": argparse.SUPPRESS, "help": text}
        if tp is bool:
            group.add_argument(_flag(f.name), action=argparse.BooleanOptionalAction, **kwargs)
        elif typing.get_origin(tp) is tuple:
            item = typing.get_args(tp)[0]
            group.add_argument(_flag(f.name), nargs="*", type=item, metavar=f.name.upper(),
                               **kwargs)
        else:
            group.add_argument(_flag(f.name), type=tp, metavar=f.name.upper(), **kwargs)


def load(cls: type[T], namespace: argparse.Namespace | None = None,
         file: str | Path | None = None, **overrides: Any) -> T:
    """Build ``cls`` from a json5 file, then flags in ``namespace``, then ``overrides``."""
    values: dict[str, Any] = {}
    file = file or (getattr(namespace, "settings", None) if namespace else None)
    names = {f.name for f in dataclasses.fields(cls)}
    if file:
        values.update(_read_file(Path(file), names))
    if namespace is not None:
        values.update({k: v for k, v in vars(namespace).items() if k in names})
    values.update(overrides)
    hints = typing.get_type_hints(cls)
    for name, value in values.items():
        values[name] = _coerce(name, hints[name], value)
    try:
        return cls(**values)
    except (ValueError, TypeError) as exc:
        raise ConfigError(f"{cls.__name__}: {exc}") from None


def _read_file(path: Path, names: set[str]) -> dict[str, Any]:
    try:
        data = json5.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"settings file {path} does not exist") from None
    except ValueError as exc:
        raise ConfigError(f"settings file {path} is not valid json5: {exc}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"settings file {path} must hold a map of settings")
    unknown = sorted(set(data) - names)
    if unknown:
        raise ConfigError(f"settings file {path}: unknown setting(s) {', '.join(unknown)}; "
                          f"known: {', '.join(sorted(names))}")
    return data


def _coerce(name: str, tp: Any, value: Any) -> Any:
    inner, optional = _base_type(tp)
    if value is None:
        if optional:
            return None
        raise ConfigError(f"{name}: must be set")
    if typing.get_origin(inner) is tuple:
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{name}: expected a list, got {value!r}")
        item = typing.get_args(inner)[0]
        return tuple(_coerce(f"{name}[{i}]", item, v) for i, v in enumerate(value))
    if inner is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if inner in (int, float, str, bool) and (
            not isinstance(value, inner) or (inner is int and isinstance(value, bool))):
        raise ConfigError(f"{name}: expected {inner.__name__}, got {value!r}")
    return value


def merge_repeated_flag(argv: list[str], flag: str) -> list[str]:
    """``--cam 7 --cam 8`` -> ``--cam 7 8`` (argparse keeps only the last of repeated
    ``nargs='*'`` flags)."""
    values: list[str] = []
    rest: list[str] = []
    i, seen = 0, False
    while i < len(argv):
        arg = argv[i]
        if arg == flag:
            seen = True
            i += 1
            while i < len(argv) and not argv[i].startswith("-"):
                values.append(argv[i])
                i += 1
            continue
        if arg.startswith(flag + "="):
            seen = True
            values.append(arg.split("=", 1)[1])
        else:
            rest.append(arg)
        i += 1
    return [*rest, flag, *values] if seen else rest
