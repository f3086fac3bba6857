"""The add-on's import structure: no circles, and a core that never reaches into Blender.

Every import counts, also the lazy ones inside functions (a circle through a function-level
import is still a circle: the two modules cannot be understood, tested or moved apart).  The
graph is read from the source with ``ast``; nothing is imported.
"""
from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
ADDON = ROOT / "addon"


def _module_name(path: Path, root: Path = ROOT) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _modules():
    return {_module_name(p): p for p in sorted(ADDON.rglob("*.py")) if "wheels" not in p.parts}


def _imports(name: str, path: Path, known):
    """(imported module, line) for every import in the file, resolved to modules of ``known``
    where it is one of ours, else the top-level name (e.g. 'bpy')."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - node.level + 1]
                stem = ".".join(base + ([node.module] if node.module else []))
            else:
                stem = node.module
            # `from . import x` imports the module x when there is one, else a name of the package.
            targets = [f"{stem}.{a.name}" if f"{stem}.{a.name}" in known else stem for a in node.names]
        else:
            continue
        for t in targets:
            while t not in known and "." in t and t.split(".")[0] == "addon":
                t = t.rpartition(".")[0]
            out.append((t, node.lineno))
    return out


def _graph():
    known = _modules()
    graph = {m: set() for m in known}
    lines = {}
    for name, path in known.items():
        for target, line in _imports(name, path, known):
            if target in known and target != name and not name.startswith(target + "."):
                graph[name].add(target)
                lines.setdefault((name, target), line)
            elif target not in known:
                lines.setdefault((name, target.split(".")[0]), line)
    return graph, lines


def _cycles(graph):
    """Strongly connected components with more than one module (Tarjan, iterative)."""
    index, low, stack, on_stack, result = {}, {}, [], set(), []
    counter = [0]
    for start in graph:
        if start in index:
            continue
        work = [(start, iter(sorted(graph[start])))]
        index[start] = low[start] = counter[0]
        counter[0] += 1
        stack.append(start)
        on_stack.add(start)
        while work:
            v, it = work[-1]
            for w in it:
                if w not in index:
                    index[w] = low[w] = counter[0]
                    counter[0] += 1
                    stack.append(w)
                    on_stack.add(w)
                    work.append((w, iter(sorted(graph[w]))))
                    break
                if w in on_stack:
                    low[v] = min(low[v], index[w])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[v])
                if low[v] == index[v]:
                    comp = []
                    while True:
                        w = stack.pop()
                        on_stack.discard(w)
                        comp.append(w)
                        if w == v:
                            break
                    if len(comp) > 1:
                        result.append(sorted(comp))
    return result


def test_the_graph_reader_sees_lazy_and_relative_imports(tmp_path):
    pkg = tmp_path / "addon" / "blender"
    pkg.mkdir(parents=True)
    (pkg / "__init__.py").write_text("from . import a\n")
    (pkg / "a.py").write_text("def f():\n    from .b import g\n")
    (pkg / "b.py").write_text("import addon.blender.a\nfrom addon.blender import c\n")
    (pkg / "c.py").write_text("import bpy\n")
    known = {_module_name(p, tmp_path): p for p in pkg.glob("*.py")}
    graph = {n: {t for t, _ in _imports(n, p, known)} for n, p in known.items()}
    assert graph["addon.blender.a"] == {"addon.blender.b"}  # lazy, relative
    assert graph["addon.blender.b"] == {"addon.blender.a", "addon.blender.c"}
    assert graph["addon.blender.c"] == {"bpy"}
    assert _cycles({k: v & set(known) for k, v in graph.items()}) == [["addon.blender.a", "addon.blender.b"]]


def test_no_import_circles_in_the_addon():
    graph, lines = _graph()
    circles = _cycles(graph)
    detail = []
    for comp in circles:
        members = set(comp)
        detail.append(" <-> ".join(comp) + ": " + ", ".join(
            f"{a} imports {b} (line {lines[(a, b)]})" for a in comp for b in sorted(graph[a] & members)))
    assert circles == [], "import circles:\n" + "\n".join(detail)


def test_the_core_never_imports_blender():
    graph, lines = _graph()
    bad = [f"{a} imports {b} (line {line})" for (a, b), line in lines.items()
           if a.startswith("addon.core") and (b in ("bpy", "mathutils", "addon_utils")
                                              or b.startswith("addon.blender"))]
    assert bad == []
