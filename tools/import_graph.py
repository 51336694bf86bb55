"""The package's import picture: rooms, arrows, arrows that run back up, circles, big files.

A *room* is a sub-package of ``pldt_bench`` (``pldt_bench/data/``) or a top-level module
(``pldt_bench/io.py``); an *arrow* is one room importing another; *floors* (``FLOORS`` below)
are the order the architecture intends — a room may import only from its own floor or below,
so an arrow to a higher floor "runs back up". A *circle* is a set of modules that import each
other (a strongly connected component of the module graph, lazy imports included).

    python tools/import_graph.py            # the summary
    python tools/import_graph.py --verbose  # every back-up arrow, circle, long function and lazy import
    python tools/import_graph.py --json     # the counts as JSON (tests/test_architecture.py reads them)

Issue 15 measures its before and after with this script; docs/architecture.md draws the floors.
"""

from __future__ import annotations

import argparse
import ast
import json
import sys
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1] / "pldt_bench"
PACKAGE = "pldt_bench"

# The intended floors, bottom (0) to top. A room not listed is reported as unplaced.
FLOORS: dict[str, int] = {
    "__init__": 2,  # `import pldt_bench` registers the environments with Gymnasium
    "paths": 0,
    "text": 0,
    "version": 0,
    "errors": 0,
    "io": 0,
    "provenance": 0,
    "precision": 0,
    "catalog": 1,
    "scoring": 2,
    "environments": 2,
    "data": 3,
    "algos": 4,
    "training": 5,
    "evaluation": 5,
    "results": 5,
    "runner": 6,
    "report": 6,
    "zoo": 6,
    "bench": 6,
    "cli": 7,
}
LONG_FILE = 600  # lines
LONG_FUNCTION = 80  # lines


@dataclass
class Picture:
    modules: dict[str, Path] = field(default_factory=dict)
    edges: dict[str, set[str]] = field(default_factory=lambda: defaultdict(set))
    lazy: list[tuple[str, int, str]] = field(default_factory=list)  # (module, line, target)
    long_functions: list[tuple[str, str, int]] = field(default_factory=list)
    long_files: list[tuple[str, int]] = field(default_factory=list)


