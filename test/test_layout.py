"""The package's layers (manip_observer/__init__.py): every import parsed, inside functions too."""

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parent.parent / 'manip_observer'
LAYERS = ('exits', 'core', 'estimators', 'runtime', 'config', 'bag', 'ident', 'offline', 'ros',
          'studies', 'cli')
#: what each layer may import besides itself
ALLOWED = {
    'exits': set(),
    'core': set(),
    'estimators': {'core'},
    'runtime': {'core', 'estimators'},
    'config': {'core', 'estimators', 'runtime'},
    'bag': {'exits', 'core'},
    'ident': {'exits', 'core', 'config', 'bag'},
    'offline': {'exits', 'core', 'estimators', 'config', 'runtime', 'bag', 'ident'},
    'ros': {'exits', 'core', 'estimators', 'config', 'runtime', 'bag'},
    'studies': {'exits', 'core', 'estimators', 'config', 'runtime', 'bag', 'ident', 'offline'},
    'cli': {'exits', 'core', 'estimators', 'config', 'runtime', 'bag', 'ident', 'offline', 'ros',
            'studies'},
}
#: the only layers that may import rclpy or ROS message packages
ROS_LAYERS = {'ros', 'cli'}


def _modules():
    out = {}
    for path in sorted(PACKAGE.rglob('*.py')):
        parts = path.relative_to(PACKAGE.parent).with_suffix('').parts
        name = '.'.join(parts[:-1] if parts[-1] == '__init__' else parts)
        out[name] = path
    return out


MODULES = _modules()


def _layer(module: str) -> str:
    return module.split('.')[1] if '.' in module else ''


def _imports(module: str, path: Path):
    """Yield (target module, imported name or None, line, at module level) for each import."""
    tree = ast.parse(path.read_text())
    top = {id(node) for node in tree.body}
    package = module if path.name == '__init__.py' else module.rsplit('.', 1)[0]
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield alias.name, None, node.lineno, id(node) in top
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split('.')
                base = base[:len(base) - node.level + 1]
                root = '.'.join(base + ([node.module] if node.module else []))
            else:
                root = node.module or ''
            for alias in node.names:
                full = f'{root}.{alias.name}'
                if full in MODULES:
                    yield full, None, node.lineno, id(node) in top
                else:
                    yield root, alias.name, node.lineno, id(node) in top


def _own(target: str) -> str:
    """Return the package module ``target`` names (or a parent), '' when it is not ours."""
    while target and target not in MODULES:
        target = target.rsplit('.', 1)[0] if '.' in target else ''
    return target


EDGES = [(m, _own(t), name, line, at_top) for m, p in MODULES.items()
         for t, name, line, at_top in _imports(m, p) if _own(t) and _own(t) != m]


def test_every_module_is_in_a_layer():
    stray = [m for m in MODULES if m != 'manip_observer' and _layer(m) not in LAYERS]
    assert not stray, stray


@pytest.mark.parametrize('layer', LAYERS)
def test_a_layer_imports_only_the_layers_it_stands_on(layer):
    bad = [f'{m}:{line} imports {t}' for m, t, _, line, _ in EDGES
           if _layer(m) == layer and _layer(t) != layer and _layer(t) not in ALLOWED[layer]]
    assert not bad, bad


def test_nothing_imports_the_command_line_mains():
    bad = [f'{m}:{line} imports {t}' for m, t, _, line, _ in EDGES if _layer(t) == 'cli']
    assert not bad, bad


def test_no_function_level_import_of_the_package():
    bad = [f'{m}:{line} imports {t}' for m, t, _, line, at_top in EDGES if not at_top]
    assert not bad, bad


def test_no_private_name_crosses_modules():
    bad = [f'{m}:{line} imports {t}.{name}' for m, t, name, line, _ in EDGES
           if name and name.startswith('_')]
    assert not bad, bad


def test_no_import_cycle():
    graph = {m: set() for m in MODULES}
    for m, t, _, _, _ in EDGES:
        if not MODULES[t].name == '__init__.py':
            graph[m].add(t)
    state = {}

    def visit(node, stack):
        state[node] = 'open'
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 'open':
                return stack[stack.index(nxt):] + [nxt] if nxt in stack else [node, nxt]
            if nxt not in state:
                found = visit(nxt, stack + [nxt])
                if found:
                    return found
        state[node] = 'done'
        return None

    for m in MODULES:
        if m not in state:
            cycle = visit(m, [m])
            assert cycle is None, ' -> '.join(cycle)


def test_ros_is_imported_only_by_the_nodes_and_the_mains():
    ros = ('rclpy', 'sensor_msgs', 'std_msgs', 'diagnostic_msgs', 'builtin_interfaces',
           'rcl_interfaces', 'rosgraph_msgs', 'std_srvs', 'trajectory_msgs', 'lifecycle_msgs')
    bad = [f'{m}:{line} imports {t}' for m, p in MODULES.items()
           for t, _, line, _ in _imports(m, p)
           if t.split('.')[0] in ros and _layer(m) not in ROS_LAYERS]
    assert not bad, bad


def test_argparse_only_in_the_command_lines():
    # the rest of the package takes settings (the cli modules turn their options into them)
    bad = [f'{m}:{line} imports argparse' for m, p in MODULES.items()
           for t, _, line, _ in _imports(m, p)
           if t.split('.')[0] == 'argparse' and _layer(m) not in ('cli', 'exits')]
    assert not bad, bad
