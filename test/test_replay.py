"""replay_bag: same estimates as the pipeline, other arms, every rejection and broken input."""

import json
import math
from pathlib import Path
import subprocess
import sys

from manip_observer.bag.bagfile import (BagReader, BagWriter, float64_multi_array, joint_state,
                                        ns_to_sec, stamp_to_ns, typestore)
from manip_observer.cli import replay_bag
from manip_observer.config.params import load_arm
from manip_observer.runtime.pipeline import EstimationPipeline
import numpy as np
import pytest
from rosbags.rosbag2 import Reader

ROOT = Path(__file__).resolve().parent.parent
BAGS = ROOT / 'bags'
ROBOTS = (Path(sys.prefix) / 'lib' / f'python{sys.version_info.major}.{sys.version_info.minor}'
          / 'site-packages' / 'cmeel.prefix' / 'share' / 'example-robot-data' / 'robots')
UR5 = ROBOTS / 'ur_description' / 'urdf' / 'ur5_robot.urdf'
PANDA = ROBOTS / 'panda_description' / 'urdf' / 'panda.urdf'
JS = 'sensor_msgs/msg/JointState'
F64 = 'std_msgs/msg/Float64MultiArray'
PUMA = ['shoulder', 'elbow']
T0 = 1_700_000_000_000_000_000  # ns: epoch-like stamps
DT = 6_666_667                  # ns, 150 Hz


def run(argv, capsys):
    """Call replay_bag's main in-process; return (exit code, stdout, stderr)."""
    code = replay_bag.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def make_bag(path: Path, joint_states=(), efforts=(), *, storage='sqlite3', truth=(),
             extra_topics=(), js_topic='/joint_states', js_type=JS) -> Path:
    """
    Write a bag.

    :param joint_states: (log_ns, stamp_ns, names, positions) per message
    :param efforts: (log_ns, values) per command
    :param truth: (log_ns, stamp_ns, names, positions, velocities)
    :param extra_topics: (topic, msgtype) added with no message
    """
    with BagWriter(path, storage=storage) as bag:
        if js_type == JS:
            bag.add_topic(js_topic, JS)
        else:
            bag.add_topic(js_topic, js_type, msgdef='float64 x\n', rihs01='RIHS01_' + '0' * 64)
        if efforts:
            bag.add_topic('/effort_controller/commands', F64)
        if truth:
            bag.add_topic('/joint_states_true', JS)
        for topic, typ in extra_topics:
            bag.add_topic(topic, typ)
        events = []
        for log, stamp, names, pos in joint_states:
            if js_type == JS:
                events.append((log, js_topic, joint_state(stamp, names, pos)))
            else:
                events.append((log, js_topic, None))
        for log, values in efforts:
            events.append((log, '/effort_controller/commands', float64_multi_array(values)))
        for log, stamp, names, pos, vel in truth:
            events.append((log, '/joint_states_true', joint_state(stamp, names, pos, vel)))
        for log, topic, msg in sorted(events, key=lambda e: e[0]):
            if msg is None:
                bag.write(topic, log, b'\x00\x01\x00\x00' + bytes(8))
            else:
                bag.write_message(topic, log, msg)
    return path


def moving_puma(n=60):
    """Joint states and commands of a slowly moving PUMA (150 Hz samples, 250 Hz commands)."""
    js, eff, truth = [], [], []
    for i in range(n):
        t = T0 + i * DT
        q = [0.3 * math.sin(i * 0.02), 0.2 * i * 0.01]
        v = [0.3 * 0.02 * 150 * math.cos(i * 0.02), 0.2 * 0.01 * 150]
        js.append((t, t, PUMA, q))
        truth.append((t, t, PUMA, q, v))
    for k in range(int(n * 250 / 150)):
        eff.append((T0 + k * 4_000_000, [40.0 + 0.1 * k, 8.0]))
    return js, eff, truth


def assert_clean(tmp_path: Path, output: Path) -> None:
    """Check no output bag and no partial bag are left."""
    assert not output.exists()
    assert not [p for p in tmp_path.iterdir() if '.partial-' in p.name]


def read_estimates(path: Path) -> list:
    """Return (log_ns, stamp_ns, names, position, velocity) of /joint_states_estimated."""
    out = []
    store = typestore()
    with Reader(path) as reader:
        conns = [c for c in reader.connections if c.topic == '/joint_states_estimated']
        for conn, log, raw in reader.messages(connections=conns):
            msg = store.deserialize_cdr(raw, conn.msgtype)
            out.append((log, stamp_to_ns(msg.header.stamp), list(msg.name),
                        np.array(msg.position), np.array(msg.velocity)))
    return out


