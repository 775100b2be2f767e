"""The floors hold: pipeline/ orchestrates and imports stages/; a stage imports vision/ (and stages.base),
never pipeline/; vision/ imports nothing of ours above it; scenes/ only vision/. No import circles, no
private name imported across modules, no sys.path edits."""
from __future__ import annotations

import ast
from pathlib import Path

from conftest import ROOT

PACKAGES = ("pipeline", "stages", "vision", "scenes", "bench")


def modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for path in (ROOT / pkg).rglob("*.py"):
            if "node_modules" in path.parts:
                continue
            name = ".".join(path.relative_to(ROOT).with_suffix("").parts)
            out[name.removesuffix(".__init__")] = path
    return out


MODULES = modules()


def resolve(name: str) -> str | None:
    while name:
        if name in MODULES:
            return name
        name = name.rpartition(".")[0]
    return None


def imports(mod: str) -> list[tuple[str, list[str], int]]:
    """(imported module of ours, the names taken from it, line) for every import, inside functions too."""
    path = MODULES[mod]
    package = mod if path.name == "__init__.py" else mod.rpartition(".")[0]
    out = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out += [(r, [], node.lineno) for a in node.names if (r := resolve(a.name))]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")
                parts = parts[: len(parts) - node.level + 1]
                base = ".".join(parts + ([base] if base else []))
            target = resolve(base)
            for a in node.names:
                sub = resolve(f"{base}.{a.name}")
                if sub and sub != target and sub.endswith("." + a.name):
                    out.append((sub, [], node.lineno))  # a module taken from a package
                elif target:
                    out.append((target, [a.name], node.lineno))
    return out


GRAPH = {m: imports(m) for m in MODULES}


def test_each_floor_imports_only_the_floors_below_it():
    allowed = {"vision": {"vision"}, "scenes": {"scenes", "vision"}, "stages": {"stages", "vision"},
               "pipeline": {"pipeline", "stages", "vision", "scenes"},
               "bench": {"bench", "pipeline", "stages", "vision", "scenes"}}
    wrong = [f"{MODULES[m].relative_to(ROOT)}:{line} imports {t}" for m, deps in GRAPH.items()
             for t, _, line in deps if t.split(".")[0] not in allowed[m.split(".")[0]]]
    assert not wrong, "\n".join(wrong)


def test_there_is_no_import_circle():
    edges = {m: {t for t, _, _ in deps if t != m and not (MODULES[t].name == "__init__.py" and m.startswith(t + "."))}
             for m, deps in GRAPH.items()}
    index, low, stack, on, circles = {}, {}, [], set(), []

    def visit(v):  # Tarjan's strongly connected components
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in edges[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                circles.append(" <-> ".join(sorted(comp)))

    for v in edges:
        if v not in index:
            visit(v)
    assert not circles, circles


def test_no_private_name_is_imported_across_modules():
    private = [f"{MODULES[m].relative_to(ROOT)}:{line} takes {t}.{n}" for m, deps in GRAPH.items()
               for t, names, line in deps for n in names
               if n.startswith("_") and not n.startswith("__") and t != m]
    assert not private, "\n".join(private)


def test_no_code_edits_sys_path():
    edits = [str(p.relative_to(ROOT)) for p in MODULES.values() if "sys.path.insert" in p.read_text()]
    assert not edits, edits
