"""The package's layers: the core imports no tooling and no simulator, nothing imports upward or inside a function."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

PACKAGE = Path(__file__).resolve().parent.parent / "sb3_conther"

#: Each layer may import its own and the ones below it (a lower number).
LAYERS = {
    "sb3_conther.version": 0,
    "sb3_conther.legacy": 0,
    "sb3_conther.data": 0,
    "sb3_conther.core": 1,
    "sb3_conther.conther": 2,
    "sb3_conther.protocol": 2,
    "sb3_conther.zoo": 3,
    "sb3_conther.experiments": 4,
    "sb3_conther.study": 4,
    "sb3_conther.compare": 4,
    "sb3_conther.deploy": 4,
    "sb3_conther.__main__": 4,
}


def module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def layer(name: str) -> int:
    matches = [prefix for prefix in LAYERS if name == prefix or name.startswith(prefix + ".")]
    assert matches, f"{name} is in no layer: add it to LAYERS"
    return LAYERS[max(matches, key=len)]


def submodule(module: str, name: str) -> str:
    path = PACKAGE.parent.joinpath(*module.split("."), name)
    return f"{module}.{name}" if path.with_suffix(".py").exists() or path.is_dir() else module


def imports(tree: ast.AST) -> list[tuple[str, bool]]:
    """(imported sb3_conther or conther_envs module, inside a function) for every import statement."""
    found: list[tuple[str, bool]] = []

    def visit(node: ast.AST, in_function: bool) -> None:
        for child in ast.iter_child_nodes(node):
            inner = in_function or isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef)
            if isinstance(child, ast.Import):
                found.extend((alias.name, inner) for alias in child.names)
            elif isinstance(child, ast.ImportFrom) and child.module and child.level == 0:
                # "from sb3_conther import legacy" imports the module sb3_conther.legacy
                found.extend((submodule(child.module, alias.name), inner) for alias in child.names)
            visit(child, inner)

    visit(tree, False)
    return [(name, inner) for name, inner in found if name.split(".")[0] in ("sb3_conther", "conther_envs")]


def test_every_module_imports_only_its_own_layer_and_below_and_never_inside_a_function() -> None:
    files = sorted(PACKAGE.rglob("*.py"))
    assert len(files) > 10
    for path in files:
        name = module_name(path)
        for imported, in_function in imports(ast.parse(path.read_text())):
            if imported.startswith("conther_envs"):  # the simulator: for the tooling layers only
                assert layer(name) >= 3, f"{name} imports the simulator ({imported})"
                continue
            assert not in_function, f"{name} imports {imported} inside a function"
            if name == "sb3_conther" or imported == "sb3_conther":
                continue  # the package's front door gathers the public names of every layer below the zoo
            assert layer(imported) <= layer(name), f"{name} (layer {layer(name)}) imports {imported} (layer {layer(imported)})"
    front = [imported for imported, _ in imports(ast.parse((PACKAGE / "__init__.py").read_text()))]
    assert front and all(layer(imported) <= 2 for imported in front), front


def test_importing_the_package_loads_no_tooling_and_no_simulator() -> None:
    code = (
        "import sys, sb3_conther\n"
        "print(sorted(m for m in ('rl_zoo3', 'optuna', 'sqlalchemy', 'matplotlib', 'mujoco', 'conther_envs', "
        "'sb3_conther.zoo', 'sb3_conther.experiments') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]", out.stdout


def test_the_old_flat_module_names_still_import_for_pickles() -> None:
    import sb3_conther
    from sb3_conther import legacy

    for old, new in legacy.MOVED_MODULES.items():
        module = __import__(old, fromlist=["_"])
        assert module is sys.modules[new], old
    from sb3_conther.policies import TransformerTD3Policy  # type: ignore[import-not-found]

    assert TransformerTD3Policy is sb3_conther.TransformerTD3Policy