# -- the same estimates as the pipeline ----------------------------------------------------------
@pytest.mark.parametrize('sample', ['puma_paper_sqlite3', 'puma_paper_mcap'])
def test_replay_equals_pipeline_bit_for_bit(tmp_path, capsys, sample):
    out = tmp_path / 'out'
    report = tmp_path / 'report.json'
    code, text, err = run([BAGS / sample, '-o', out, '--report', report], capsys)
    assert code == 0, err
    # the reference: the pipeline fed the input's messages in log-time order, read with rosbags
    arm = load_arm('', None, None)
    pipe = EstimationPipeline(arm, 'observer', [20.0, 30.0], 0.05)
    store = typestore()
    expected = []
    with Reader(BAGS / sample) as reader:
        for conn, log, raw in reader.messages():
            if conn.topic == '/effort_controller/commands':
                pipe.add_effort(ns_to_sec(log), store.deserialize_cdr(raw, conn.msgtype).data)
            elif conn.topic == '/joint_states':
                msg = store.deserialize_cdr(raw, conn.msgtype)
                stamp = stamp_to_ns(msg.header.stamp)
                est = pipe.add_joint_state(ns_to_sec(stamp), list(msg.name), msg.position)
                if est is not None:
                    expected.append((log, stamp, est.q, est.v))
    got = read_estimates(out)
    assert len(got) == len(expected) == 1651
    for (log, stamp, names, q, v), (elog, estamp, eq, ev) in zip(got, expected):
        assert (log, stamp, names) == (elog, estamp, PUMA)
        assert np.array_equal(q, eq) and np.array_equal(v, ev)
    # every input topic is copied
    with BagReader(out) as bag:
        assert bag.storage == 'sqlite3'
        counts = {}
        for m in bag.messages():
            counts[m.topic] = counts.get(m.topic, 0) + 1
    assert counts == {'/joint_states': 1651, '/joint_states_true': 1651,
                      '/effort_controller/commands': 2751, '/desired_joint_states': 2751,
                      '/joint_states_estimated': 1651}
    rep = json.loads(report.read_text())
    assert rep['read'] == 8804 and rep['estimated'] == 1651
    assert rep['rejected'] == {} and rep['restarts'] == {}
    assert rep['joints'] == PUMA and len(rep['est_err_rms']) == 2
    assert all(0.0 < e < 0.1 for e in rep['est_err_rms'])
    assert 'est_err_rms' in text


def test_sqlite3_and_mcap_samples_agree(tmp_path, capsys):
    reports = []
    for sample in ('puma_paper_sqlite3', 'puma_paper_mcap'):
        report = tmp_path / f'{sample}.json'
        assert run([BAGS / sample, '-o', tmp_path / sample, '--report', report], capsys)[0] == 0
        reports.append(json.loads(report.read_text()))
    assert reports[0]['est_err_rms'] == reports[1]['est_err_rms']


# -- other arms ----------------------------------------------------------------------------------
def test_ur5_with_urdf_and_one_gain_for_all(tmp_path, capsys):
    report = tmp_path / 'r.json'
    code, text, err = run([BAGS / 'ur5_pd_gravity_sqlite3', '-o', tmp_path / 'out', '--urdf',
                           UR5, '--gains', '20', '--report', report], capsys)
    assert code == 0, err
    rep = json.loads(report.read_text())
    assert rep['gains'] == [20.0] * 6 and len(rep['joints']) == 6
    assert rep['estimated'] == 451 and rep['rejected'] == {}
    assert all(0.0 < e < 0.1 for e in rep['est_err_rms'])


def test_ur5_without_urdf_estimates_nothing_and_says_so(tmp_path, capsys):
    code, text, err = run([BAGS / 'ur5_pd_gravity_sqlite3', '-o', tmp_path / 'out'], capsys)
    assert code == 0
    assert 'missing_joint 451' in text and 'warning' in err


