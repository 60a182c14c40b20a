"""The viewer package's imports run one way (issue 15, item 5): no file of `carf_data.view` imports
one that imports it back, and none takes its names from the package itself."""

from __future__ import annotations

import ast
from pathlib import Path

import carf_data.view

PACKAGE = Path(carf_data.view.__file__).parent
MODULES = sorted(p.stem for p in PACKAGE.glob("*.py") if p.stem != "__init__")


def _imports(module: str) -> set[str]:
    """The package's modules that ``module`` imports (at the top or inside a function)."""
    tree = ast.parse((PACKAGE / f"{module}.py").read_text())
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module:
            if node.module == "carf_data.view":
                for alias in node.names:
                    assert alias.name in MODULES, f"{module} takes {alias.name!r} from the package, not a module"
                    out.add(alias.name)
            elif node.module.startswith("carf_data.view."):
                out.add(node.module.split(".")[2])
        elif isinstance(node, ast.Import):
            out |= {a.name.split(".")[2] for a in node.names if a.name.startswith("carf_data.view.")}
    return out


def test_the_package_has_no_import_cycle():
    graph = {m: _imports(m) for m in MODULES}
    assert graph["write"] >= {"blueprint", "episode", "dataset"}  # the graph is read, not empty
    done: set[str] = set()

    def visit(m: str, path: tuple[str, ...]) -> None:
        assert m not in path, "import cycle: " + " -> ".join((*path, m))
        if m in done:
            return
        for n in graph[m]:
            visit(n, (*path, m))
        done.add(m)

    for m in MODULES:
        visit(m, ())
    assert not (PACKAGE.parent / "viewer.py").exists() and not (PACKAGE.parent / "blueprint.py").exists()

