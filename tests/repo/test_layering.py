"""The layering the project keeps (docs/design.md, "Layout"): schemas <- datatools <- distill <- cli.

Read from the source with `ast`, nothing is imported. An import inside a function counts like one at the top of a file:
hiding an arrow in a function does not make it point the other way. The imports that break the rule today are listed
below with the reason they are still there; the list may only shrink (a listed arrow that is gone fails the test too,
so the list cannot go stale).

A project import inside a function is either moved to the top of its file or says why it waits, on the line above it
(or above the run of imports it opens) in a comment starting with `# deferred:`.
"""
from __future__ import annotations

import ast
from collections import defaultdict
from pathlib import Path

from helpers import ROOT

LAYERS = ["schemas", "datatools", "distill", "cli"]  # each may import only those to its left

# (importing module, imported module): why it is still there. Remove the entry with the import.
KNOWN_UPWARD = {
}
# datatools subpackages in the order data flows: each may import only those before it (read and store do not
# depend on sim; inspect sits on top of all).
DATATOOLS_ORDER = ["sim", "bev", "sensors", "store", "read", "collect", "inspect"]
KNOWN_UPWARD_DATATOOLS: dict = {
}
# import loops between modules (counting imports inside functions), each as a sorted tuple of modules
KNOWN_LOOPS: set = set()
# folders whose function-level project imports may still go without a `# deferred:` reason; the list may only
# shrink, like the ones above (empty: every such import says why it waits)
KNOWN_UNEXPLAINED_DEFERRED: tuple[str, ...] = ()
DEFERRED = "# deferred:"
SCRIPT_FOLDERS = ("bench", "scripts")


def _modules(root: Path) -> dict[str, Path]:
    mods = {}
    for pkg in LAYERS:
        for f in sorted((root / pkg).rglob("*.py")):
            parts = list(f.relative_to(root).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            mods[".".join(parts)] = f
    return mods


def _imported_names(node, package: str) -> list[str]:
    if isinstance(node, ast.Import):
        return [a.name for a in node.names]
    base = node.module or ""
    if node.level:
        up = package.split(".")[: len(package.split(".")) - (node.level - 1)]
        base = ".".join(up + ([node.module] if node.module else []))
    return [f"{base}.{a.name}" for a in node.names]


def _resolve(name: str, mods) -> str | None:
    """The project module that `name` (a module or a module.attribute) lives in, or None."""
    parts = name.split(".")
    while parts:
        if ".".join(parts) in mods:
            return ".".join(parts)
        parts.pop()
    return None


def import_arrows(root: Path = ROOT) -> set[tuple[str, str]]:
    """(importer, imported) for every project import, at any depth of the file, type-checking blocks aside."""
    mods = _modules(root)
    arrows = set()
    for mod, path in mods.items():
        package = mod if path.name == "__init__.py" else mod.rpartition(".")[0]
        tree = ast.parse(path.read_text(), str(path))
        type_checking = {id(n) for node in ast.walk(tree) if isinstance(node, ast.If)
                         and "TYPE_CHECKING" in ast.unparse(node.test) for n in ast.walk(node)}
        for node in ast.walk(tree):
            if id(node) in type_checking:
                continue
            names = _imported_names(node, package) if isinstance(node, (ast.Import, ast.ImportFrom)) else []
            for name in names:
                target = _resolve(name, mods)
                if target and target != mod:
                    arrows.add((mod, target))
    return arrows


def unexplained_deferred_imports(root: Path = ROOT) -> list[str]:
    """`path:line` of every project import inside a function without a `# deferred:` reason on the line above it
    or above the run of import statements it belongs to."""
    mods = _modules(root)
    found = set()
    files = [(path, mod if path.name == "__init__.py" else mod.rpartition(".")[0]) for mod, path in mods.items()]
    # the benchmarks and scripts are no layer, but they import the project too: the same rule holds there
    files += [(f, "") for folder in SCRIPT_FOLDERS for f in sorted((root / folder).glob("*.py"))]
    for path, package in files:
        lines = path.read_text().splitlines()
        tree = ast.parse("\n".join(lines), str(path))
        for fn in ast.walk(tree):
            if not isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)):
                continue
            for owner in ast.walk(fn):
                for block in ("body", "orelse", "finalbody"):
                    stmts = getattr(owner, block, None)
                    if not isinstance(stmts, list):
                        continue
                    run_start = None  # the first statement of the run of imports the current one belongs to
                    for st in stmts:
                        if not isinstance(st, (ast.Import, ast.ImportFrom)):
                            run_start = None
                            continue
                        run_start = run_start or st
                        if isinstance(owner, ast.If) and "TYPE_CHECKING" in ast.unparse(owner.test):
                            continue
                        if not any(_resolve(n, mods) for n in _imported_names(st, package)):
                            continue
                        above = {lines[s.lineno - 2].strip() for s in (st, run_start) if s.lineno >= 2}
                        if not any(a.startswith(DEFERRED) for a in above):
                            found.add(f"{path.relative_to(root).as_posix()}:{st.lineno}")
    return sorted(found)