def test_panda_with_fingers_locked(tmp_path, capsys):
    joints = [f'panda_joint{k}' for k in range(1, 8)]
    arm = load_arm(str(PANDA), joints, None)
    names = joints + ['panda_finger_joint1', 'panda_finger_joint2']
    js, truth, eff = [], [], []
    q0 = np.array([0.0, -0.5, 0.0, -2.0, 0.0, 1.6, 0.8])
    for i in range(150):
        t = i / 150.0
        q = q0 + 0.2 * np.sin(2.0 * t)
        v = 0.4 * np.cos(2.0 * t) * np.ones(7)
        ns = T0 + i * DT
        js.append((ns, ns, names, list(q) + [0.01, 0.01]))
        truth.append((ns, ns, names, list(q) + [0.01, 0.01], list(v) + [0.0, 0.0]))
    for k in range(250):
        t = k / 250.0
        q = q0 + 0.2 * np.sin(2.0 * t)
        v = 0.4 * np.cos(2.0 * t) * np.ones(7)
        a = -0.8 * np.sin(2.0 * t) * np.ones(7)
        eff.append((T0 + k * 4_000_000, arm.inverse_dynamics(q, v, a)))
    bag = make_bag(tmp_path / 'panda', js, eff, truth=truth, storage='mcap')
    report = tmp_path / 'r.json'
    code, text, err = run([bag, '-o', tmp_path / 'out', '--urdf', PANDA, '--joints', *joints,
                           '--report', report], capsys)
    assert code == 0, err
    rep = json.loads(report.read_text())
    assert rep['joints'] == joints and rep['estimated'] == 150
    # from x = 0 at a speed of 0.4 rad/s the error decays at K = 20/s: RMS well below 0.4
    assert all(e < 0.15 for e in rep['est_err_rms'])


# -- rejections -----------------------------------------------------------------------------------
def test_every_rejection_class_is_counted(tmp_path, capsys):
    t = [T0 + k * DT for k in range(6)]
    ok = [0.1, 0.2]
    cases = [
        (t[0], PUMA, ok),                                   # accepted
        (t[1], PUMA, ok),                                   # accepted
        (t[2], PUMA, [math.nan, 0.2]),                      # non_finite
        (t[2], ['shoulder'], [0.1]),                        # missing_joint
        (t[2], ['shoulder', 'shoulder'], [0.1, 0.1]),       # duplicate_joint
        (t[2], PUMA + ['wrist'], [0.1, 0.2, 9.0]),          # extra joint ignored: accepted
        (t[3], PUMA, [0.1, 0.2, 0.3]),                      # length_mismatch
        (t[3], [], []),                                     # empty
        (t[2], PUMA, ok),                                   # duplicate_stamp
        (t[2] - 1_000_000, PUMA, ok),                       # backward_stamp (1 ms back)
        (t[3], PUMA, ok),                                   # accepted
        (t[3] + 1_000_000_000, PUMA, ok),                   # gap: restart
        (t[3] + 500_000_000, PUMA, ok),                     # backward jump: restart
        (t[3] + 500_000_000 + DT, PUMA, ok),                # accepted
    ]
    js = [(T0 + k * 1_000_000, stamp, names, pos) for k, (stamp, names, pos) in enumerate(cases)]
    eff = [(T0 + 500_000, [40.0, 8.0]), (T0 + 700_000, [1.0]),
           (T0 + 900_000, [math.inf, 0.0])]
    bag = make_bag(tmp_path / 'bag', js, eff, extra_topics=[('/joint_states_estimated', JS)])
    # an input /joint_states_estimated message is dropped and counted
    with BagWriter(tmp_path / 'bag2') as w:
        with BagReader(bag) as r:
            conns = {}
            for c in r.connections:
                conns[c.topic] = w.add_topic(c.topic, c.msgtype)
            for m in r.messages():
                w.write(conns[m.topic], m.timestamp, m.rawdata)
        w.write_message(conns['/joint_states_estimated'], T0,
                        joint_state(T0, PUMA, ok, [9.0, 9.0]))
    report = tmp_path / 'r.json'
    code, text, err = run([tmp_path / 'bag2', '-o', tmp_path / 'out', '--report', report],
                          capsys)
    assert code == 0, err
    rep = json.loads(report.read_text())
    assert rep['rejected'] == {'non_finite': 1, 'missing_joint': 1, 'duplicate_joint': 1,
                               'length_mismatch': 1, 'empty': 1, 'duplicate_stamp': 1,
                               'backward_stamp': 1, 'effort_length': 1,
                               'effort_non_finite': 1}
    assert rep['restarts'] == {'gap': 1, 'backward_jump': 1}
    assert rep['estimated'] == 7
    assert rep['dropped'] == {'/joint_states_estimated': 1}
    assert rep['read'] == len(cases) + 3 + 1
    est = read_estimates(tmp_path / 'out')
    assert len(est) == 7
    assert all(not np.array_equal(v, [9.0, 9.0]) for *_, v in est)
    assert 'gap 1' in text and 'backward_jump 1' in text


