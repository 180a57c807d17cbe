"""The layers point one way, read from the source's imports (module level and inside functions).

scenarios -> guides -> policies -> pipeline -> evaluation -> lab, where each may use the ones
before it except that policies know no simulator or guide: they learn from arrays. ``lab`` (the
research probes no stage or study runs) is on top: nothing of the product imports it.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("scenarios", "guides", "policies", "pipeline", "evaluation", "lab")
FORBIDDEN = {
    "scenarios": {"guides", "policies", "pipeline", "evaluation", "lab"},
    "guides": {"policies", "pipeline", "evaluation", "lab"},
    "policies": {"scenarios", "guides", "pipeline", "evaluation", "lab"},
    "pipeline": {"evaluation", "lab"},
    "evaluation": {"lab"},
    "lab": set(),
}


def module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def project_imports(path: Path) -> set[str]:
    """Every project module ``path`` imports, wherever the import statement stands."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
            # ``from pipeline import record`` imports the module pipeline.record
            names.update(f"{node.module}.{alias.name}" for alias in node.names)
    modules = {module_name(p) for p in sources()}
    return {name for name in names if name in modules}


def sources() -> list[Path]:
    return sorted(p for package in PACKAGES for p in (ROOT / package).rglob("*.py"))


def graph() -> dict[str, set[str]]:
    return {module_name(p): project_imports(p) - {module_name(p)} for p in sources()}


@pytest.mark.parametrize("package", PACKAGES)
def test_a_layer_imports_nothing_above_it(package):
    offending = [
        f"{module} imports {target}"
        for module, targets in graph().items()
        if module.split(".")[0] == package
        for target in sorted(targets)
        if target.split(".")[0] in FORBIDDEN[package]
    ]
    assert not offending, offending


def test_no_import_cycles():
    edges = graph()
    state: dict[str, str] = {}
    cycles = []

    def visit(module: str, path: list[str]) -> None:
        state[module] = "open"
        for target in sorted(edges.get(module, ())):
            if state.get(target) == "open":
                cycles.append(path[path.index(target) :] + [target])
            elif target not in state:
                visit(target, path + [target])
        state[module] = "done"

    for module in sorted(edges):
        if module not in state:
            visit(module, [module])
    # A package's __init__ re-exporting its own modules is not a cycle between layers.
    real = [c for c in cycles if not any(m in PACKAGES for m in c)]
    assert not real, real


def test_the_check_finds_an_import_inside_a_function(tmp_path):
    """The check can fail: a late import of the pipeline from policies is found and flagged."""
    copy = tmp_path / "td3.py"
    source = (ROOT / "policies" / "td3.py").read_text()
    copy.write_text(source + "\n\ndef _late():\n    from pipeline import replay\n")
    found = project_imports(copy)
    assert "pipeline.replay" in found
    assert {t.split(".")[0] for t in found} & FORBIDDEN["policies"] == {"pipeline"}


def test_every_package_is_a_layer():
    """A new top-level package is placed in the layers (and shipped) before it is used."""
    found = {p.parent.name for p in ROOT.glob("*/__init__.py")} - {"tests"}
    assert found == set(PACKAGES), found
    shipped = (ROOT / "pyproject.toml").read_text()
    assert all(f'"{package}*"' in shipped for package in PACKAGES)
