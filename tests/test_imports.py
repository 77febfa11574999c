"""The import graph of aerorl and experiments has no cycle (issue 40, step 3; docs/architecture.md:
imports run downwards only). Every import counts, also one inside a function or under
TYPE_CHECKING: a cycle hidden in a function is still a cycle of the design."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("aerorl", "experiments")


def modules(root: Path = ROOT, packages=PACKAGES) -> dict:
    """{dotted module name: file} of the packages' Python files (a package is its __init__)."""
    out = {}
    for pkg in packages:
        for f in sorted((root / pkg).rglob("*.py")):
            name = ".".join(f.relative_to(root).with_suffix("").parts).removesuffix(".__init__")
            out[name] = f
    return out


def import_graph(mods: dict) -> dict:
    """{module: the modules of ``mods`` it imports}; ``from P import x`` names P.x where that is a
    module, else P (a package's __init__ runs on any import of it or of a module inside it)."""

    def resolve(name: str) -> str | None:
        while name and name not in mods:
            name = name.rpartition(".")[0]
        return name or None

    graph = {}
    for m, f in mods.items():
        names = set()
        for node in ast.walk(ast.parse(f.read_text(), str(f))):
            if isinstance(node, ast.Import):
                names |= {a.name for a in node.names}
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                names |= {node.module} | {f"{node.module}.{a.name}" for a in node.names}
        targets = {resolve(n) for n in names} - {None, m}
        # importing P.x runs P's __init__ too: an edge to each package above the target but m's own
        graph[m] = {t for t in targets if not m.startswith(t + ".")} | {
            p for t in targets for p in _parents(t) if p in mods and not m.startswith(p + ".") and p != m}
    return graph


def _parents(name: str) -> list:
    parts = name.split(".")
    return [".".join(parts[:i]) for i in range(1, len(parts))]


def cycles(graph: dict) -> list:
    """The strongly connected components of more than one module (Tarjan's algorithm, iterative)."""
    index, low, on, stack, out, counter = {}, {}, set(), [], [], [0]
    for start in graph:
        if start in index:
            continue
        work = [(start, iter(sorted(graph[start])))]
        index[start] = low[start] = counter[0]
        counter[0] += 1
        stack.append(start)
        on.add(start)
        while work:
            v, it = work[-1]
            w = next(it, None)
            if w is not None:
                if w not in index:
                    index[w] = low[w] = counter[0]
                    counter[0] += 1
                    stack.append(w)
                    on.add(w)
                    work.append((w, iter(sorted(graph.get(w, ())))))
                elif w in on:
                    low[v] = min(low[v], index[w])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[v])
            if low[v] == index[v]:
                comp = []
                while True:
                    w = stack.pop()
                    on.discard(w)
                    comp.append(w)
                    if w == v:
                        break
                if len(comp) > 1:
                    out.append(sorted(comp))
    return out


def test_the_cycle_finder_finds_a_cycle_hidden_in_a_function(tmp_path):
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "low.py").write_text("def f():\n    from pkg.high import g\n    return g\n")
    (pkg / "high.py").write_text("from pkg import low\n")
    (pkg / "other.py").write_text("import pkg.low\n")
    graph = import_graph(modules(tmp_path, ("pkg",)))
    assert graph["pkg.high"] == {"pkg.low"} and graph["pkg.low"] == {"pkg.high"}
    assert cycles(graph) == [["pkg.high", "pkg.low"]]


def test_a_package_init_that_imports_what_imports_it_is_a_cycle(tmp_path):
    pkg = tmp_path / "pkg"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "sub" / "__init__.py").write_text("from pkg.sub.top import T\n")
    (pkg / "sub" / "top.py").write_text("from pkg import user\n")
    (pkg / "user.py").write_text("from pkg.sub.part import x\n")  # runs pkg.sub's __init__, which imports top
    (pkg / "sub" / "part.py").write_text("x = 1\n")
    assert cycles(import_graph(modules(tmp_path, ("pkg",)))) == [["pkg.sub", "pkg.sub.top", "pkg.user"]]


def test_the_import_graph_has_no_cycle():
    graph = import_graph(modules())
    found = cycles(graph)
    detail = [f"{c}: " + "; ".join(f"{v} -> {sorted(w for w in graph[v] if w in c)}" for v in c) for c in found]
    assert found == [], "\n".join(detail)
