#!/usr/bin/env python3
"""Lines of code of a Rust source tree: non-blank, non-comment (`//`, `///`, `//!`), outside test code
(`#[cfg(test)]` items and `tests.rs` / `*_tests.rs` files).

Usage: python3 tools/loc.py DIR [--top N]     e.g. python3 tools/loc.py daemon/src --top 10
"""
import os
import sys


def code_lines(text):
    """The lines of `text` outside test code (`#[cfg(test)]` items), comments and blank lines dropped."""
    out, skip, depth, pending = [], False, 0, False
    for line in text.split('\n'):
        s = line.strip()
        if skip:
            depth += line.count('{') - line.count('}')
            if depth <= 0:
                skip = False
            continue
        if s.startswith('#[cfg(test)]'):
            pending = True
            continue
        if pending:
            pending = False
            if s.startswith('mod ') and s.endswith(';'):
                continue
            depth = line.count('{') - line.count('}')
            if depth > 0:
                skip = True
            continue
        if not s or s.startswith('//'):
            continue
        out.append(line)
    return out


def count(path):
    return len(code_lines(open(path).read()))


def main():
    args = sys.argv[1:]
    if not args:
        sys.exit(__doc__)
    top = int(args[args.index('--top') + 1]) if '--top' in args else 0
    root = args[0]
    rows = []
    for d, _, files in os.walk(root):
        for f in files:
            if f.endswith('.rs') and f != 'tests.rs' and not f.endswith('_tests.rs'):
                p = os.path.join(d, f)
                rows.append((count(p), p))
    for c, p in sorted(rows, reverse=True)[:top]:
        print(f'{c:6} {p}')
    print(f'{sum(c for c, _ in rows)} lines of code in {root}')


if __name__ == '__main__':
    main()
