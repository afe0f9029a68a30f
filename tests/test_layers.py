"""The package's layers, read from the import statements of every module (function-local ones
included, where cycles used to hide): io at the bottom, the simulator on its own, commands on top."""

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "teleop_jax"


def _imports(path: Path):
    """(module, names) of every import in a file, absolute (``teleop_jax.x.y``)."""
    tree = ast.parse(path.read_text())
    parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
    package = parts[:-1] if parts[-1] != "__init__" else parts[:-1]
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield alias.name, ()
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[:len(package) - node.level + 1]
                module = ".".join(base + ([node.module] if node.module else []))
            else:
                module = node.module or ""
            yield module, tuple(a.name for a in node.names)


def _modules(folder: str):
    root = PACKAGE / folder if folder else PACKAGE
    return sorted(root.rglob("*.py")) if root.is_dir() else [root.with_suffix(".py")]


def _internal(path):
    for module, names in _imports(path):
        if module == "teleop_jax" or module.startswith("teleop_jax."):
            yield module, names


@pytest.mark.parametrize("folder, allowed", [
    ("io", ("teleop_jax.errors", "teleop_jax.io")),
    ("sim", ("teleop_jax.errors", "teleop_jax.sim")),
    ("plotting", ("teleop_jax.plotting", "teleop_jax.io")),
    ("signals", ("teleop_jax.errors", "teleop_jax.signals", "teleop_jax.sim")),
])
def test_lower_layers_import_nothing_above_them(folder, allowed):
    for path in _modules(folder):
        for module, names in _internal(path):
            if module == "teleop_jax":                   # the package root: __version__ only
                assert set(names) <= {"__version__"}, (path.name, names)
                continue
            assert any(module == a or module.startswith(a + ".") for a in allowed), (str(path), module)


# Every module of the package on its floor, bottom first: an import goes to its own room (a
# package, or a top-level module) or to a lower floor, never up and never round in a circle.
LAYERS = (
    ("base", {"__init__", "dtypes", "errors", "progress", "reference"}),
    ("disk and the simulator", {"io", "sim"}),
    ("signals, figures, the paper's tables", {"signals", "plotting", "publish"}),
    ("the one evaluation and the one drive builder", {"evaluate"}),
    ("datasets", {"data"}),
    ("verify's scenarios, the models", {"conditions", "models"}),
    ("the paper's stack, the evidence", {"ensemble", "verify"}),
    ("the network-causal channel", {"learned"}),
    ("its deployment", {"deploy"}),
    ("the recipes as values", {"recipes"}),
    ("channels by name", {"registry"}),
    ("design, one scenario, sweeps", {"design", "scenario", "sweep"}),
    ("the stages", {"stages"}),
    ("the stages by name", {"pipeline"}),
    ("the command line", {"commands", "cli"}),
    ("python -m teleop_jax", {"__main__"}),
)


def _room(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "__init__"


def test_every_module_sits_on_a_floor_and_imports_only_downwards():
    floor = {room: i for i, (_, rooms) in enumerate(LAYERS) for room in rooms}
    modules = {p: ".".join(p.relative_to(PACKAGE.parent).with_suffix("").parts) for p in _modules("")}
    rooms = {_room(m) for m in modules.values()}
    assert rooms <= set(floor), f"rooms on no floor of LAYERS: {sorted(rooms - set(floor))}"
    upward = []
    for path, module in modules.items():
        here = _room(module)
        for target, names in _internal(path):
            for name in [target] + [f"{target}.{n}" for n in names]:
                there = _room(name)
                if name.split(".")[0] == "teleop_jax" and there in floor and there != here and floor[there] >= floor[here]:
                    upward.append(f"{module} -> {name}")
    assert not upward, upward


def test_only_the_cli_layer_imports_commands():
    for path in _modules(""):
        rel = path.relative_to(PACKAGE)
        if rel.parts[0] in ("commands",) or rel.name in ("cli.py", "__main__.py"):
            continue
        for module, _ in _internal(path):
            assert not module.startswith("teleop_jax.commands") and module != "teleop_jax.cli", (str(rel), module)


def test_commands_use_no_private_names_of_other_modules():
    for path in _modules("commands") + _modules("pipeline"):
        for module, names in _internal(path):
            private = [n for n in names if n.startswith("_") and n != "__version__"]
            assert not private, (path.name, module, private)


def test_no_private_name_is_imported_from_another_package():
    """A name that starts with an underscore stays inside its package (room)."""
    leaks = []
    for path in _modules(""):
        module = ".".join(path.relative_to(PACKAGE.parent).with_suffix("").parts)
        for target, names in _internal(path):
            private = [n for n in names if n.startswith("_") and n not in ("__version__", "__all__")]
            if private and _room(target) != _room(module):
                leaks.append(f"{module} imports {private} from {target}")
    assert not leaks, leaks


def test_public_api_lists_only_existing_names():
    import importlib

    for package in ("sim", "signals", "data", "ensemble", "verify"):
        mod = importlib.import_module(f"teleop_jax.{package}")
        assert len(set(mod.__all__)) == len(mod.__all__), package
        missing = [n for n in mod.__all__ if n not in vars(mod)]
        assert not missing, (package, missing)


def test_no_module_imports_itself_round_a_circle():
    """Module by module (function-local imports included): no import cycle, inside a package either."""
    modules = {".".join(p.relative_to(PACKAGE.parent).with_suffix("").parts).removesuffix(".__init__"): p
               for p in _modules("")}
    edges = {m: {n for target, names in _internal(p) for n in [target, *(f"{target}.{x}" for x in names)]
                 if n in modules and n != m} for m, p in modules.items()}
    # a package's __init__ importing its own modules is how a package exports them, not a cycle
    edges = {m: {n for n in out if not (n.startswith(m + ".") and modules[m].name == "__init__.py")}
             for m, out in edges.items()}
    state, cycles = {}, []

    def visit(m, path):
        state[m] = "open"
        for n in edges[m]:
            if state.get(n) == "open":
                cycles.append(path[path.index(n):] + [n])
            elif n not in state:
                visit(n, path + [n])
        state[m] = "done"

    for m in sorted(modules):
        if m not in state:
            visit(m, [m])
    assert not cycles, cycles[:3]
