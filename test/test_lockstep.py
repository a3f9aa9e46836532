"""launch.sh --lockstep: the arm owns the clock, and a run is the same run on any machine."""

import json
import os
from pathlib import Path
import re
import subprocess
import sys

from conftest import spare_domain
from manip_observer.bag.same_run import COMMANDS, differences, run_content, STAMPED
import numpy as np
import pytest

pytestmark = pytest.mark.timeout(240)

ROOT = Path(__file__).resolve().parent.parent
LAUNCH = ROOT / 'scripts' / 'launch.sh'
PARAMS = str(ROOT / 'config' / 'manip_observer.yaml')


def _command(bag: Path, *extra: str) -> list:
    return ['bash', str(LAUNCH), '--lockstep', '--duration', '5', '--record', str(bag), *extra]


def _launch(bag: Path, *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run(_command(bag, *extra), capture_output=True, text=True, timeout=200)


def test_two_lockstep_runs_are_the_same_run_and_track_as_offline(tmp_path):
    # the two at once, each on a domain of its own: each run is the other's load
    env = dict(os.environ, ROS_DOMAIN_ID=str(spare_domain(int(os.environ['ROS_DOMAIN_ID']))))
    with subprocess.Popen(_command(tmp_path / 'b'), stdout=subprocess.PIPE,
                          stderr=subprocess.PIPE, text=True, env=env) as other:
        try:
            first = _launch(tmp_path / 'a', '--max-error', '2')
            out, err = other.communicate(timeout=200)
        finally:
            if other.poll() is None:
                other.kill()
                other.communicate(timeout=30)
    second = subprocess.CompletedProcess(other.args, other.returncode, out, err)
    assert first.returncode == 0, first.stderr[-3000:]
    assert second.returncode == 0, second.stderr[-3000:]
    a, b = run_content(tmp_path / 'a'), run_content(tmp_path / 'b')
    assert set(a) == set(STAMPED) | {COMMANDS}
    assert len(a['/joint_states']) == 750     # 5 s of simulated time at 150 Hz, every sample
    assert differences(a, b) == []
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
    # 1 of 3 once the arm has discovered this process's subscriber; on a loaded machine the
    # 0.5 s can pass before discovery has matched it (0 of 3): both are fewer than awaited
    assert re.search(r'starting with [01] of 3 joint_states subscribers after start_timeout '
                     r'0\.5 s', err), err[-2000:]
    lines = [x for x in err.splitlines() if 'lockstep:' in x]
    assert len(lines) == 1 and 'acknowledgement' in lines[0], err[-2000:]


# -- in-process: one node, its inputs delivered in the order a loaded machine may give them --
TICK_NS = 4_000_000                  # the 250 Hz control ticks
N_SAMPLES = 12                       # 80 ms of simulated time


def _sample_ns(i: int) -> int:
    """Return sample i's time as the lockstep arm stamps it (1500 Hz steps, every 10th)."""
    from manip_observer.ros.messages import LOCKSTEP_ORIGIN_NS
    return LOCKSTEP_ORIGIN_NS + int(round(i * 10 * 1e9 / 1500.0))


def _events():
    """Yield ('sample', i, ns) and ('tick', j, ns) in the arm's order (a sample first on a tie)."""
    from manip_observer.ros.messages import LOCKSTEP_ORIGIN_NS
    ticks = range(LOCKSTEP_ORIGIN_NS, _sample_ns(N_SAMPLES) + 1, TICK_NS)
    merged = [(ns, 1, 'tick', j) for j, ns in enumerate(ticks)]
    merged += [(_sample_ns(i), 0, 'sample', i) for i in range(1, N_SAMPLES + 1)]
    for ns, _, kind, k in sorted(merged):
        yield kind, k, ns


def _counting(node, topic: str, counts: dict) -> None:
    """Count the messages ``node`` takes on ``topic`` (its subscription's callback, wrapped)."""
    sub = next(s for s in node.subscriptions if s.topic_name == topic)
    inner = sub.callback
    counts[topic] = 0

    def counted(msg, info):
        counts[topic] += 1
        return inner(msg, info)

    def counted_alone(msg):
        counts[topic] += 1
        return inner(msg)
    with_info = sub._callback_type is not type(sub).CallbackType.MessageOnly
    sub.callback = counted if with_info else counted_alone


def _stamp(ns: int):
    from manip_observer.ros.messages import ns_to_stamp
    return ns_to_stamp(ns)


def _lockstep_args(node: str, *extra: str) -> list:
    return ['--ros-args', '--params-file', PARAMS, '-p', 'use_sim_time:=true',
            '-p', f'{node}:lockstep:=true', *extra]


def _controller_run(estimate_first: bool) -> tuple:
    """
    Play the arm and the observer to a lockstep controller; return its acks and commands.

    Each sample's joint_states and estimate go out one after the other, the second only once
    the controller has taken the first: the estimate first when ``estimate_first``.
    """
    from manip_observer.ros.messages import joint_state
    from manip_observer.ros.controller_node import ControllerNode
    from ros_helpers import Harness
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray, Header
    ros = Harness()
    try:
        ctl = ros.add(ControllerNode(context=ros.context, cli_args=_lockstep_args(
            'controller', '-p', 'controller:move_start:=0.0')))
        taken: dict = {}
        for topic in ('/joint_states', '/joint_states_estimated'):
            _counting(ctl, topic, taken)
        acks = ros.collect(Header, 'lockstep/ack')
        cmds = ros.collect(Float64MultiArray, 'effort_controller/commands')
        clock = ros.publisher(Clock, '/clock', subscribers=2)   # its time source's, and its own
        pubs = {t: ros.publisher(JointState, t) for t in taken}
        assert ros.spin_until(lambda: ctl.pub_ack.get_subscription_count() >= 1
                              and ctl.pub_cmd.get_subscription_count() >= 1, 5.0)
        names = ctl.arm.joint_names
        order = list(pubs)[::-1] if estimate_first else list(pubs)
        for kind, k, ns in _events():
            clock.publish(Clock(clock=_stamp(ns)))
            if kind == 'tick':
                assert ros.spin_until(lambda: any(
                    a.stamp == _stamp(ns) for a in acks), 5.0), f'no ack of tick {ns}'
                continue
            q, v = [0.1 + 1e-4 * k, 0.2 - 1e-4 * k], [0.015 * k, -0.01 * k]
            for topic in order:
                msg = joint_state(names, _stamp(ns), q, v if 'estimated' in topic else ())
                n = taken[topic]
                pubs[topic].publish(msg)
                assert ros.spin_until(lambda: taken[topic] > n, 5.0), topic
        assert ros.spin_until(lambda: len(cmds) == sum(
            a.frame_id == 'commanded' for a in acks), 5.0)
        return [(a.stamp.nanosec, a.frame_id) for a in acks], [tuple(c.data) for c in cmds]
    finally:
        ros.close()


def test_a_lockstep_controller_steps_the_same_whether_an_estimate_or_its_sample_comes_first():
    # the estimate of a sample can reach the controller before the sample's joint_states (two
    # topics); the move starts on the first estimate, from the measured position
    acks_a, cmds_a = _controller_run(estimate_first=False)
    acks_b, cmds_b = _controller_run(estimate_first=True)
    assert sum(f == 'commanded' for _, f in acks_a) >= 15, acks_a
    assert acks_b == acks_a
    assert cmds_b == cmds_a


def _observer_run(with_clock: bool) -> list:
    """
    Play the arm and the controller to a lockstep observer; return what it publishes per sample.

    With ``with_clock`` its own clock is at each sample's time when the sample comes (the
    /clock message taken first); without, it has taken no /clock at all (rclpy's time source
    subscribes best effort, depth 1: a loaded machine can leave it behind the arm's clock).
    """
    from manip_observer.ros.messages import joint_state
    from manip_observer.ros.observer_node import ObserverNode
    from ros_helpers import Harness
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray, Header
    ros = Harness()
    try:
        obs = ros.add(ObserverNode(context=ros.context, cli_args=_lockstep_args('observer')))
        out = []
        ros.tester.create_subscription(JointState, 'joint_states_estimated', lambda m: out.append(
            (m.header.stamp.nanosec, tuple(m.position), tuple(m.velocity))), 10)
        ros.tester.create_subscription(Header, 'lockstep/sample_ack', lambda m: out.append(
            (m.stamp.nanosec, m.frame_id)), 10)
        clock = ros.publisher(Clock, '/clock')
        ack = ros.publisher(Header, 'lockstep/ack')
        cmd = ros.publisher(Float64MultiArray, 'effort_controller/commands')
        js = ros.publisher(JointState, 'joint_states')
        assert ros.spin_until(lambda: obs.pub.get_subscription_count() >= 1
                              and obs.pub_sample_ack.get_subscription_count() >= 1, 5.0)
        names = obs.arm.joint_names
        for kind, k, ns in _events():
            if kind == 'tick':
                commanded = k >= 2   # the ticks before the first sample command nothing
                if commanded:
                    cmd.publish(Float64MultiArray(data=[30.0 + k, 10.0 - 0.5 * k]))
                ack.publish(Header(stamp=_stamp(ns),
                                   frame_id='commanded' if commanded else 'idle'))
                continue
            if with_clock:
                clock.publish(Clock(clock=_stamp(ns)))
                assert ros.spin_until(lambda: obs.get_clock().now().nanoseconds == ns, 5.0)
            n = len(out)
            js.publish(joint_state(names, _stamp(ns), [0.1 + 1e-4 * k, 0.2 - 2e-4 * k]))
            assert ros.spin_until(lambda: len(out) > n, 5.0), f'nothing for sample {k}'
        return out
    finally:
        ros.close()


def test_a_lockstep_observer_estimates_the_same_whatever_its_own_clock_says():
    in_step = _observer_run(with_clock=True)
    no_clock = _observer_run(with_clock=False)
    assert len(in_step) == N_SAMPLES and all(len(x) == 3 for x in in_step), in_step
    assert no_clock == in_step