def test_filtered_diff_needs_no_effort_topic(tmp_path, capsys):
    js, _, truth = moving_puma()
    bag = make_bag(tmp_path / 'bag', js, truth=truth)
    report = tmp_path / 'r.json'
    code, text, err = run([bag, '-o', tmp_path / 'out', '--estimator', 'filtered_diff',
                           '--report', report], capsys)
    assert code == 0, err
    rep = json.loads(report.read_text())
    assert rep['estimator'] == 'filtered_diff' and rep['estimated'] == 60
    assert rep['truth_matched'] == 60


def test_options_override_the_parameter_file(tmp_path, capsys):
    js, eff, _ = moving_puma()
    bag = make_bag(tmp_path / 'bag', js, eff, storage='mcap')
    params = tmp_path / 'p.yaml'
    params.write_text('observer:\n  ros__parameters:\n    estimator: filtered_diff\n'
                      '    gains: [10.0, 15.0]\n')
    report = tmp_path / 'r.json'
    assert run([bag, '-o', tmp_path / 'o1', '--params', params, '--report', report],
               capsys)[0] == 0
    rep = json.loads(report.read_text())
    assert rep['estimator'] == 'filtered_diff' and rep['gains'] == [10.0, 15.0]
    assert run([bag, '-o', tmp_path / 'o2', '--params', params, '--estimator', 'observer',
                '--gains', '25', '--report', report], capsys)[0] == 0
    rep = json.loads(report.read_text())
    assert rep['estimator'] == 'observer' and rep['gains'] == [25.0, 25.0]
    assert 'est_err_rms' not in rep


@pytest.mark.parametrize('estimator', ['kalman', 'levant', 'full_order'])
def test_new_estimators_replay_with_their_own_gains_keys(tmp_path, capsys, estimator):
    js, eff, truth = moving_puma()
    bag = make_bag(tmp_path / 'bag', js, eff, truth=truth)
    params = tmp_path / 'p.yaml'
    params.write_text('/**:\n  ros__parameters:\n    position_noise_stddev_deg: 0.1\n'
                      'observer:\n  ros__parameters:\n'
                      f'    estimator: {estimator}\n    {estimator}_gains: [7.0]\n'
                      '    kalman_steady_state: true\n')
    report = tmp_path / 'r.json'
    code, text, err = run([bag, '-o', tmp_path / 'out', '--params', params, '--report', report],
                          capsys)
    assert code == 0, err
    rep = json.loads(report.read_text())
    assert rep['estimator'] == estimator and rep['gains'] == [7.0, 7.0]
    assert rep['estimated'] == 60 and all(np.isfinite(rep['est_err_rms']))


# -- bad usage and broken input ----------------------------------------------------------------
def _good(tmp_path, storage='sqlite3'):
    js, eff, _ = moving_puma(20)
    return make_bag(tmp_path / 'in', js, eff, storage=storage)


def _truncated(storage):
    def make(tmp_path):
        bag = _good(tmp_path, storage)
        (f,) = [p for p in bag.iterdir() if p.suffix in ('.db3', '.mcap')]
        f.write_bytes(f.read_bytes()[:-200])
        return [bag]
    return make


def _garbage_message(tmp_path):
    with BagWriter(tmp_path / 'in') as bag:
        bag.add_topic('/joint_states', JS)
        bag.add_topic('/effort_controller/commands', F64)
        bag.write_message('/joint_states', T0, joint_state(T0, PUMA, [0.0, 0.0]))
        bag.write('/joint_states', T0 + DT, b'\x00\x01\x00\x00\xff\xff\xff\x7f')
    return [tmp_path / 'in']


def _no_meta(tmp_path):
    bag = _good(tmp_path)
    (bag / 'metadata.yaml').unlink()
    return [bag]


def _bad_meta(tmp_path):
    bag = _good(tmp_path)
    (bag / 'metadata.yaml').write_text('rosbag2_bagfile_information: {version: [')
    return [bag]


def _existing_output(tmp_path):
    (tmp_path / 'out').mkdir()
    return [_good(tmp_path)]


