"""The package's structure in numbers: modules per folder, import circles, imports that run
back up the layers, functions over 80 lines.

    python scripts/structure.py [--layers]

Layers, lowest first (a module may import its own layer and those below): the foundation
(errors, fileio, seeding, geometry, markdown, progress, names, stopping, crash, config, versions,
process_setup), data, sim, model,
uncertainty, eval, acquire, pool (beside it the settings tree, which composes every
section), the orchestration (backends, experiment, memo, api, footprint), study,
commands and cli. Every import executed counts, also those inside functions (not those
under ``if TYPE_CHECKING:``).
"""

from __future__ import annotations

import ast
import sys
from collections import Counter, defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1] / "alwork"
LAYERS = [
    {"errors", "fileio", "seeding", "geometry", "geometry_torch", "markdown", "progress", "runtime", "config",
     "names", "stopping", "crash", "entry_points", "ranks", "process_setup", "versions", "__init__"},
    {"data"},
    {"sim"},
    {"model"},
    {"uncertainty"},
    {"eval"},
    {"acquire"},
    {"pool"},
    {"backends", "experiment", "memo", "api", "footprint"},
    {"study"},
    {"commands"},
    {"cli", "__main__"},
]


def layer(module: str) -> int:
    if module.split(".")[-1] == "settings":  # the tree of every section composes the layers below
        return 7
    head = module.split(".")[1] if "." in module else "__init__"
    for i, names in enumerate(LAYERS):
        if head in names:
            return i
    return len(LAYERS)  # unknown: treated as the top, so it never counts as running back up


def modules() -> dict[str, Path]:
    out = {}
    for path in sorted(ROOT.rglob("*.py")):
        rel = path.relative_to(ROOT.parent).with_suffix("")
        parts = list(rel.parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        if "migrations" in parts:
            continue
        out[".".join(parts)] = path
    return out


def _runtime_nodes(tree: ast.AST):
    """Every node but those under ``if TYPE_CHECKING:`` (imports for annotations only,
    never executed)."""
    stack = [tree]
    while stack:
        node = stack.pop()
        yield node
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.If) and getattr(child.test, "id", None) == "TYPE_CHECKING":
                stack.extend(child.orelse)
                continue
            stack.append(child)


def imports(path: Path, names: set[str]) -> set[str]:
    tree = ast.parse(path.read_text())
    found = set()
    for node in _runtime_nodes(tree):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("alwork"):
            for alias in node.names:
                full = f"{node.module}.{alias.name}"
                found.add(full if full in names else node.module)
        elif isinstance(node, ast.Import):
            found.update(a.name for a in node.names if a.name.startswith("alwork"))
    return {n for n in found if n in names}


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index, low, stack, on, out, counter = {}, {}, [], set(), [], [0]
    sys.setrecursionlimit(10000)

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph[v]:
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
                out.append(sorted(comp))

    for v in graph:
        if v not in index:
            visit(v)
    return out


def long_functions(path: Path, limit: int = 80) -> list[tuple[str, int]]:
    tree = ast.parse(path.read_text())
    return [(n.name, n.end_lineno - n.lineno + 1) for n in ast.walk(tree)
            if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef)) and n.end_lineno - n.lineno + 1 > limit]


def main() -> None:
    mods = modules()
    names = set(mods)
    # A package's __init__ re-exporting its own modules is not a circle of concepts.
    graph = {m: {d for d in imports(p, names) if d != m and not m.startswith(d + ".")} for m, p in mods.items()}
    per_folder = Counter(m.rsplit(".", 1)[0] if mods[m].name != "__init__.py" else m for m in mods
                         if mods[m].name != "__init__.py")
    print("| folder | modules |\n| --- | --- |")
    for folder, n in sorted(per_folder.items()):
        print(f"| {folder} | {n} |")
    edges = [(a, b) for a, deps in graph.items() for b in deps]
    up = [(a, b) for a, b in edges if layer(b) > layer(a)]
    circles = cycles(graph)
    longs = [(m, f, n) for m, p in mods.items() for f, n in long_functions(p)]
    print(f"\nmodules: {len(mods)}; imports: {len(edges)}; running back up: {len(up)}; "
          f"import circles: {len(circles)}; functions over 80 lines: {len(longs)}")
    for a, b in up:
        print(f"  up: {a} -> {b}")
    for c in circles:
        print(f"  circle: {' <-> '.join(c)}")
    for m, f, n in sorted(longs, key=lambda t: -t[2]):
        print(f"  long: {m}.{f} {n} lines")
    lines = defaultdict(int)
    for m, p in mods.items():
        lines[m] = len(p.read_text().splitlines())
    big = [(m, n) for m, n in lines.items() if n > 500]
    print(f"modules over 500 lines: {len(big)} {big}")


if __name__ == "__main__":
    main()
