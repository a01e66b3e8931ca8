"""The house's figures (issue 15): files over N lines, functions over M lines, and import cycles
between modules of lvmd, drivers and sims (module-level imports, and all imports including those
inside functions), from the source with `ast`, nothing imported.

    python scripts/house.py [--files 400] [--functions 60] [--check]

`--check` exits 1 if a file exceeds 500 lines, a function 100 lines, or a module-level cycle exists.
"""

from __future__ import annotations

import argparse
import ast
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("lvmd", "drivers", "sims")


def modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for p in sorted((ROOT / pkg).rglob("*.py")):
            rel = p.relative_to(ROOT).with_suffix("")
            name = ".".join(rel.parts[:-1] if rel.name == "__init__" else rel.parts)
            out[name] = p
    return out


def _resolve(name: str, known: dict[str, Path]) -> str | None:
    while name and name not in known:
        name = name.rpartition(".")[0]
    return name or None


def imports(path: Path, mod: str, known: dict[str, Path]) -> tuple[set[str], set[str]]:
    """(module-level imports, imports anywhere) of `mod`, as known module names."""
    tree = ast.parse(path.read_text(), str(path))
    top, every = set(), set()
    pkg = mod if path.name == "__init__.py" else mod.rpartition(".")[0]

    def names(node) -> list[str]:
        if isinstance(node, ast.Import):
            return [a.name for a in node.names]
        base = node.module or ""
        if node.level:
            parts = pkg.split(".")
            base = ".".join(parts[:len(parts) - node.level + 1] + ([base] if base else []))
        return [f"{base}.{a.name}" for a in node.names] + [base]

    for node in ast.walk(tree):
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            for n in names(node):
                r = _resolve(n, known)
                if r and r != mod:
                    every.add(r)
    for node in tree.body:
        stmts = [node]
        if isinstance(node, ast.If):                   # `if TYPE_CHECKING:` imports are not cycles
            test = ast.unparse(node.test)
            stmts = [] if "TYPE_CHECKING" in test else node.body + node.orelse
        if isinstance(node, ast.Try):
            stmts = node.body
        for s in stmts:
            if isinstance(s, (ast.Import, ast.ImportFrom)):
                for n in names(s):
                    r = _resolve(n, known)
                    if r and r != mod:
                        top.add(r)
    return top, every


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index, low, stack, on, out = {}, {}, [], set(), []
    counter = [0]

    def visit(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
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

    sys.setrecursionlimit(10_000)
    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def _packages(graph: dict[str, set[str]]) -> dict[str, set[str]]:
    """The graph between packages: lvmd.fusion.gls → lvmd.fusion; top-level modules stay."""
    def pkg(m: str) -> str:
        parts = m.split(".")
        return ".".join(parts[:2]) if len(parts) > 2 else m
    out: dict[str, set[str]] = {}
    for m, deps in graph.items():
        out.setdefault(pkg(m), set()).update(pkg(d) for d in deps if pkg(d) != pkg(m))
    return out


def functions(path: Path) -> list[tuple[str, int]]:
    tree = ast.parse(path.read_text(), str(path))
    out = []
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            out.append((node.name, node.end_lineno - node.lineno + 1, isinstance(node, ast.ClassDef)))
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--files", type=int, default=400, help="list files longer than this (default 400)")
    ap.add_argument("--functions", type=int, default=60, help="list functions longer than this (default 60)")
    ap.add_argument("--check", action="store_true", help="fail on files > 500 lines, functions > 100, cycles")
    args = ap.parse_args()
    known = modules()
    top, every = {}, {}
    long_files, long_funcs, long_classes = [], [], []
    for mod, path in known.items():
        top[mod], every[mod] = imports(path, mod, known)
        n = len(path.read_text().splitlines())
        if n > args.files:
            long_files.append((n, str(path.relative_to(ROOT))))
        for name, length, is_class in functions(path):
            if length > args.functions:
                (long_classes if is_class else long_funcs).append((length, f"{path.relative_to(ROOT)}:{name}"))
    print(f"files over {args.files} lines: {len(long_files)}")
    for n, p in sorted(long_files, reverse=True):
        print(f"  {n:5d} {p}")
    print(f"functions over {args.functions} lines: {len(long_funcs)}")
    for n, p in sorted(long_funcs, reverse=True):
        print(f"  {n:5d} {p}")
    print(f"classes over {args.functions} lines: {len(long_classes)}")
    for n, p in sorted(long_classes, reverse=True):
        print(f"  {n:5d} {p}")
    c_top, c_all = cycles(top), cycles(every)
    c_pkg = cycles(_packages(top))
    print(f"import cycles, module-level imports: {len(c_top)}")
    for c in c_top:
        print("  " + " ↔ ".join(c))
    print(f"import cycles, counting imports inside functions: {len(c_all)}")
    for c in c_all:
        print("  " + " ↔ ".join(c))
    print(f"import cycles between packages (lvmd.fusion, lvmd.diagnostics, …), module-level: {len(c_pkg)}")
    for c in c_pkg:
        print("  " + " ↔ ".join(c))
    if args.check:
        bad = [p for n, p in long_files if n > 500] + [p for n, p in long_funcs if n > 100] + c_top + c_all + c_pkg
        return 1 if bad else 0
    return 0


if __name__ == "__main__":
    sys.exit(main())