BAD = {
    'missing path': (lambda p: [p / 'nothere'], 'nothere'),
    'empty directory': (lambda p: [(p / 'in').mkdir() or p / 'in'], 'no bag'),
    'missing metadata.yaml': (_no_meta, 'metadata.yaml is missing'),
    'corrupt metadata.yaml': (_bad_meta, 'corrupt metadata.yaml'),
    'truncated db3': (_truncated('sqlite3'), 'in'),
    'truncated mcap': (_truncated('mcap'), 'in'),
    'corrupt message mid-bag': (_garbage_message, 'cannot decode'),
    'unknown message type': (
        lambda p: [make_bag(p / 'in', [(T0, T0, PUMA, [0, 0])], js_type='my_msgs/msg/Weird')],
        'my_msgs/msg/Weird'),
    'no joint_states topic': (
        lambda p: [make_bag(p / 'in', [(T0, T0, PUMA, [0, 0])], js_topic='/other')],
        'no /joint_states topic'),
    'existing output': (_existing_output, 'exists already'),
    'observer without effort topic': (
        lambda p: [make_bag(p / 'in', [(T0, T0, PUMA, [0, 0])])],
        'needs effort commands (use --effort-topic, or --estimator filtered_diff)'),
    'joint states without effort': (
        lambda p: [make_bag(p / 'in', [(T0, T0, PUMA, [0, 0])]), '--effort-source',
                   'joint_states'], '; record the effort field or use --effort-source command'),
    'negative gain': (lambda p: [_good(p), '--gains', '-1'], 'gains'),
    'unstable gain': (lambda p: [_good(p), '--gains', '400'], 'keep the rate below'),
    'wrong gain count': (lambda p: [_good(p), '--gains', '1', '2', '3'], '3 values'),
    'missing URDF': (lambda p: [_good(p), '--urdf', p / 'arm.urdf'], 'arm.urdf'),
    'bad joints': (lambda p: [_good(p), '--joints', 'wrist'], 'wrist'),
    'unknown estimator': (lambda p: [_good(p), '--estimator', 'particle'], 'particle'),
    'bad parameter file': (
        lambda p: [_good(p), '--params', (p / 'x.yaml').write_text('a: [') and p / 'x.yaml'],
        'x.yaml'),
    'unknown option': (lambda p: [_good(p), '--speed', '2'], 'unrecognized'),
}


@pytest.mark.parametrize('case', sorted(BAD))
def test_bad_input_exits_2_with_one_line(tmp_path, capsys, case):
    make, words = BAD[case]
    args = make(tmp_path)
    out = tmp_path / 'out'
    existed = out.exists()
    code, text, err = run([args[0], '-o', out, *args[1:]], capsys)
    assert code == 2, (text, err)
    assert len(err.strip().splitlines()) == 1, err
    assert err.startswith('replay_bag: ')
    assert words in err
    if not existed:
        assert_clean(tmp_path, out)
    assert 'Traceback' not in err


def test_help_exits_0(capsys):
    code, text, err = run(['-h'], capsys)
    assert code == 0
    assert text.startswith('usage: replay_bag INPUT_BAG -o OUTPUT_BAG')


def test_installed_executable(tmp_path):
    exe = Path(sys.executable).parent / 'replay_bag'
    cmd = [str(exe)] if exe.exists() else [sys.executable, '-m', 'manip_observer.cli.replay_bag']
    res = subprocess.run(cmd + [str(tmp_path / 'nothere'), '-o', str(tmp_path / 'out')],
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 2
    assert res.stderr.count('\n') == 1 and str(tmp_path / 'nothere') in res.stderr
    assert 'Traceback' not in res.stderr
    assert not (tmp_path / 'out').exists()


@pytest.mark.parametrize('storage', ['sqlite3', 'mcap'])
def test_incomplete_bag_is_refused_naming_reindex_bag(tmp_path, capsys, storage):
    from manip_observer.bag.bagfile import serialize
    from manip_observer.bag.recording import RecordingBag
    from manip_observer.bag.reindex import reindex

    bag = tmp_path / 'killed'
    rec = RecordingBag(bag, storage).open()
    js = rec.add_topic('/joint_states', JS)
    for i in range(30):
        t = 1_000_000_000 + i * 6_666_667
        rec.write(js, t, serialize(joint_state(t, ['shoulder', 'elbow'], [0.0, 0.0]), JS))
    rec.commit()  # as a recorder killed after a commit leaves it: no metadata.yaml
    code, out, err = run([bag, '-o', tmp_path / 'out', '--estimator', 'filtered_diff'], capsys)
    assert code == 2
    assert len(err.strip().splitlines()) == 1
    assert 'incomplete bag' in err and f'reindex_bag {bag}' in err
    assert not (tmp_path / 'out').exists()
    rec.close()
    (bag / 'metadata.yaml').unlink()
    reindex(bag)
    code, out, err = run([bag, '-o', tmp_path / 'out', '--estimator', 'filtered_diff'], capsys)
    assert code == 0, err
    assert 'estimated: 30 of 30' in out
