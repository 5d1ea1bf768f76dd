#!/usr/bin/env python3
"""Import circles between the top-level modules of each workspace crate (test code excluded).

A module `a` depends on `b` when code of `a` (its file or directory) names `crate::b`. Prints every
strongly connected group of more than one module; exits 1 if there is one.
Usage: python3 tools/module_cycles.py [crate-dir ...]   (default: every crate of the workspace)
"""
import os, re, sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from loc import code_lines  # noqa: E402  (one reading of "outside test code" for both tools)


def strip_tests(text):
    return '\n'.join(code_lines(text))


def crate_graph(src):
    graph = {}
    for d, _, files in os.walk(src):
        for f in files:
            if not f.endswith('.rs') or f == 'tests.rs' or f.endswith('_tests.rs'):
                continue
            rel = os.path.relpath(os.path.join(d, f), src)
            top = rel.split(os.sep)[0].removesuffix('.rs')
            if top in ('lib', 'main'):
                continue
            text = strip_tests(open(os.path.join(d, f)).read())
            deps = set(re.findall(r'\bcrate::([a-z_][a-z0-9_]*)', text))
            # `super::` that reaches the crate root names a top-level module too.
            depth = rel.count(os.sep)
            if depth == 0 or (depth == 1 and f == 'mod.rs'):
                deps |= set(re.findall(r'\bsuper::([a-z_][a-z0-9_]*)', text))
            elif depth == 1:
                deps |= set(re.findall(r'\bsuper::super::([a-z_][a-z0-9_]*)', text))
            graph.setdefault(top, set()).update(x for x in deps if x != top)
    return graph

def sccs(graph):
    index, low, stack, on, out, i = {}, {}, [], set(), [], [0]
    def visit(v):
        index[v] = low[v] = i[0]; i[0] += 1; stack.append(v); on.add(v)
        for w in graph.get(v, ()):
            if w not in graph:
                continue
            if w not in index:
                visit(w); low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop(); on.discard(w); comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))
    sys.setrecursionlimit(10000)
    for v in list(graph):
        if v not in index:
            visit(v)
    return out

root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
crates = sys.argv[1:] or [c for c in ('protocol', 'model', 'config', 'host', 'sim', 'core', 'report', 'daemon', 'tests')]
bad = False
for c in crates:
    src = os.path.join(root, c, 'src')
    if not os.path.isdir(src):
        continue
    for comp in sccs(crate_graph(src)):
        bad = True
        print(f'{c}: import circle among {", ".join(comp)}')
print('no import circle' if not bad else '')
sys.exit(1 if bad else 0)
