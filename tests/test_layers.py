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


def test_public_api_lists_only_existing_names():
    import importlib

    for package in ("sim", "signals", "data", "ensemble", "verify"):
        mod = importlib.import_module(f"teleop_jax.{package}")
        assert len(set(mod.__all__)) == len(mod.__all__), package
        missing = [n for n in mod.__all__ if n not in vars(mod)]
        assert not missing, (package, missing)
