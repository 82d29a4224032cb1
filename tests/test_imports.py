"""The package's import graph, read from the source with ``ast`` (every import, at module level
or inside a function): no import cycles between modules, and no private (underscore) name
imported from another module — what modules share is public in the module that owns it."""

import ast
from pathlib import Path

import numpy as np
import pytest
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = {"catalog": "starbench.catalog", "scenes": "starbench.scenes",
            "sim": "starbench.sim", "processing": "starbench.processing",
            "eval": "starbench.eval"}


def _modules() -> dict[str, Path]:
    mods = {}
    for folder, pkg in PACKAGES.items():
        for path in (ROOT / folder).rglob("*.py"):
            rel = path.relative_to(ROOT / folder).with_suffix("")
            parts = [p for p in rel.parts if p != "__init__"]
            mods[".".join([pkg, *parts])] = path
    return mods


def _imports(name: str, path: Path, modules) -> list[tuple[str, str | None, int]]:
    """(imported module, imported name or None, line) of every import in the file."""
    is_pkg = path.name == "__init__.py"
    base = name.split(".") if is_pkg else name.split(".")[:-1]
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out += [(a.name, None, node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            mod = node.module or ""
            if node.level:
                mod = ".".join(base[:len(base) - node.level + 1] + ([mod] if mod else []))
            for a in node.names:
                sub = f"{mod}.{a.name}"
                out.append((sub, None, node.lineno) if sub in modules
                           else (mod, a.name, node.lineno))
    return out


def _graph():
    modules = _modules()
    edges = {}
    for name, path in modules.items():
        for mod, _attr, line in _imports(name, path, modules):
            if mod in modules and mod != name:
                edges.setdefault((name, mod), line)
    return modules, edges


def test_the_walk_sees_the_package():
    modules, edges = _graph()
    assert "starbench.eval.sweep._runner" in modules and "starbench.processing._process" in modules
    assert ("starbench.eval.sweep._runner", "starbench.eval._score") in edges


def test_no_import_cycles():
    modules, edges = _graph()
    names = sorted(modules)
    index = {n: i for i, n in enumerate(names)}
    src = [index[a] for a, _ in edges]
    dst = [index[b] for _, b in edges]
    g = coo_matrix((np.ones(len(src)), (src, dst)), shape=(len(names), len(names)))
    n, labels = connected_components(g, directed=True, connection="strong")
    cycles = [sorted(names[i] for i in np.flatnonzero(labels == k)) for k in range(n)
              if (labels == k).sum() > 1]
    assert not cycles, "import cycles:\n" + "\n".join(" <-> ".join(c) for c in cycles)


@pytest.mark.parametrize("folder", sorted(PACKAGES))
def test_no_private_name_imported_across_modules(folder):
    """No ``from M import _name`` of a starbench module, function, class or submodule: what
    another module needs is public in the module that owns it."""
    modules = _modules()
    bad = []
    for name, path in modules.items():
        if not name.startswith(PACKAGES[folder]):
            continue
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if not isinstance(node, ast.ImportFrom):
                continue
            if not (node.level or (node.module or "").startswith("starbench")):
                continue
            for a in node.names:
                if a.name.startswith("_") and not a.name.startswith("__"):
                    bad.append(f"{path.relative_to(ROOT)}:{node.lineno}: {a.name} from "
                               f"{'.' * node.level}{node.module or ''}")
    assert not bad, "private names imported across modules:\n" + "\n".join(bad)



def _stage(module: str) -> str:
    return module.split(".")[1]


def _cross_stage_private(files: dict[str, Path], modules) -> list[str]:
    """``path:line: module`` of every import of another stage's underscore module."""
    bad = []
    for name, path in files.items():
        for mod, _attr, line in _imports(name, path, modules):
            if not mod.startswith("starbench.") or _stage(mod) == _stage(name):
                continue
            if any(part.startswith("_") for part in mod.split(".")[2:]):
                bad.append(f"{path}:{line}: {mod}")
    return sorted(bad)


def test_other_stages_are_reached_through_their_public_names():
    """A stage imports another stage only through that stage's public names (its package
    ``__init__``, or a public subpackage such as ``starbench.sim.mitsuba``), never from one of
    its underscore modules."""
    modules = _modules()
    bad = _cross_stage_private(modules, modules)
    assert not bad, "underscore modules of another stage imported:\n" + "\n".join(bad)


def test_the_cross_stage_rule_refuses_a_private_module(tmp_path):
    modules = _modules()
    f = tmp_path / "probe.py"
    f.write_text("from starbench.processing.identification._star_id import identify\n"
                 "from starbench.processing import solve\n"
                 "from starbench.eval._score import score\n")
    bad = _cross_stage_private({"starbench.eval.probe": f}, modules)
    assert bad == [f"{f}:1: starbench.processing.identification._star_id"]


def test_a_subpackages_private_modules_are_private_to_its_stage(tmp_path):
    """The science-named subpackages (``starbench.processing.detection`` ...) export their names
    through their ``__init__``; another stage may not reach their underscore modules, while the
    stage itself may."""
    modules = _modules()
    assert "starbench.processing.detection._detect" in modules
    f = tmp_path / "probe.py"
    f.write_text("from starbench.processing.detection._detect import detect\n"
                 "from starbench.sim.renderers._analytic import Frame\n"
                 "from starbench.processing import detect\n")
    bad = _cross_stage_private({"starbench.eval.probe": f}, modules)
    assert bad == [f"{f}:1: starbench.processing.detection._detect",
                   f"{f}:2: starbench.sim.renderers._analytic"]
    inside = _cross_stage_private({"starbench.processing.probe": f}, modules)
    assert inside == [f"{f}:2: starbench.sim.renderers._analytic"]


@pytest.mark.parametrize("stage", ["processing", "sim"])
def test_the_stage_exports_reach_through_its_subpackages(stage):
    """Each public name of a stage resolves, and each subpackage's ``__init__`` exports exactly
    the names the stage ``__init__`` routes to it (so both spellings give the same object)."""
    import importlib

    pkg = importlib.import_module(f"starbench.{stage}")
    subs = sorted(p.parent.name for p in (ROOT / stage).glob("*/__init__.py")
                  if p.parent.name != "mitsuba")
    assert subs, stage
    for sub in subs:
        mod = importlib.import_module(f"starbench.{stage}.{sub}")
        assert mod.__doc__ and len(mod.__doc__.split()) >= 10, f"{stage}.{sub} has no docstring"
        for name in mod.__all__:
            assert getattr(pkg, name) is getattr(mod, name), f"{stage}.{sub}.{name}"
    for name in pkg.__all__:
        assert getattr(pkg, name) is not None
