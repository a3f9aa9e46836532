"""launch.sh --lockstep: the arm owns the clock, and a run is the same run on any machine."""

import json
from pathlib import Path
import subprocess
import sys

from manip_observer.bag.bagfile import BagReader
import numpy as np
import pytest

pytestmark = pytest.mark.timeout(240)

ROOT = Path(__file__).resolve().parent.parent
LAUNCH = ROOT / 'scripts' / 'launch.sh'
STAMPED = ('/joint_states', '/joint_states_true', '/joint_states_estimated',
           '/desired_joint_states')


def _launch(bag: Path, *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run(['bash', str(LAUNCH), '--lockstep', '--duration', '5', '--record',
                           str(bag), *extra], capture_output=True, text=True, timeout=200)


def _content(bag: Path) -> dict:
    """Every stamped topic's (stamp, values) and the commands in order (receipt times aside)."""
    out = {}
    with BagReader(bag) as reader:
        for m in reader.messages():
            if m.topic in STAMPED:
                msg = reader.deserialize(m.rawdata, m.msgtype)
                out.setdefault(m.topic, []).append(
                    (msg.header.stamp.sec, msg.header.stamp.nanosec, tuple(msg.position),
                     tuple(msg.velocity), tuple(msg.effort)))
            elif m.topic == '/effort_controller/commands':
                out.setdefault(m.topic, []).append(
                    tuple(reader.deserialize(m.rawdata, m.msgtype).data))
    return {k: sorted(v) if k in STAMPED else v for k, v in out.items()}


def test_two_lockstep_runs_are_the_same_run_and_track_as_offline(tmp_path):
    first = _launch(tmp_path / 'a', '--max-error', '2')
    second = _launch(tmp_path / 'b')
    assert first.returncode == 0, first.stderr[-3000:]
    assert second.returncode == 0, second.stderr[-3000:]
    a, b = _content(tmp_path / 'a'), _content(tmp_path / 'b')
    assert set(a) == set(STAMPED) | {'/effort_controller/commands'}
    assert len(a['/joint_states']) == 750     # 5 s of simulated time at 150 Hz, every sample
    for topic in a:
        assert a[topic] == b[topic], topic
    # the same parameter file offline: live tracking within 30 % of the 10-seed mean
    out = tmp_path / 'offline'
    subprocess.run([sys.executable, '-m', 'manip_observer.cli.run_experiment', '--out', str(out),
                    '--params', str(ROOT / 'config' / 'manip_observer.yaml'), '--duration', '5',
                    '--seeds', '10', '--estimators', 'observer', '--no-figures', '--quiet'],
                   check=True, timeout=200)
    offline = np.array(json.loads((out / 'metrics.json').read_text())['observer'][
        'pos_err_rms_deg'])
    summary = tmp_path / 'summary.json'
    subprocess.run([sys.executable, '-m', 'manip_observer.cli.launch_summary',
                    str(tmp_path / 'a'), '--json', str(summary)], check=True, timeout=60,
                   capture_output=True)
    live = np.array(json.loads(summary.read_text())['tracking']['pos_err_rms_deg'])
    assert np.all(np.abs(live / offline - 1.0) <= 0.3), (live, offline)


def test_lockstep_refuses_the_composed_and_the_real_arm_run(tmp_path):
    for flag in ('--composed', '--no-sim'):
        res = _launch(tmp_path / flag.strip('-'), flag)
        assert res.returncode == 2 and 'lockstep' in res.stderr, res.stderr


def _arm_alone(ros, *params: str):
    """Run a lockstep sim_arm_node with no observer or controller to its end: (rc, stderr)."""
    args = [a for p in ('lockstep:=true', 'lockstep_timeout:=0.5', *params) for a in ('-p', p)]
    proc = subprocess.Popen([str(Path(sys.executable).parent / 'sim_arm_node'), '--ros-args',
                             *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert ros.spin_until(lambda: proc.poll() is not None, 30.0)
        _, err = proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
    return proc.returncode, err


def test_a_lockstep_arm_without_its_controller_ends_the_run_in_one_line(ros):
    from sensor_msgs.msg import JointState
    seen = ros.collect(JointState, 'joint_states')   # a subscriber: the arm starts the clock
    returncode, err = _arm_alone(ros)
    lines = [x for x in err.splitlines() if 'lockstep:' in x]
    assert returncode == 1 and len(lines) == 1, err[-2000:]
    assert 'acknowledgement' in lines[0] and 'lockstep_timeout' in lines[0]
    assert len(seen) <= 1    # it stopped at the first tick: no sample went out after it


def test_a_lockstep_arm_short_of_its_subscribers_starts_after_start_timeout(ros):
    # three joint_states subscribers awaited, one there: the arm starts after start_timeout,
    # says so, and its first tick, which no controller acknowledges, ends the run in one line
    from sensor_msgs.msg import JointState
    ros.collect(JointState, 'joint_states')
    returncode, err = _arm_alone(ros, 'wait_for_subscribers:=3', 'start_timeout:=0.5')
    assert returncode == 1, err[-2000:]
    assert 'starting with 1 of 3 joint_states subscribers after start_timeout 0.5 s' in err
    lines = [x for x in err.splitlines() if 'lockstep:' in x]
    assert len(lines) == 1 and 'acknowledgement' in lines[0], err[-2000:]
