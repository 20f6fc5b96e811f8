"""The layering the project keeps: short modules and functions, one-way imports, a generic core.

Read from the source files themselves (``ast``), so a violation fails here with its place.
"""

import ast
import pathlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
PACKAGES = ("systems", "diagrams")
MAX_MODULE_LINES = 600
MAX_FUNCTION_LINES = 80

# The layers, lowest first: a module imports only from its own layer or those below it.
LAYERS = (
    ("systems",),
    ("diagrams.tasks",),
    (  # the loop
        "diagrams.builders",
        "diagrams.hybrid",
        "diagrams.disturbances",
        "diagrams.loop_settings",
        "diagrams.expert_rollout",
        "diagrams.expert_models",
    ),
    ("diagrams.runtime",),
    ("diagrams.algorithms",),
    ("diagrams.imitation",),
    ("diagrams.reports",),
    ("diagrams.experiments", "diagrams.gym"),
)

# Modules every task shares: none of them may name a particular plant or task.
GENERIC = (
    "systems/control",
    "systems/learning",
    "systems/policy.py",
    "systems/switch.py",
    "systems/observation.py",
    "systems/plants/model.py",
    "diagrams/builders.py",
    "diagrams/hybrid.py",
    "diagrams/disturbances.py",
    "diagrams/loop_settings.py",
    "diagrams/expert_rollout.py",
    "diagrams/expert_models.py",
    "diagrams/tasks/base.py",
    "diagrams/runtime",
    "diagrams/algorithms",
    "diagrams/imitation",
)
TASK_SPECIFIC = ("cartpole", "pendulum", "camera", "vision", "experiments")


def _modules() -> list[pathlib.Path]:
    return sorted(p for package in PACKAGES for p in (ROOT / package).rglob("*.py"))


def _name(path: pathlib.Path) -> str:
    return ".".join(path.relative_to(ROOT).with_suffix("").parts)


def _imports(path: pathlib.Path) -> set[str]:
    """Every module ``path`` imports, at any depth (lazy imports inside functions too)."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
            names |= {f"{node.module}.{alias.name}" for alias in node.names}
    return names


def test_the_checks_see_the_packages():
    names = {_name(p) for p in _modules()}
    assert {"systems.control.mpc", "diagrams.hybrid", "diagrams.experiments.cartpole_state"} <= (
        names
    )


def test_no_module_is_longer_than_the_limit():
    long = {
        str(p.relative_to(ROOT)): n
        for p in _modules()
        if (n := len(p.read_text().splitlines())) > MAX_MODULE_LINES
    }
    assert long == {}, f"modules over {MAX_MODULE_LINES} lines"


def test_no_function_is_longer_than_the_limit():
    long = []
    for path in _modules():
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                length = node.end_lineno - node.lineno + 1
                if length > MAX_FUNCTION_LINES:
                    long.append(f"{path.relative_to(ROOT)}:{node.name} ({length})")
    assert long == [], f"functions over {MAX_FUNCTION_LINES} lines"


def _layer(name: str) -> int | None:
    """The index in ``LAYERS`` of the module ``name`` (``None``: outside the project)."""
    for index, prefixes in enumerate(LAYERS):
        if any(name == prefix or name.startswith(prefix + ".") for prefix in prefixes):
            return index
    return None


def test_every_module_has_a_layer():
    homeless = [
        _name(p) for p in _modules() if _layer(_name(p)) is None and p.name != "__init__.py"
    ]
    assert homeless == []


def test_nothing_imports_upward():
    """Reports and experiments -> imitation -> algorithms -> runtime -> the loop -> tasks ->
    systems: a module never imports from a layer above its own."""
    upward = {}
    for path in _modules():
        own = _layer(_name(path))
        if own is None:
            continue
        above = sorted(
            i for i in _imports(path) if (layer := _layer(i)) is not None and layer > own
        )
        if above:
            upward[_name(path)] = above
    assert upward == {}


def test_the_layer_test_sees_an_upward_import(tmp_path):
    """The check itself: a task importing the runtime is upward."""
    module = tmp_path / "upward.py"
    module.write_text("from diagrams.runtime.backends import run_ordered\n")
    layer = _layer("diagrams.tasks.upward")
    assert any(_layer(i) > layer for i in _imports(module) if _layer(i) is not None)


def test_systems_never_import_diagrams():
    offending = {
        _name(p): sorted(i for i in _imports(p) if i.split(".")[0] == "diagrams")
        for p in (ROOT / "systems").rglob("*.py")
    }
    assert {k: v for k, v in offending.items() if v} == {}


def test_no_experiment_imports_another():
    experiments = {_name(p) for p in (ROOT / "diagrams" / "experiments").glob("*.py")}
    experiments.discard("diagrams.experiments.__init__")
    offending = {}
    for name in experiments:
        path = ROOT / (name.replace(".", "/") + ".py")
        others = {i for i in _imports(path) if any(i.startswith(e) for e in experiments)}
        others = {i for i in others if not i.startswith(name)}
        if others:
            offending[name] = sorted(others)
    assert offending == {}


@pytest.mark.parametrize("place", GENERIC)
def test_generic_modules_name_no_task(place):
    target = ROOT / place
    paths = [target] if target.suffix == ".py" else sorted(target.rglob("*.py"))
    assert paths, place
    offending = {}
    for path in paths:
        named = sorted(
            i
            for i in _imports(path)
            if i.split(".")[0] in PACKAGES and any(word in i for word in TASK_SPECIFIC)
        )
        if named:
            offending[_name(path)] = named
    assert offending == {}
