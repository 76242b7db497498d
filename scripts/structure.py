#!/usr/bin/env python3
"""The house's shape, checked from the sources (docs/architecture.md).

  structure.py cycles [ROOT]   the `crate::` graph between the top-level modules of every crate
                               under ROOT; prints each cycle, exit 1 if there is one
  structure.py sizes [ROOT]    functions over 120 lines outside tests, main.rs over 100 lines,
                               files over 800 lines of code before their tests; prints them
                               (a report: exit 0)
  structure.py graph [ROOT] OUT.svg
                               the workspace's crates and their path dependencies
                               (`cargo metadata`), drawn in layers

Only the Python standard library: CI runs `cycles` from tests/scripts.rs.
"""

import json
import os
import re
import subprocess
import sys
from pathlib import Path

SKIP_DIRS = {"target", ".git", "node_modules", ".venv", ".venv-test"}


def crates(root):
    """(crate dir, [root files]) for every package with src/lib.rs or src/main.rs under root."""
    out = []
    for dirpath, dirnames, filenames in os.walk(root):
        dirnames[:] = sorted(d for d in dirnames if d not in SKIP_DIRS and not d.startswith("."))
        if "Cargo.toml" in filenames:
            src = Path(dirpath) / "src"
            roots = [src / f for f in ("lib.rs", "main.rs") if (src / f).exists()]
            if roots:
                out.append((Path(dirpath), roots))
    return out


def strip_comments_and_strings(text):
    """The code without comments, string and char literals (their newlines kept)."""
    out, i, n = [], 0, len(text)
    while i < n:
        c = text[i]
        if text.startswith("//", i):
            j = text.find("\n", i)
            i = n if j < 0 else j
        elif text.startswith("/*", i):
            depth, i = 1, i + 2
            while i < n and depth:
                if text.startswith("/*", i):
                    depth, i = depth + 1, i + 2
                elif text.startswith("*/", i):
                    depth, i = depth - 1, i + 2
                else:
                    out.append("\n" if text[i] == "\n" else "")
                    i += 1
        elif c == "r" and re.match(r'r#*"', text[i:i + 10]) and not re.match(r"\w", text[i - 1:i] or " "):
            m = re.match(r'r(#*)"', text[i:])
            end = text.find('"' + m.group(1), i + len(m.group(0)))
            end = n if end < 0 else end + 1 + len(m.group(1))
            out.append('""' + "\n" * text.count("\n", i, end))
            i = end
        elif c == '"':
            j = i + 1
            while j < n and text[j] != '"':
                j += 2 if text[j] == "\\" else 1
            out.append('""' + "\n" * text.count("\n", i, j))
            i = j + 1
        elif c == "'":
            m = re.match(r"'(\\.|\\u\{[0-9a-fA-F]+\}|\\x..|[^\\'])'", text[i:])
            if m:
                out.append("' '")
                i += len(m.group(0))
            else:  # a lifetime
                out.append(c)
                i += 1
        else:
            out.append(c)
            i += 1
    return "".join(out)


def module_files(crate_dir, roots):
    """{top-level module: [files]} of one crate; the root files are module ''."""
    src = crate_dir / "src"
    mods = {"": list(roots)}
    for root in roots:
        code = strip_comments_and_strings(root.read_text())
        for name in re.findall(r"^\s*(?:pub(?:\([^)]*\))?\s+)?mod\s+(\w+)\s*;", code, re.M):
            files = []
            if (src / f"{name}.rs").exists():
                files.append(src / f"{name}.rs")
            if (src / name).is_dir():
                files += sorted((src / name).rglob("*.rs"))
            if files:
                mods[name] = files
    return mods


