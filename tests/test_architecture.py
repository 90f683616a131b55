"""The package's layers (docs/architecture.md): a module imports only from its own layer or
the ones below it, lazy imports inside functions included."""

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "jpbf"
# Lowest first. `jpbf/__init__.py` sits above them all and re-exports the public names.
LAYERS = [
    ("errors", "native"),
    ("physics",),
    ("scene",),
    ("io",),
    ("simulate",),
    ("inverse",),
    ("studies",),
    ("viz",),
    ("cli",),
]
LAYER = {part: level for level, parts in enumerate(LAYERS) for part in parts}


def _is_type_checking(node) -> bool:
    return isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test)


def imported_parts(source: str):
    """(line, the jpbf part a statement imports: "physics", "io", ...; "" for the package
    root) for every import in `source`, except those under `if TYPE_CHECKING:`."""
    found = []

    def visit(node):
        if _is_type_checking(node):
            return
        if isinstance(node, ast.Import):
            for alias in node.names:
                parts = alias.name.split(".")
                if parts[0] == "jpbf":
                    found.append((node.lineno, parts[1] if len(parts) > 1 else ""))
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            parts = node.module.split(".")
            if parts[0] == "jpbf" and len(parts) > 1:
                found.append((node.lineno, parts[1]))
            elif parts[0] == "jpbf":
                for alias in node.names:
                    if alias.name != "__version__":  # the root's constant, set before imports
                        found.append((node.lineno, alias.name if alias.name in LAYER else ""))
        for child in ast.iter_child_nodes(node):
            visit(child)

    visit(ast.parse(source))
    return found


def upward_imports(part: str, source: str, where: str):
    level = LAYER[part]
    return [
        f"{where}:{line}: jpbf.{part} imports jpbf.{target or '(the root)'}"
        for line, target in imported_parts(source)
        if target not in LAYER or LAYER[target] > level
    ]


def test_the_checker_finds_an_upward_import():
    assert upward_imports("physics", "def f():\n    from jpbf.simulate import rollout\n", "x")
    assert upward_imports("physics", "from jpbf import sweep\n", "x")
    assert upward_imports("scene", "import jpbf\n", "x")
    assert not upward_imports("simulate", "from jpbf.physics import solver\n", "x")
    typed = "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from jpbf.cli import x\n"
    assert not upward_imports("io", typed, "x")


def test_every_module_is_in_a_layer():
    modules = {p.stem for p in PACKAGE.glob("*.py") if p.name != "__init__.py"}
    packages = {p.name for p in PACKAGE.iterdir() if (p / "__init__.py").exists()}
    assert modules | packages == set(LAYER), "add the part to LAYERS and docs/architecture.md"


@pytest.mark.parametrize("part", sorted(LAYER))
def test_imports_run_only_downward(part):
    root = PACKAGE / part
    files = sorted(root.rglob("*.py")) if root.is_dir() else [PACKAGE / f"{part}.py"]
    found = [
        problem
        for path in files
        for problem in upward_imports(part, path.read_text(), str(path.relative_to(PACKAGE)))
    ]
    assert not found, "\n".join(found)