def module_name(path: Path, root: Path = ROOT) -> str:
    rel = path.relative_to(root.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def room(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "__init__"


def _resolve(module: str, is_pkg: bool, node: ast.ImportFrom) -> str:
    if node.level == 0:
        return node.module or ""
    base = module.split(".") if is_pkg else module.split(".")[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def _targets(module: str, is_pkg: bool, node: ast.AST, known: set[str]) -> list[str]:
    names: list[str] = []
    if isinstance(node, ast.Import):
        names = [a.name for a in node.names]
    elif isinstance(node, ast.ImportFrom):
        base = _resolve(module, is_pkg, node)
        names = [f"{base}.{a.name}" if f"{base}.{a.name}" in known else base for a in node.names]
    out = []
    for name in names:
        if name != PACKAGE and not name.startswith(PACKAGE + "."):
            continue
        while name not in known and "." in name:  # pldt_bench.data.cache.X -> pldt_bench.data.cache
            name = name.rsplit(".", 1)[0]
        if name in known and name != module:
            out.append(name)
    return out


def _in_type_checking(parents: list[ast.AST]) -> bool:
    return any(isinstance(p, ast.If) and "TYPE_CHECKING" in ast.unparse(p.test) for p in parents)


def scan(root: Path = ROOT) -> Picture:
    pic = Picture()
    for path in sorted(root.rglob("*.py")):
        pic.modules[module_name(path, root)] = path
    known = set(pic.modules)
    for module, path in pic.modules.items():
        text = path.read_text(encoding="utf-8")
        n_lines = text.count("\n") + 1
        if n_lines > LONG_FILE:
            pic.long_files.append((module, n_lines))
        tree = ast.parse(text, filename=str(path))
        is_pkg = path.name == "__init__.py"

        def visit(
            node: ast.AST, parents: list[ast.AST], module: str = module, is_pkg: bool = is_pkg
        ) -> None:
            for child in ast.iter_child_nodes(node):
                if isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef):
                    length = (child.end_lineno or child.lineno) - child.lineno + 1
                    if length > LONG_FUNCTION:
                        pic.long_functions.append((module, child.name, length))
                if isinstance(child, ast.Import | ast.ImportFrom) and not _in_type_checking(
                    [*parents, node]
                ):
                    in_function = any(
                        isinstance(p, ast.FunctionDef | ast.AsyncFunctionDef)
                        for p in [*parents, node]
                    )
                    for target in _targets(module, is_pkg, child, known):
                        pic.edges[module].add(target)
                        if in_function:
                            pic.lazy.append((module, child.lineno, target))
                visit(child, [*parents, node], module, is_pkg)

        visit(tree, [])
    return pic


def circles(edges: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []
    counter = 0
    nodes = sorted(set(edges) | {t for ts in edges.values() for t in ts})
    for start in nodes:
        if start in index:
            continue
        work = [(start, iter(sorted(edges.get(start, ()))))]
        index[start] = low[start] = counter
        counter += 1
        stack.append(start)
        on_stack.add(start)
        while work:
            node, it = work[-1]
            advanced = False
            for nxt in it:
                if nxt not in index:
                    index[nxt] = low[nxt] = counter
                    counter += 1
                    stack.append(nxt)
                    on_stack.add(nxt)
                    work.append((nxt, iter(sorted(edges.get(nxt, ())))))
                    advanced = True
                    break
                if nxt in on_stack:
                    low[node] = min(low[node], index[nxt])
            if advanced:
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[node])
            if low[node] == index[node]:
                comp = []
                while True:
                    w = stack.pop()
                    on_stack.discard(w)
                    comp.append(w)
                    if w == node:
                        break
                if len(comp) > 1:
                    out.append(sorted(comp))
    return sorted(out)


def summary(pic: Picture) -> dict[str, object]:
    room_edges: set[tuple[str, str]] = set()
    for src, targets in pic.edges.items():
        for t in targets:
            if room(src) != room(t):
                room_edges.add((room(src), room(t)))
    rooms = sorted({room(m) for m in pic.modules})
    back_up = sorted(
        (a, b) for a, b in room_edges if a in FLOORS and b in FLOORS and FLOORS[b] > FLOORS[a]
    )
    sites = sorted({(m, line) for m, line, _ in pic.lazy})  # one per import statement
    return {
        "rooms": len(rooms),
        "unplaced_rooms": [r for r in rooms if r not in FLOORS],
        "arrows": len(room_edges),
        "arrows_back_up": [f"{a} -> {b}" for a, b in back_up],
        "circles": [" <-> ".join(c) for c in circles(pic.edges)],
        "files_over_600_lines": [f"{m} ({n})" for m, n in sorted(pic.long_files)],
        "functions_over_80_lines": [f"{m}.{f} ({n})" for m, f, n in sorted(pic.long_functions)],
        "lazy_own_imports": len(sites),
        "lazy_own_import_sites": [f"{m}:{line}" for m, line in sites],
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--json", action="store_true", help="print the counts as JSON")
    parser.add_argument("--verbose", action="store_true", help="list every finding")
    args = parser.parse_args(argv)
    s = summary(scan())
    if args.json:
        print(json.dumps(s, indent=2))
        return 0
    print(f"rooms: {s['rooms']}  arrows: {s['arrows']}")
    for key in (
        "arrows_back_up",
        "circles",
        "files_over_600_lines",
        "functions_over_80_lines",
        "unplaced_rooms",
    ):
        items = s[key]
        assert isinstance(items, list)
        print(f"{key.replace('_', ' ')}: {len(items)}")
        if args.verbose or key in ("arrows_back_up", "circles", "files_over_600_lines"):
            for item in items:
                print(f"  {item}")
    print(f"imports of pldt_bench's own modules inside functions: {s['lazy_own_imports']}")
    if args.verbose:
        for item in s["lazy_own_import_sites"]:  # type: ignore[union-attr]
            print(f"  {item}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