def module_graph(crate_dir, roots):
    """{module: {modules it names through `crate::` (or `super::` from a top-level file)}}."""
    mods = module_files(crate_dir, roots)
    names = set(mods) - {""}
    graph = {m: set() for m in names}
    for m in names:
        for f in mods[m]:
            raw = f.read_text()
            # tests are leaves: what a module's tests use is not a dependency of the module
            raw = "\n".join(raw.split("\n")[:test_start(raw.split("\n"))])
            code = strip_comments_and_strings(raw)
            used = set(re.findall(r"\bcrate::(\w+)", code))
            # crate::{a, b::c} groups
            for group in re.findall(r"\bcrate::\{([^}]*)\}", code):
                used |= set(re.findall(r"(?:^|,)\s*(\w+)", group))
            top = f.parent == crate_dir / "src" or (
                f.name == "mod.rs" and f.parent.parent == crate_dir / "src")
            if top:  # there `super::` is the crate root
                used |= set(re.findall(r"\bsuper::(\w+)", code))
            graph[m] |= (used & names) - {m}
    return graph


def cycles_of(graph):
    """Strongly connected components with more than one module (Tarjan)."""
    index, low, stack, on, out, counter = {}, {}, [], set(), [], [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in sorted(graph[v]):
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

    sys.setrecursionlimit(10000)
    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def cmd_cycles(root):
    found = 0
    for crate_dir, roots in crates(root):
        graph = module_graph(crate_dir, roots)
        for comp in cycles_of(graph):
            found += 1
            edges = [f"{a} -> {b}" for a in comp for b in sorted(graph[a]) if b in comp]
            print(f"cycle in {crate_dir.relative_to(root)}: {', '.join(comp)} ({'; '.join(edges)})")
    if found:
        print(f"structure.py cycles: {found} module cycle(s); break them (docs/architecture.md)")
        return 1
    print(f"structure.py cycles: no cycle between the top-level modules of {len(crates(root))} crates")
    return 0


FN = re.compile(r"^(\s*)(?:pub(?:\([^)]*\))?\s+)?(?:const\s+)?(?:async\s+)?(?:unsafe\s+)?"
                r"(?:extern\s+\"C\"\s+)?fn\s+(\w+)", re.M)


def test_start(lines):
    """The first line of a file's tests (`#[cfg(test)]` at the start of a line), else len."""
    for i, line in enumerate(lines):
        if line.startswith("#[cfg(test)]"):
            return i
    return len(lines)


def long_functions(code_lines, limit):
    """(name, first line, length) of every function longer than `limit` lines."""
    text = "\n".join(code_lines)
    out = []
    for m in FN.finditer(text):
        start_line = text.count("\n", 0, m.start())
        j = m.end()
        depth = 0
        # the body's opening brace: the first `{` at depth 0 of parentheses/brackets, unless
        # a `;` comes first (a declaration without a body)
        paren = 0
        while j < len(text):
            ch = text[j]
            if ch in "([":
                paren += 1
            elif ch in ")]":
                paren -= 1
            elif ch == ";" and paren == 0:
                j = -1
                break
            elif ch == "{" and paren == 0:
                break
            j += 1
        if j < 0 or j >= len(text):
            continue
        k = j
        while k < len(text):
            if text[k] == "{":
                depth += 1
            elif text[k] == "}":
                depth -= 1
                if depth == 0:
                    break
            k += 1
        length = text.count("\n", m.start(), k) + 1
        if length > limit:
            out.append((m.group(2), start_line + 1, length))
    return out


def code_lines_before_tests(path):
    raw = path.read_text().split("\n")
    code = strip_comments_and_strings(path.read_text()).split("\n")
    end = test_start(raw)
    return code[:end], sum(1 for line in code[:end] if line.strip())


def cmd_sizes(root):
    rows = []
    for crate_dir, _ in crates(root):
        for f in sorted((crate_dir / "src").rglob("*.rs")):
            rel = f.relative_to(root)
            code, loc = code_lines_before_tests(f)
            for name, line, length in long_functions(code, 120):
                rows.append(f"{rel}:{line}: fn {name} is {length} lines (limit 120)")
            if f.name == "main.rs" and len(f.read_text().split("\n")) - 1 > 100:
                rows.append(f"{rel}: main.rs has {len(f.read_text().splitlines())} lines (limit 100)")
            if loc > 800:
                rows.append(f"{rel}: {loc} lines of code before its tests (limit 800)")
    for r in rows:
        print(r)
    print(f"structure.py sizes: {len(rows)} over a limit")
    return 0


def cmd_graph(root, out):
    meta = json.loads(subprocess.run(
        ["cargo", "metadata", "--format-version", "1", "--no-deps", "--offline"],
        cwd=root, check=True, capture_output=True, text=True).stdout)
    names = {p["name"] for p in meta["packages"]}
    deps = {p["name"]: sorted({d["name"] for d in p["dependencies"]
                               if d["name"] in names and d.get("kind") in (None, "normal")})
            for p in meta["packages"]}
    level = {}

    def depth(n):
        if n not in level:
            level[n] = 1 + max((depth(d) for d in deps[n]), default=-1)
        return level[n]

    for n in deps:
        depth(n)
    rows = {}
    for n in sorted(deps):
        rows.setdefault(level[n], []).append(n)
    bw, bh, gap, vgap = 150, 36, 30, 60
    width = max(len(r) for r in rows.values()) * (bw + gap) + gap + 25 * len(rows)
    height = len(rows) * (bh + vgap) + vgap
    pos = {}
    for lv, names_ in rows.items():
        y = height - vgap - lv * (bh + vgap) - bh
        x0 = (width - len(names_) * (bw + gap) + gap) / 2
        for i, n in enumerate(names_):
            pos[n] = (x0 + i * (bw + gap), y)
    svg = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}" '
           f'font-family="sans-serif" font-size="13">',
           '<defs><marker id="a" viewBox="0 0 10 10" refX="10" refY="5" markerWidth="7" '
           'markerHeight="7" orient="auto"><path d="M0,0 L10,5 L0,10 z" fill="#555"/></marker></defs>',
           f'<rect width="{width}" height="{height}" fill="white"/>']
    for n, ds in sorted(deps.items()):
        x, y = pos[n]
        for d in ds:
            dx, dy = pos[d]
            x1, y1, x2, y2 = x + bw / 2, y + bh, dx + bw / 2, dy
            span = level[n] - level[d]
            if span > 1:  # past the layers between: bow out to the right of their boxes
                x1, x2 = x + bw, dx + bw
                c = max(x1, x2) + 25 * span
                svg.append(f'<path d="M{x1},{y1 - bh / 2} C{c},{y1} {c},{y2} {x2},{y2 + bh / 2}" '
                           'fill="none" stroke="#999" marker-end="url(#a)"/>')
                continue
            svg.append(f'<line x1="{x1}" y1="{y1}" x2="{x2}" y2="{y2}" '
                       'stroke="#555" marker-end="url(#a)"/>')
    for n, (x, y) in sorted(pos.items()):
        svg.append(f'<rect x="{x}" y="{y}" width="{bw}" height="{bh}" rx="6" fill="#e8f1fa" '
                   'stroke="#0072b2"/>')
        svg.append(f'<text x="{x + bw / 2}" y="{y + bh / 2 + 5}" text-anchor="middle">{n}</text>')
    svg.append("</svg>")
    Path(out).write_text("\n".join(svg) + "\n")
    print(f"structure.py graph: {len(deps)} crates in {len(rows)} layers -> {out}")
    return 0


def main(argv):
    if len(argv) < 2 or argv[1] not in ("cycles", "sizes", "graph"):
        print(__doc__.strip(), file=sys.stderr)
        return 2
    if argv[1] == "graph":
        if len(argv) not in (3, 4):
            print("structure.py graph [ROOT] OUT.svg: give the output file", file=sys.stderr)
            return 2
        root = Path(argv[2]) if len(argv) == 4 else Path(__file__).resolve().parent.parent
        return cmd_graph(root, argv[-1])
    root = Path(argv[2]) if len(argv) > 2 else Path(__file__).resolve().parent.parent
    if not root.is_dir():
        print(f"structure.py: {root} is not a directory; give the repository's root", file=sys.stderr)
        return 2
    return cmd_cycles(root) if argv[1] == "cycles" else cmd_sizes(root)


if __name__ == "__main__":
    sys.exit(main(sys.argv))
