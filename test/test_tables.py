"""The parameter tables (manip_observer.config.tables): one source for nodes, tools and docs."""

from pathlib import Path
import subprocess
import sys

from manip_observer.config import tables
from manip_observer.config.params import ConfigError, load_params
import pytest
import yaml

ROOT = Path(__file__).resolve().parent.parent
BIN = Path(sys.executable).parent
PARAM_FILES = sorted((ROOT / 'config').glob('*.yaml'))


def _sections(path: Path):
    for name, body in yaml.safe_load(path.read_text()).items():
        name = name.lstrip('/')
        table = tables.ANY_NODE if name == '**' else tables.NODES.get(name)
        if table is not None:
            yield name, {p.name: p for p in table}, body['ros__parameters']


def test_the_generated_parameter_reference_is_up_to_date():
    # scripts/make_parameters_doc.py writes it; a table changed without it fails here
    assert (ROOT / 'docs' / 'parameters.md').read_text() == tables.markdown()


@pytest.mark.parametrize('path', PARAM_FILES, ids=lambda p: p.name)
def test_every_key_of_the_shipped_parameter_files_is_in_its_nodes_table(path):
    for name, table, values in _sections(path):
        unknown = sorted(set(values) - set(table))
        assert not unknown, f'{path.name} section {name}: {unknown}'
        for key, value in values.items():
            tables.check(table[key], value)


def test_the_package_parameter_file_states_the_tables_defaults():
    for name, table, values in _sections(ROOT / 'config' / 'manip_observer.yaml'):
        for key, value in values.items():
            if table[key].default is not None:
                assert value == table[key].default, (name, key)


def test_every_table_entry_is_well_formed():
    for name, table in tables.NODES.items():
        names = [p.name for p in table]
        assert len(names) == len(set(names)), name
        for p in table:
            assert p.kind in tables.TYPES, p.name
            assert p.description, p.name
            if p.default is not None and p.default != []:
                tables.check(p, p.default)
            assert not p.choices or p.default in p.choices, p.name


def test_each_parameter_name_is_declared_once():
    # one Param per name: a table shared by several nodes (SHARED, GUARDS, STUCK_TIMEOUT) is one
    # declaration; a name two nodes read differently would need two names
    declared = {}
    for table in (*tables.NODES.values(), tables.SHARED, tables.GUARDS, tables.SIM_ARM,
                  tables.OBSERVER, tables.CONTROLLER):
        for p in table:
            declared.setdefault(p.name, set()).add(id(p))
    twice = sorted(name for name, ids in declared.items() if len(ids) > 1)
    assert not twice, twice
    # the loop-wide keys are shared; the controller's gains are the controller's only
    shared = {p.name for p in tables.SHARED}
    assert {'control_rate', 'lockstep'} <= shared
    assert [n for n, t in tables.NODES.items() if 'kp' in {p.name for p in t}] == ['controller']


@pytest.mark.parametrize('kind, value, bad', [
    ('double', 1.0, 1), ('integer', 3, 2.5), ('bool', True, 'yes'), ('string', 'a', 3),
    ('double[]', [1.0, 2.0], [1.0, 'x']), ('string[]', ['a'], 'a')])
def test_check_refuses_a_value_of_the_wrong_type(kind, value, bad):
    p = tables.Param('x', kind, 'test')
    assert tables.check(p, value) == value
    with pytest.raises(tables.ParamError, match='^parameter x: expected a'):
        tables.check(p, bad)


def test_check_refuses_out_of_range_and_unknown_choices_in_one_line():
    rate = tables.Param('rate', 'double', 'Hz', 1.0, low=1.0, high=10.0)
    with pytest.raises(tables.ParamError, match=r'^parameter rate: 20.0 is outside \[1, 10\]$'):
        tables.check(rate, 20.0)
    with pytest.raises(tables.ParamError, match='outside'):
        tables.check(rate, float('nan'))
    mode = tables.Param('mode', 'string', 'm', 'a', choices=('a', 'b'))
    with pytest.raises(tables.ParamError, match='^parameter mode: .c. is not one of a, b$'):
        tables.check(mode, 'c')


@pytest.mark.live
def test_a_file_the_node_refuses_the_offline_tools_refuse_with_the_same_line(tmp_path):
    bad = tmp_path / 'bad.yaml'
    bad.write_text('observer:\n  ros__parameters:\n    max_gap: 1\n')
    line = 'parameter max_gap: expected a double value (write 1.0, not 1)'
    with pytest.raises(ConfigError, match=r'^parameter max_gap: expected a double value'):
        load_params(bad)
    replay = subprocess.run(
        [str(BIN / 'replay_bag'), str(ROOT / 'bags' / 'puma_paper_sqlite3'), '-o',
         str(tmp_path / 'out'), '--params', str(bad)], capture_output=True, text=True,
        timeout=60)
    node = subprocess.run(
        [str(BIN / 'observer_node'), '--ros-args', '--params-file', str(bad)],
        capture_output=True, text=True, timeout=60)
    assert replay.returncode == 2 and node.returncode == 2, (replay.stderr, node.stderr)
    assert line in replay.stderr and line in node.stderr, (replay.stderr, node.stderr)
    assert replay.stderr.count('\n') == 1, replay.stderr
