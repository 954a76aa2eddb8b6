"""The system never reads the simulator: operators neither import it nor hear its keys."""

import ast
import dataclasses
import importlib
import inspect
from pathlib import Path

import pytest

from relay import config
from relay.fakebus import OperatorHarness
from relay.keys import Keys, touches_sim
from relay.runtime import Context

OPERATORS = Path(__file__).resolve().parents[1] / "operators"
MODULES = sorted(p for p in OPERATORS.glob("*.py") if p.name != "__init__.py")


def test_there_are_operators_to_check():
    assert len(MODULES) >= 2


@pytest.mark.parametrize("path", MODULES, ids=lambda p: p.name)
def test_operators_import_nothing_from_edge(path):
    tree = ast.parse(path.read_text())
    for node in ast.walk(tree):
        names = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            names = [node.module or ""]
        for name in names:
            assert name.split(".")[0] != "edge", f"{path.name} imports {name}"
        if isinstance(node, ast.Attribute):
            assert node.attr != "sim", f"{path.name}:{node.lineno} uses a .sim attribute"
        if isinstance(node, ast.Constant) and isinstance(node.value, str):
            assert "/sim" not in node.value and not node.value.startswith("sim/"), \
                f"{path.name}:{node.lineno} names a simulator key"


def operator_classes():
    for path in MODULES:
        module = importlib.import_module(f"operators.{path.stem}")
        settings = [c for _, c in inspect.getmembers(module, dataclasses.is_dataclass)
                    if c.__module__ == module.__name__ and c.__name__.endswith("Settings")]
        for _, cls in inspect.getmembers(module, inspect.isclass):
            if cls.__module__ == module.__name__ and hasattr(cls, "setup") and hasattr(
                    cls, "role"):
                yield pytest.param(cls, settings, id=cls.__name__)


@pytest.mark.parametrize("cls, settings", list(operator_classes()))
def test_operator_subscriptions_never_touch_sim(cls, settings):
    assert len(settings) == 1, f"{cls.__name__}: expected one *Settings dataclass"
    harness = OperatorHarness(cls(config.load(settings[0])))
    assert harness.ctx.subscriptions, f"{cls.__name__} subscribes to nothing"
    for sub in harness.ctx.subscriptions:
        assert not touches_sim(sub.key_expr), sub.key_expr


def test_runtime_refuses_sim_subscriptions_for_operators():
    ctx = Context(keys=Keys(), role="detector", ident="x", forbid_sim=True)
    for expr in (Keys().sim("truth"), "relay/**", "relay/*/truth"):
        with pytest.raises(ValueError, match="ground truth"):
            ctx.subscribe(expr, None, lambda k, m: None)
    ctx.subscribe(Keys().frame(), None, lambda k, m: None)  # ordinary keys are fine
