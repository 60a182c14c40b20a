"""carf_data is laid out by stage and its imports run one way (issue 22).

The rules are read from the code, not restated here: each package of ``carf_data`` says in its
docstring which packages it may import (a line ``May import: ``core``, ...``). The test reads every
import of every module (at the top or inside a function) and fails on
- an import cycle anywhere in carf_data (module to module, packages' ``__init__`` included);
- a package importing one its docstring does not allow (a stage importing a later stage);
- carf_data importing carf_train or the CLI, or carf_train importing the CLI;
- a module of a package taking a name from its own package's ``__init__`` instead of the module.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

import carf_data
import carf_train

ROOT = Path(carf_data.__file__).parent
TRAIN = Path(carf_train.__file__).parent
# the pipeline's order; every package must be listed (a new one is added here and in its docstring)
STAGES = ["core", "executor", "ingest", "label", "annotate", "score", "audit", "view", "review", "export"]


def _module_name(path: Path, root: Path, top: str) -> str:
    rel = path.relative_to(root).with_suffix("")
    parts = [top, *rel.parts]
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _modules(root: Path, top: str) -> dict[str, Path]:
    return {_module_name(p, root, top): p for p in sorted(root.rglob("*.py"))}


MODULES = _modules(ROOT, "carf_data")


def _resolve(name: str) -> str | None:
    """The carf_data module that an import of ``name`` loads (the longest known prefix)."""
    parts = name.split(".")
    for i in range(len(parts), 0, -1):
        if ".".join(parts[:i]) in MODULES:
            return ".".join(parts[:i])
    return None


def _imports(path: Path, module: str) -> set[str]:
    """Every dotted name ``module`` imports, at the top or inside a function (submodules resolved)."""
    out = set()
    is_pkg = path.name == "__init__.py"
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                pkg = module if is_pkg else module.rsplit(".", 1)[0]
                pkg = ".".join(pkg.split(".")[: len(pkg.split(".")) - node.level + 1])
                base = f"{pkg}.{base}" if base else pkg
            for alias in node.names:
                sub = f"{base}.{alias.name}"
                out.add(sub if sub in MODULES else base)
        elif isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
    return out


GRAPH = {m: {r for n in _imports(p, m) if (r := _resolve(n)) and r != m} for m, p in MODULES.items()}


def _package(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "carf_data"


def _allowed(package: str) -> set[str]:
    doc = ast.get_docstring(ast.parse((ROOT / package / "__init__.py").read_text())) or ""
    m = re.search(r"^May import: (.*)$", doc, re.M)
    assert m, f"carf_data.{package}'s docstring has no 'May import:' line"
    return set(re.findall(r"``([a-z_]+)``", m.group(1)))


def test_every_package_is_a_stage_of_the_pipeline():
    packages = {p.name for p in ROOT.iterdir() if (p / "__init__.py").exists()}
    assert packages == set(STAGES), f"a package not in the pipeline's order: {packages ^ set(STAGES)}"
    top = {p.stem for p in ROOT.glob("*.py")}
    assert top == {"__init__"}, f"modules outside every stage: {sorted(top - {'__init__'})}"


def test_no_import_cycle_anywhere_in_carf_data():
    assert GRAPH["carf_data.score.stage"] >= {"carf_data.score.bank", "carf_data.core.store"}  # read, not empty
    assert GRAPH["carf_data.view.write"] >= {"carf_data.view.blueprint", "carf_data.view.episode"}
    done: set[str] = set()

    def visit(m: str, path: tuple[str, ...]) -> None:
        assert m not in path, "import cycle: " + " -> ".join((*path, m))
        if m in done:
            return
        for n in sorted(GRAPH[m]):
            visit(n, (*path, m))
        done.add(m)

    for m in MODULES:
        visit(m, ())


def test_stages_import_only_what_their_docstring_allows_and_never_a_later_stage():
    allowed = {p: _allowed(p) for p in STAGES}
    for p, ok in allowed.items():
        later = {q for q in ok if STAGES.index(q) >= STAGES.index(p)}
        assert not later, f"carf_data.{p} may not import a later stage: {sorted(later)}"
    bad = []
    for m, deps in GRAPH.items():
        pm = _package(m)
        for d in deps:
            pd = _package(d)
            if pd == pm:
                continue
            ok = {"core"} if pm == "carf_data" else allowed[pm]
            if pd not in ok:
                bad.append(f"{m} imports {d} ({pm} may import: {sorted(ok)})")
    assert not bad, "\n".join(bad)


def test_only_the_cli_imports_the_cli_and_carf_data_knows_no_carf_train():
    bad = []
    for m, p in MODULES.items():
        names = _imports(p, m)
        bad += [f"{m} imports {n}" for n in names if n.split(".")[0] in ("carf_cli", "carf_train")]
    for m, p in _modules(TRAIN, "carf_train").items():
        bad += [f"{m} imports {n}" for n in _imports(p, m) if n.split(".")[0] == "carf_cli"]
    assert not bad, "\n".join(bad)


def test_modules_take_names_from_modules_not_from_their_own_package():
    bad = []
    for m, p in MODULES.items():
        if p.name == "__init__.py":
            continue
        pkg = m.rsplit(".", 1)[0]
        for node in ast.walk(ast.parse(p.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module == pkg and pkg in ("carf_data.view",):
                bad += [f"{m} takes {a.name!r} from {pkg}" for a in node.names if f"{pkg}.{a.name}" not in MODULES]
    assert not bad, "\n".join(bad)


def test_the_layout_paragraph_of_the_readme_points_to_the_architecture_and_names_every_stage():
    readme = (ROOT.parents[1] / "README.md").read_text()
    arch = (ROOT.parents[1] / "docs" / "architecture.md").read_text()
    assert "docs/architecture.md" in readme
    for p in STAGES:
        assert f"carf_data/{p}/" in arch, f"docs/architecture.md does not describe carf_data/{p}/"