def _loops(arrows) -> set[tuple[str, ...]]:
    """Strongly connected groups of two or more modules (Tarjan)."""
    graph = defaultdict(set)
    for a, b in arrows:
        graph[a].add(b)
    index, low, stack, on_stack, found = {}, {}, [], set(), set()

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            group = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                group.append(w)
                if w == v:
                    break
            if len(group) > 1:
                found.add(tuple(sorted(group)))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def _upward(arrows, order, depth):
    rank = {name: i for i, name in enumerate(order)}
    out = set()
    for a, b in arrows:
        pa, pb = a.split("."), b.split(".")
        if len(pa) <= depth or len(pb) <= depth or pa[:depth] != pb[:depth]:
            continue
        la, lb = pa[depth], pb[depth]
        if la in rank and lb in rank and rank[lb] > rank[la]:
            out.add((a, b))
    return out


def test_import_scan_sees_a_known_arrow_inside_a_function():
    # the scan itself must find imports inside functions, or every check below would pass vacuously
    arrows = import_arrows()
    assert ("datatools.store.mcap.channels", "datatools.bev.colour") in arrows  # imported inside a method
    assert ("cli.main", "schemas.manifest") in arrows  # imported inside a function too
    assert ("cli.main", "cli.dataset_cmds") in arrows  # `from cli import dataset_cmds` names a module


def test_no_new_upward_import_between_layers():
    upward = {(a, b) for a, b in import_arrows() if LAYERS.index(b.split(".")[0]) > LAYERS.index(a.split(".")[0])}
    new = upward - set(KNOWN_UPWARD)
    assert not new, f"imports against schemas <- datatools <- distill <- cli: {sorted(new)}"
    gone = set(KNOWN_UPWARD) - upward
    assert not gone, f"fixed, remove from KNOWN_UPWARD in {Path(__file__).name}: {sorted(gone)}"


def test_datatools_never_imports_distill_or_cli():
    bad = {(a, b) for a, b in import_arrows() if a.startswith("datatools") and b.split(".")[0] in ("distill", "cli")}
    assert not bad, f"datatools takes any Policy, it never imports distill or cli: {sorted(bad)}"


def test_no_new_upward_import_inside_datatools():
    upward = _upward(import_arrows(), DATATOOLS_ORDER, 1)
    new = upward - set(KNOWN_UPWARD_DATATOOLS)
    assert not new, f"imports against {' <- '.join(DATATOOLS_ORDER)} in datatools: {sorted(new)}"
    gone = set(KNOWN_UPWARD_DATATOOLS) - upward
    assert not gone, f"fixed, remove from KNOWN_UPWARD_DATATOOLS in {Path(__file__).name}: {sorted(gone)}"


def test_no_new_import_loop():
    loops = _loops(import_arrows())
    new = loops - KNOWN_LOOPS
    assert not new, f"modules that import each other (counting imports inside functions): {sorted(new)}"
    gone = KNOWN_LOOPS - loops
    assert not gone, f"opened, remove from KNOWN_LOOPS in {Path(__file__).name}: {sorted(gone)}"


def test_checks_catch_a_planted_upward_import_and_loop(tmp_path):
    # a tiny tree with one upward import hidden in a function and one loop: the scan must report both
    for pkg in LAYERS:
        (tmp_path / pkg).mkdir()
        (tmp_path / pkg / "__init__.py").write_text("")
    (tmp_path / "schemas" / "a.py").write_text("def f():\n    from datatools.b import g\n")
    (tmp_path / "datatools" / "b.py").write_text("from schemas import a\n\ndef g():\n    pass\n")
    arrows = import_arrows(tmp_path)
    assert ("schemas.a", "datatools.b") in arrows and ("datatools.b", "schemas.a") in arrows
    assert _loops(arrows) == {("datatools.b", "schemas.a")}
    up = {(a, b) for a, b in arrows if LAYERS.index(b.split(".")[0]) > LAYERS.index(a.split(".")[0])}
    assert up == {("schemas.a", "datatools.b")}


def test_every_function_level_project_import_says_why_it_waits():
    found = unexplained_deferred_imports()
    new = [f for f in found if not f.startswith(KNOWN_UNEXPLAINED_DEFERRED)]
    assert not new, (f"project imports inside functions without a reason: move each to the top of its file, or put "
                     f"`{DEFERRED} <why>` on the line above it: {new}")
    for folder in KNOWN_UNEXPLAINED_DEFERRED:
        assert any(f.startswith(folder) for f in found), \
            f"every import under {folder} says why it waits: remove it from KNOWN_UNEXPLAINED_DEFERRED"


def test_checks_catch_a_planted_unexplained_deferred_import(tmp_path):
    for pkg in LAYERS:
        (tmp_path / pkg).mkdir()
        (tmp_path / pkg / "__init__.py").write_text("")
    (tmp_path / "schemas" / "a.py").write_text("X = 1\n")
    (tmp_path / "datatools" / "b.py").write_text(
        "def plain():\n    import json\n    from schemas.a import X\n\n"  # a stdlib import opens the run: no reason
        "def explained():\n    # deferred: planted, with its reason\n    import json\n    from schemas.a import X\n\n"
        "def typing_only():\n    from typing import TYPE_CHECKING\n    if TYPE_CHECKING:\n        from schemas import a\n\n"
        "def later():\n    x = 1\n    from schemas import a\n    return x, a\n")
    assert set(unexplained_deferred_imports(tmp_path)) == {"datatools/b.py:3", "datatools/b.py:17"}
