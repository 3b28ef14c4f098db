"""The package's import structure: no import circle, and no module importing from a layer above its own.

Layers, bottom to top (a module may import its own layer and the ones below):

0. top-level leaf helpers (``mvg_ros.errors``, ``mvg_ros.topics``, ``mvg_ros.jsonout``, ...)
1. ``mvg_ros.core``
2. ``mvg_ros.ros``
3. ``mvg_ros.bag``
4. ``mvg_ros.report``, ``mvg_ros.viz``
5. ``mvg_ros.bench`` and the top-level command modules (``mvg_ros.cli``, ``demo``, ``*_cli``)

Every import statement counts: module level, inside functions, under ``if TYPE_CHECKING:``, in
``try``: the whole file is walked with ast, nothing is imported. ``importlib.import_module`` with a
computed name (``mvg_ros.cli`` dispatching to its commands) is not an import statement and is not
seen.
"""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = 'mvg_ros'
ROOT = Path(__file__).resolve().parent.parent / PACKAGE

#: top-level modules that are commands (layer 5), besides every ``*_cli`` module; every other
#: top-level module is a leaf helper (layer 0)
TOP_LEVEL_COMMANDS = {'cli', 'demo'}
SUBPACKAGE_LAYERS = {'core': 1, 'ros': 2, 'bag': 3, 'report': 4, 'viz': 4, 'bench': 5}
LAYER_NAMES = ['leaf helpers', 'core', 'ros', 'bag', 'report/viz', 'bench/commands']


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT.parent).with_suffix('').parts)
    if parts[-1] == '__init__':
        parts.pop()
    return '.'.join(parts)


def layer_of(module: str) -> int:
    parts = module.split('.')
    if len(parts) == 1:  # the package itself (its __init__)
        return 0
    if len(parts) == 2 and parts[1] not in SUBPACKAGE_LAYERS:
        return 5 if parts[1] in TOP_LEVEL_COMMANDS or parts[1].endswith('_cli') else 0
    return SUBPACKAGE_LAYERS[parts[1]]


def discover() -> dict[str, Path]:
    return {module_name(p): p for p in sorted(ROOT.rglob('*.py'))}


def _resolve(name: str, modules: dict[str, Path]) -> str | None:
    """The module of the package that importing ``name`` loads last (``a.b.c`` -> ``a.b`` if c is not one)."""
    while name:
        if name in modules:
            return name
        name = name.rpartition('.')[0]
    return None


def imports_of(module: str, path: Path, modules: dict[str, Path]) -> set[str]:
    """Every module of the package that ``module``'s import statements name, wherever they stand."""
    is_package = path.name == '__init__.py'
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name == PACKAGE or alias.name.startswith(PACKAGE + '.'):
                    if (target := _resolve(alias.name, modules)) is not None:
                        found.add(target)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base_parts = module.split('.') if is_package else module.split('.')[:-1]
                base_parts = base_parts[: len(base_parts) - (node.level - 1)]
                base = '.'.join(base_parts + ([node.module] if node.module else []))
            else:
                base = node.module or ''
            if not (base == PACKAGE or base.startswith(PACKAGE + '.')):
                continue
            for alias in node.names:  # `from mvg_ros.bag import io` names the module mvg_ros.bag.io
                full = f'{base}.{alias.name}'
                target = full if full in modules else _resolve(base, modules)
                if target is not None:
                    found.add(target)
    found.discard(module)
    return found


def import_graph() -> dict[str, set[str]]:
    modules = discover()
    return {name: imports_of(name, path, modules) for name, path in modules.items()}


def find_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """One circle per strongly connected component of more than one module (Tarjan), as a path."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    components: list[list[str]] = []
    counter = 0

    def visit(v: str) -> None:
        nonlocal counter
        index[v] = low[v] = counter
        counter += 1
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                components.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return [_circle_in(graph, set(comp)) for comp in components]


def _circle_in(graph: dict[str, set[str]], comp: set[str]) -> list[str]:
    """A shortest circle through the first module of a strongly connected component (breadth first)."""
    start = min(comp)
    parents: dict[str, str] = {}
    frontier = [start]
    while frontier:
        nxt = []
        for v in frontier:
            for w in sorted(graph[v] & comp):
                if w == start:
                    path = [v]
                    while path[-1] != start:
                        path.append(parents[path[-1]])
                    return [start, *reversed(path[:-1]), start] if len(path) > 1 else [start, v, start]
                if w not in parents:
                    parents[w] = v
                    nxt.append(w)
        frontier = nxt
    return sorted(comp)  # not reached: a strongly connected component has a circle


def upward_edges(graph: dict[str, set[str]]) -> list[str]:
    return [
        f'{src} ({LAYER_NAMES[layer_of(src)]}) -> {dst} ({LAYER_NAMES[layer_of(dst)]})'
        for src in sorted(graph)
        for dst in sorted(graph[src])
        if layer_of(dst) > layer_of(src)
    ]


def test_graph_sees_function_level_and_relative_imports(tmp_path: Path) -> None:
    """The parser itself: imports inside functions, TYPE_CHECKING blocks and relative imports count."""
    pkg = tmp_path / PACKAGE
    (pkg / 'bag').mkdir(parents=True)
    (pkg / '__init__.py').write_text('')
    (pkg / 'bag' / '__init__.py').write_text('')
    (pkg / 'cli.py').write_text('')
    (pkg / 'bag' / 'io.py').write_text(
        'from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from mvg_ros.bag import repair\n'
    )
    (pkg / 'bag' / 'repair.py').write_text('def f():\n    from . import io\n    from ..cli import main\n')
    modules = {
        '.'.join(p.relative_to(tmp_path).with_suffix('').parts).removesuffix('.__init__'): p
        for p in pkg.rglob('*.py')
    }
    graph = {name: imports_of(name, path, modules) for name, path in modules.items()}
    assert graph['mvg_ros.bag.io'] == {'mvg_ros.bag.repair'}
    assert graph['mvg_ros.bag.repair'] == {'mvg_ros.bag.io', 'mvg_ros.cli'}
    assert find_cycles(graph) == [['mvg_ros.bag.io', 'mvg_ros.bag.repair', 'mvg_ros.bag.io']]
    assert upward_edges(graph) == ['mvg_ros.bag.repair (bag) -> mvg_ros.cli (bench/commands)']


def test_no_import_cycle() -> None:
    cycles = find_cycles(import_graph())
    assert not cycles, 'import circles:\n' + '\n'.join('  ' + ' -> '.join(c) for c in cycles)


def test_no_import_up_the_layers() -> None:
    edges = upward_edges(import_graph())
    assert not edges, 'imports from a higher layer:\n' + '\n'.join('  ' + e for e in edges)
