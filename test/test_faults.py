"""
Faults injected into the running nodes: each would hurt the arm without its handling.

Process-level tests start the three nodes as separate processes on the package's parameter
file (as launch.sh does) and SIGKILL one mid-move; in-process tests run the nodes in one
executor and feed them the fault through their topics or their own callbacks.
"""

import os
from pathlib import Path
import signal
import subprocess
import sys
import time
from unittest import mock

from diagnostic_msgs.msg import DiagnosticArray
from manip_observer.config.params import LIVE_KP
from manip_observer.config.paths import default_urdf
from manip_observer.config.tables import ParamError
from manip_observer.core.safety import SafetyError
from manip_observer.ros.controller_node import ControllerNode
from manip_observer.ros.messages import joint_state, stamp_to_seconds
from manip_observer.ros.observer_node import ObserverNode
from manip_observer.ros.qos import STREAM_QOS_ENV
from manip_observer.ros.sim_arm_node import SimArmNode
import numpy as np
import pytest
from rclpy.parameter import Parameter
from rclpy.serialization import deserialize_message
from ros_helpers import params
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray
from std_srvs.srv import Trigger

pytestmark = pytest.mark.timeout(150)

ROOT = Path(__file__).resolve().parent.parent
BIN = Path(sys.executable).parent
PARAMS = str(ROOT / 'config' / 'manip_observer.yaml')
NAMES = ['shoulder', 'elbow']
GOAL = [1.0, 1.5]      # rad, the parameter file's goal_position
MID_MOVE_SPEED = 0.5   # rad/s of the elbow's q_d' (peak 1.875 x 1.5 / 3 = 0.94; less re-planned)
EXTRA = {}
START_TIMEOUT = 40.0   # s for three processes to start and close the loop
SETTLE = 3.0           # s after the kill in which the arm comes to rest on an idle machine
SETTLE_MAX = 10.0      # s the test waits for it on a loaded one (CI's stalls slow the fallback)
REST_SAMPLES = 75      # the last 0.5 s of samples, in which the arm must be at rest


class Loop:
    """
    The three nodes as processes, and a monitor of what they publish.

    The monitor takes 650 messages a second in one Python executor beside three nodes on two
    cores: it keeps them raw (no deserialisation in the callback) in deep queues, and decodes
    them when asked.
    """

    DEPTH = 2000  # messages each subscription may queue while the monitor is busy

    def __init__(self, ros, tmp_path):
        self.ros = ros
        self._raw = {}
        for topic, kind in (('joint_states_true', JointState),
                            ('desired_joint_states', JointState),
                            ('effort_controller/commands', Float64MultiArray)):
            self._raw[topic] = (kind, [], [])
            ros.tester.create_subscription(kind, topic, self._keeper(topic), self.DEPTH,
                                           raw=True)
        self.procs = {}
        self.logs = {}
        for exe in ('sim_arm_node', 'observer_node', 'controller_node'):
            self.logs[exe] = open(tmp_path / f'{exe}.log', 'w+')
            # the sim arm's URDF given to each, as launch.sh gives it: none waits for
            # /robot_description
            self.procs[exe] = subprocess.Popen(
                [str(BIN / exe), '--ros-args', '--params-file', PARAMS, '-p',
                 f'urdf_path:={default_urdf()}'] + EXTRA.get(exe, []),
                stdout=self.logs[exe], stderr=subprocess.STDOUT, start_new_session=True)

    def _keeper(self, topic):
        _, times, data = self._raw[topic]

        def keep(raw: bytes) -> None:
            times.append(time.monotonic())
            data.append(raw)
        return keep

    def _decoded(self, topic):
        kind, _, data = self._raw[topic]
        cache = self.__dict__.setdefault('_cache_' + topic, [])
        cache.extend(deserialize_message(raw, kind) for raw in data[len(cache):])
        return cache

    @property
    def true(self) -> list:
        """Return the joint_states_true messages received so far."""
        return self._decoded('joint_states_true')

    @property
    def desired(self) -> list:
        """Return the desired_joint_states messages received so far."""
        return self._decoded('desired_joint_states')

    @property
    def cmds(self) -> list:
        """Return (receipt time, effort) of the commands received so far."""
        times = self._raw['effort_controller/commands'][1]
        msgs = self._decoded('effort_controller/commands')
        return [(t, list(m.data)) for t, m in zip(times, msgs)]

    def wait_moving(self) -> None:
        """Wait until the move is at full speed (mid-move: the elbow's q_d' near its peak)."""
        assert self.ros.spin_until(lambda: self.cmds and self.desired and self.true,
                                   START_TIMEOUT), self.log_text()
        assert self.ros.spin_until(lambda: self.desired[-1].velocity[1] > MID_MOVE_SPEED,
                                   10.0), self.log_text()

    def quiet_for(self, seconds: float) -> bool:
        """Say whether no command has come in for ``seconds`` (receipt times, this process)."""
        times = self._raw['effort_controller/commands'][1]
        return bool(times) and time.monotonic() - times[-1] >= seconds

    def kill(self, exe: str) -> None:
        self.procs[exe].send_signal(signal.SIGKILL)
        self.procs[exe].wait(timeout=10)

    def log_text(self) -> str:
        out = []
        for exe, f in self.logs.items():
            f.flush()
            f.seek(0)
            out.append(f'--- {exe}\n' + f.read()[-3000:])
        return '\n'.join(out)

    def close(self) -> None:
        for proc in self.procs.values():
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
        for proc in self.procs.values():
            try:
                proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=10)
        for f in self.logs.values():
            f.close()


@pytest.fixture
def loop(ros, tmp_path):
    running = Loop(ros, tmp_path)
    try:
        yield running
    finally:
        running.close()


def test_observer_killed_mid_move_the_arm_comes_to_rest_near_the_held_position(ros, loop):
    loop.wait_moving()
    assert loop.true, {k: len(v[2]) for k, v in loop._raw.items()}
    seen = len(loop.true)
    stamp_kill = time.time()   # the sim arm stamps its samples on this clock
    loop.kill('observer_node')
    t_kill = time.monotonic()
    # the arm's state at the kill by the samples' stamps, not by what the monitor has taken in
    # so far: a busy test process lags the arm (in the whole suite the last sample taken in
    # at the kill can be far enough back to add 6-8 deg of motion from before the kill)
    assert ros.spin_until(lambda: stamp_to_seconds(loop.true[-1].header.stamp) > stamp_kill,
                          10.0)
    n_kill = next(i for i, m in enumerate(loop.true)
                  if stamp_to_seconds(m.header.stamp) > stamp_kill)
    q_kill = np.array(loop.true[n_kill - 1].position)
    print(f'monitor lag at the kill: {n_kill - seen} samples')

    def at_rest() -> bool:
        # at rest: what moves is the noise of the fallback velocity through K_d (~1 N m)
        if len(loop._raw['joint_states_true'][2]) - n_kill < SETTLE * 150:
            return False   # not before SETTLE s of samples (nothing decoded until then)
        last = loop.true[n_kill:][-REST_SAMPLES:]
        speed = np.sqrt(np.mean(np.square([m.velocity for m in last]), axis=0))
        spread = np.degrees(np.ptp([m.position for m in last], axis=0))
        return bool(np.all(speed < 0.1) and np.all(spread < 0.3))

    rested = ros.spin_until(at_rest, SETTLE_MAX)
    after = np.array([m.position for m in loop.true[n_kill:]])
    speeds = np.array([m.velocity for m in loop.true[n_kill:]])
    held = np.array(loop.desired[-1].position)       # where the controller holds the arm
    moved = np.degrees(np.max(np.abs(after - q_kill), axis=0))
    off = np.degrees(np.abs(after[-1] - held))
    print(f'observer killed: moved {moved} deg, rests {off} deg from the held position, at '
          f'rest after {time.monotonic() - t_kill:.1f} s ({rested})')
    assert rested, (np.sqrt(np.mean(speeds[-REST_SAMPLES:] ** 2, axis=0)),
                    np.degrees(np.ptp(after[-REST_SAMPLES:], axis=0)), loop.log_text())
    assert np.all(off < 0.5), (off, loop.log_text())
    # the travel after the kill (4-6 deg idle): judged unless the machine also stalled the
    # measurements past input_timeout (the controller then brakes blind on the propagated state,
    # a second fault, the stalled sim arm's test; a 0.2 s stall at the move's 54 deg/s adds 11)
    stalled = '-> braking: joint_states older than' in loop.log_text()
    print(f'measurements stalled past input_timeout too: {stalled}')
    if not stalled:
        assert np.all(moved < 15.0), (moved, loop.log_text())
    else:
        # the double fault's own bound: the 15 deg and what a stall of the measurements adds
        # at the move's speed (11 deg for 0.2 s at 54 deg/s), rounded up
        assert np.all(moved < 30.0), (moved, loop.log_text())
    # without the watchdog the shoulder settles 19-21 deg off, here it is held: the desired
    # state stopped (q_d' = 0) instead of running on to the goal
    np.testing.assert_allclose(loop.desired[-1].velocity, 0.0, atol=1e-9)
    assert np.degrees(abs(held[0] - 1.0)) > 5.0


def test_sim_arm_killed_the_controller_stops_commanding_without_saturating(ros, loop):
    loop.wait_moving()
    n_kill = len(loop.cmds)
    loop.kill('sim_arm_node')
    limit = np.array([186.4, 89.4])
    # the controller brakes, then latches the fault (input_timeout + hold_timeout on its clock:
    # how soon the commands stop, seen from here, is the machine's)
    assert ros.spin_until(lambda: '-> fault' in loop.log_text(), 10.0), loop.log_text()
    after = [tau for _, tau in loop.cmds[n_kill:]]
    print(f'sim arm killed: {len(after)} commands after the kill')
    assert all(np.all(np.abs(tau) < 0.99 * limit) for tau in after), after
    # latched: silent once the commands sent before the fault have come in, and it stays so
    assert ros.spin_until(lambda: loop.quiet_for(0.3), 10.0)
    last = len(loop.cmds)
    ros.spin_for(0.5)
    assert len(loop.cmds) == last


# -- stalls: a node stopped (SIGSTOP) mid-move, then continued -------------------------------
def _stall(loop, exe: str, seconds: float) -> None:
    proc = loop.procs[exe]
    proc.send_signal(signal.SIGSTOP)
    try:
        time.sleep(seconds)   # the stall itself: the process is stopped for this long
    finally:
        proc.send_signal(signal.SIGCONT)


def _saturated(loop) -> int:
    limit = np.array([186.4, 89.4])   # N m, the URDF effort limits
    return sum(bool(np.any(np.abs(tau) >= 0.99 * limit)) for _, tau in loop.cmds)


@pytest.mark.parametrize('exe', ['controller_node', 'observer_node'])
def test_a_stalled_controller_or_observer_recovers_by_itself_without_saturating(ros, loop, exe):
    loop.wait_moving()
    _stall(loop, exe, 0.3)
    resumed_at = time.time()   # the stall's end, on the clock the sim arm stamps with
    goal = np.array(GOAL)

    def after() -> list:
        return [m for m in loop.true if stamp_to_seconds(m.header.stamp) > resumed_at]

    assert ros.spin_until(lambda: len(after()) > 0, 10.0), loop.log_text()
    gap = np.abs(goal - after()[0].position)   # rad to the user's goal as the stall ended

    def resumed() -> bool:
        # the loop, by itself, takes the arm on to the user's goal: half of what was left of
        # the way, which a hold (the stall's stop, 4-8 deg at the move's speed) does not
        # reach; whether the move then ends within a time is the machine's (on a loaded one
        # every stale input holds and re-plans it), not the recovery's
        left = np.abs(goal - np.array([m.position for m in after()]))
        return bool(np.all(left.min(axis=0) <= 0.5 * gap))

    assert ros.spin_until(resumed, 15.0), (np.degrees(gap), loop.log_text())
    assert '-> fault' not in loop.log_text()
    assert _saturated(loop) == 0, loop.log_text()
    assert all(proc.poll() is None for proc in loop.procs.values()), loop.log_text()


def test_a_stalled_sim_arm_is_braked_and_the_fault_latched_without_saturating(ros, loop):
    loop.wait_moving()
    _stall(loop, 'sim_arm_node', 0.3)   # past input_timeout + hold_timeout: sensor loss

    def at_rest() -> bool:
        last = loop.true[-REST_SAMPLES:]
        speed = np.sqrt(np.mean(np.square([m.velocity for m in last]), axis=0))
        return bool(np.all(speed < 0.1))

    # braked to rest, the fault latched: waited for, not assumed of a fixed window
    assert ros.spin_until(lambda: '-> fault' in loop.log_text() and at_rest(), SETTLE_MAX), \
        loop.log_text()
    assert _saturated(loop) == 0, loop.log_text()
    loop.logs['controller_node'].flush()
    loop.logs['controller_node'].seek(0)
    text = loop.logs['controller_node'].read()
    assert '-> fault' in text and 'hold_timeout' in text, text[-3000:]


# -- in-process: absurd values into the running loop ---------------------------------------
def three_nodes(ros, **controller):
    # the three on one executor in this process, with the tester: on a loaded machine that one
    # thread falls behind the streams, and a depth-10 queue would drop the one injected message
    # a test is about. Deep reliable queues keep every message (the handling is under test, not
    # the delivery; the nodes' drop behaviour is test_nodes' and the soak's)
    from_file = ['--ros-args', '--params-file', PARAMS]
    with mock.patch.dict(os.environ, {STREAM_QOS_ENV: 'reliable:1000'}):
        sim = ros.add(SimArmNode(context=ros.context, cli_args=from_file + [
            '-p', 'sim_arm:command_timeout:=0.5']))
        obs = ros.add(ObserverNode(context=ros.context, cli_args=from_file))
        extra = [a for k, v in controller.items() for a in ('-p', f'controller:{k}:={v}')]
        ctl = ros.add(ControllerNode(context=ros.context, cli_args=from_file + [
            '-p', 'controller:move_start:=0.2'] + extra))
    return sim, obs, ctl


def test_absurd_effort_into_the_observer_is_refused(ros):
    sim, obs, ctl = three_nodes(ros)
    est = ros.collect(JointState, 'joint_states_estimated')
    true = ros.collect(JointState, 'joint_states_true')
    assert ros.spin_until(lambda: ctl.trajectory is not None and len(est) > 60, 20.0)
    # one message on the command topic, from a second publisher, removed once it is taken in
    # (while it exists the sim arm sees two controllers and locks: a hold this test is not of)
    pub = ros.publisher(Float64MultiArray, 'effort_controller/commands', subscribers=2)
    n = len(est)
    pub.publish(Float64MultiArray(data=[1e6, 1e6]))
    assert ros.spin_until(lambda: obs.pipeline.rejected['effort_beyond_limit'] >= 1, 5.0)
    ros.tester.destroy_publisher(pub)
    assert ros.spin_until(lambda: len(est) > n + 75, 10.0)
    v = np.array([m.velocity for m in est[n:]])
    print(f'1e6 N m effort: largest estimate {np.max(np.abs(v), axis=0)} rad/s')
    # taken, this effort would drive the estimates to 1e207 rad/s (clamped to the URDF limit:
    # full torque the arm never applied); it is refused, as the arm refuses it
    assert obs.pipeline.rejected['effort_beyond_limit'] == 1
    assert np.all(np.abs(v) <= 4.0)
    # by the refusal, not by max_velocity's restart of an estimate already gone
    assert not [k for k in obs.pipeline.events if k.startswith('restart_')], obs.pipeline.events
    # and comes back to the truth: the last ten estimates against the true state at their stamps
    truth = {stamp_to_seconds(m.header.stamp): m.velocity for m in true}
    back = [(m.velocity, truth[t]) for m in est[-40:]
            if (t := stamp_to_seconds(m.header.stamp)) in truth][-10:]
    assert len(back) == 10, len(back)
    assert np.all(np.abs(np.array([b[0] for b in back]) - np.array([b[1] for b in back])) < 0.3)


def test_position_glitches_are_rejected_as_outliers_and_out_of_limits(ros):
    sim, obs, ctl = three_nodes(ros)
    est = ros.collect(JointState, 'joint_states_estimated')
    assert ros.spin_until(lambda: ctl.trajectory is not None and len(est) > 60, 20.0)
    pub = ros.tester.create_publisher(JointState, 'joint_states', 10)
    assert ros.spin_until(lambda: pub.get_subscription_count() >= 2, 5.0)
    q = np.array(est[-1].position)
    n = len(est)
    for k, bad in enumerate(([1e10, q[1]], [q[0] + 0.3, q[1]])):
        stamp = ros.tester.get_clock().now().to_msg()
        pub.publish(joint_state(NAMES, stamp, bad))
        assert ros.spin_until(lambda: sum(obs.pipeline.rejected.values()) >= k + 1, 5.0), \
            obs.pipeline.rejected
    assert ros.spin_until(lambda: len(est) > n + 30, 5.0)
    assert obs.pipeline.rejected['out_of_limits'] == 1
    assert obs.pipeline.rejected['outlier'] == 1
    assert all(np.all(np.abs(m.velocity) < 4.0) for m in est[n:])
    assert ctl.supervisor.mode == 'tracking'


def test_zero_stamp_is_rejected_with_a_hint(ros):
    obs = ros.add(ObserverNode(context=ros.context))
    pub = ros.publisher(JointState, 'joint_states')
    pub.publish(joint_state(NAMES, ros.tester.get_clock().now().to_msg(), [0.0, 0.0]))
    assert ros.spin_until(lambda: obs.published == 1, 5.0)
    from builtin_interfaces.msg import Time
    pub.publish(joint_state(NAMES, Time(sec=0, nanosec=0), [0.0, 0.0]))
    old = ros.tester.get_clock().now().nanoseconds - 5 * 10**9
    pub.publish(joint_state(NAMES, Time(sec=old // 10**9, nanosec=old % 10**9), [0.0, 0.0]))
    assert ros.spin_until(lambda: sum(obs.pipeline.rejected.values()) == 2, 5.0)
    assert obs.pipeline.rejected == {'zero_stamp': 1, 'clock_skew': 1}
    assert obs._hinted == {'zero_stamp', 'clock_skew'}


def test_two_controllers_on_one_arm_hold_it(ros):
    sim, obs, ctl = three_nodes(ros)
    assert ros.spin_until(lambda: ctl.trajectory is not None, 20.0)
    second = ros.add(ControllerNode(context=ros.context, cli_args=[
        '--ros-args', '--params-file', PARAMS]))
    assert ros.spin_until(lambda: sim.locked and ctl.supervisor.external_hold
                          and second.supervisor.external_hold, 10.0)
    assert 'publishers' in sim.locked
    true = ros.collect(JointState, 'joint_states_true')
    assert ros.spin_until(lambda: len(true) > 30, 5.0)
    # locked: the arm does not move whatever the two controllers send
    assert np.all(np.abs([m.velocity for m in true[-20:]]) == 0.0)
    ros.executor.remove_node(second)
    ros.nodes.remove(second)
    second.destroy_node()
    assert ros.spin_until(lambda: not ctl.supervisor.external_hold, 10.0)


def test_stuck_sensor_makes_the_controller_brake_and_latch_and_reset_clears_it(ros):
    obs = ros.add(ObserverNode(context=ros.context))
    ctl = ros.add(ControllerNode(context=ros.context, parameter_overrides=params(
        move_start=0.1)))
    pub = ros.publisher(JointState, 'joint_states', subscribers=2)
    diags = ros.collect(DiagnosticArray, '/diagnostics')
    frozen = [0.0, 0.0]

    def publish_frozen():
        pub.publish(joint_state(NAMES, ros.tester.get_clock().now().to_msg(), frozen))

    timer = ros.tester.create_timer(1.0 / 150.0, publish_frozen)
    try:
        assert ros.spin_until(lambda: ctl.supervisor.mode == 'fault', 10.0), \
            ctl.supervisor.log
    finally:
        ros.tester.destroy_timer(timer)
    n_frozen = obs.published
    whys = [why for *_, why in ctl.supervisor.log]
    assert any('stuck sensor' in why for why in whys), whys
    assert ros.spin_until(lambda: any(
        s.level == b'\x02' and 'controller' in s.name for d in diags for s in d.status), 3.0)
    # the latched fault is cleared by ~/reset only once the inputs are fresh
    client = ros.tester.create_client(Trigger, '/controller/reset')
    assert client.wait_for_service(timeout_sec=5.0)

    def reset() -> Trigger.Response:
        future = client.call_async(Trigger.Request())
        ros.executor.spin_until_future_complete(future, timeout_sec=5.0)
        assert future.done()
        return future.result()

    # refused while the inputs are stale: once the last frozen sample is input_timeout old
    sup = ctl.supervisor
    assert ros.spin_until(lambda: ctl.get_clock().now().nanoseconds * 1e-9 - sup.t_meas
                          > sup.s.input_timeout, 5.0)
    assert not reset().success
    # fresh, live measurements again (the sensor's noise: not stuck); latched, no command yet
    cmds = ros.collect(Float64MultiArray, 'effort_controller/commands')
    rng = np.random.default_rng(0)

    def publish_live():
        pub.publish(joint_state(NAMES, ros.tester.get_clock().now().to_msg(),
                                rng.normal(0.0, 0.0014, 2).tolist()))

    timer = ros.tester.create_timer(1.0 / 150.0, publish_live)
    try:
        assert ros.spin_until(lambda: obs.published >= n_frozen + 10, 5.0)
        assert ctl.supervisor.mode == 'fault' and not cmds
        answer = reset()
        assert answer.success, answer.message
        assert ctl.supervisor.mode == 'tracking'
        assert ros.spin_until(lambda: len(cmds) >= 10, 5.0)   # the commands resume
    finally:
        ros.tester.destroy_timer(timer)
    assert all(np.all(np.isfinite(c.data)) for c in cmds)


def test_sim_arm_locks_when_commands_stop(ros):
    sim = ros.add(SimArmNode(context=ros.context, parameter_overrides=params(
        noise_stddev_deg=0.0, initial_position=[0.3, 0.2])))
    true = ros.collect(JointState, 'joint_states_true')
    cmd = ros.publisher(Float64MultiArray, 'effort_controller/commands')
    assert ros.spin_until(lambda: len(true) >= 5, 5.0)
    cmd.publish(Float64MultiArray(data=[0.0, 0.0]))    # one command: the arm starts to fall
    assert ros.spin_until(lambda: sim.locked, 5.0)
    n = len(true)
    assert ros.spin_until(lambda: len(true) >= n + 20, 5.0)
    q = np.array([m.position for m in true[n + 1:]])
    np.testing.assert_array_equal(q, q[:1].repeat(len(q), axis=0))   # locked where it was
    assert all(np.all(np.array(m.velocity) == 0.0) for m in true[n + 1:])
    np.testing.assert_allclose(true[-1].effort, sim.arm.gravity(q[-1]))  # what holds it
    assert abs(q[-1][0] - 0.3) > 1e-3                # it had started to fall before the lock
    with pytest.raises(ParamError, match='on_timeout'):
        SimArmNode(context=ros.context, parameter_overrides=params(on_timeout='drop'))


@pytest.mark.parametrize('node, overrides, words', [
    (ObserverNode, {'gains': [296.0, 30.0]}, 'keep the rate below'),
    (ControllerNode, {'kp': [1e12, 500.0]}, 'unstable'),
    (ControllerNode, {'kd': [1e308, 48.0]}, 'unstable'),
    (ControllerNode, {'goal_position': [5.0, 4.0]}, 'outside its URDF limits'),
    (ControllerNode, {'input_timeout': 0.005}, 'not longer than one sample_period'),
])
def test_unsafe_settings_refused_at_start(ros, node, overrides, words):
    with pytest.raises((SafetyError, ParamError, ValueError), match=words):
        node(context=ros.context, parameter_overrides=params(**overrides))


def test_unsafe_gains_refused_at_run_time_nothing_half_applied(ros):
    ctl = ros.add(ControllerNode(context=ros.context))
    result = ctl.set_parameters_atomically([Parameter('kp', value=[200.0, 600.0]),
                                            Parameter('kd', value=[1e6, 48.0])])
    assert not result.successful and 'unstable' in result.reason
    np.testing.assert_array_equal(ctl.controller.kp, LIVE_KP)
    obs = ros.add(ObserverNode(context=ros.context))
    for bad in ([float('nan'), 30.0], [0.0, 30.0], [296.0, 30.0]):
        result = obs.set_parameters([Parameter('gains', value=bad)])[0]
        assert not result.successful and len(result.reason.splitlines()) == 1
    np.testing.assert_array_equal(obs.pipeline.estimator.gains, [20.0, 30.0])


def test_every_node_reports_on_diagnostics(ros):
    sim, obs, ctl = three_nodes(ros)
    diags = ros.collect(DiagnosticArray, '/diagnostics')
    names = {'/sim_arm', '/observer', '/controller'}
    assert ros.spin_until(lambda: names <= {s.name for d in diags for s in d.status}, 10.0)
    keys = {s.name: {kv.key for kv in s.values} for d in diags for s in d.status}
    assert {'rate_hz', 'mode', 'joint_states_age_s', 'estimate_age_s', 'sample_age_ms',
            'estimate_age_ms', 'runaway_trips'} <= keys['/controller']
    assert {'rate_hz', 'rejected', 'events'} <= keys['/observer']


def test_sighup_stops_a_node_and_it_dies_with_its_parent(tmp_path):
    env = dict(os.environ)
    proc = subprocess.Popen([str(BIN / 'observer_node')], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, env=env)
    try:
        time.sleep(0.5)  # let it install its handlers (a SIGHUP before that kills it anyway)
        _wait_for_line(proc, 'estimator', 30.0)
        proc.send_signal(signal.SIGHUP)
        code = proc.wait(timeout=15)
        assert code == 0, proc.stdout.read()
    finally:
        if proc.poll() is None:
            proc.kill()
    # a parent that is SIGKILLed takes its node with it (launch.sh sets the variable)
    log = tmp_path / 'child.log'
    script = (f'{BIN / "observer_node"} > {log} 2>&1 & echo $! > {tmp_path / "pid"}; wait')
    parent = subprocess.Popen(['bash', '-c', f'export MANIP_OBSERVER_PARENT_PID=$$; {script}'],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                              start_new_session=True)
    try:
        deadline = time.monotonic() + 30.0
        # the node is up (the variable is read at start) once it has logged its estimator
        while time.monotonic() < deadline and not (
                (tmp_path / 'pid').exists() and log.exists() and 'estimator' in log.read_text()):
            time.sleep(0.05)
        assert log.exists() and 'estimator' in log.read_text(), 'the child node did not start'
        child = int((tmp_path / 'pid').read_text())
        parent.send_signal(signal.SIGKILL)
        parent.wait(timeout=10)
        deadline = time.monotonic() + 15.0
        while _alive(child) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not _alive(child), 'the node outlived its SIGKILLed parent'
    finally:
        if _group_alive(parent.pid):
            os.killpg(parent.pid, signal.SIGKILL)


def _wait_for_line(proc, text, timeout):
    deadline = time.monotonic() + timeout
    seen = ''
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        seen += line
        if text in line:
            return
        if not line and proc.poll() is not None:
            break
    pytest.fail(f'no line with {text!r}: {seen[-2000:]}')


def _alive(pid: int) -> bool:
    try:
        with open(f'/proc/{pid}/stat') as f:
            return f.read().split(')')[-1].split()[0] != 'Z'
    except OSError:
        return False


def _group_alive(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
        return True
    except OSError:
        return False


@pytest.mark.parametrize('overshoot', [0.5, 0.0])
def test_an_outside_torque_pushes_the_elbow_past_its_limit_and_it_is_brought_back(ros, overshoot):
    # the elbow driven to 3.0 rad, 0.14 rad inside its URDF limit (pi), then pushed outward by
    # 40 N m on the sim arm's disturbance input for 1 s of the arm's time. In lockstep (the arm
    # owns the clock): a stall of the machine must not stand in for the push (a 0.28 s stall
    # of the arm's timer is a sensor loss, and the watchdog's braking and latched fault then
    # leave the arm to the push: past the overshoot, every sample refused)
    from_file = ['--ros-args', '--params-file', PARAMS, '-p', 'use_sim_time:=true']
    guards = ['-p', f'observer:limit_overshoot:={overshoot}',
              '-p', f'controller:limit_overshoot:={overshoot}']
    sim = ros.add(SimArmNode(context=ros.context, cli_args=from_file + [
        '-p', 'sim_arm:lockstep:=true']))
    obs = ros.add(ObserverNode(context=ros.context, cli_args=from_file + guards + [
        '-p', 'observer:lockstep:=true']))
    ctl = ros.add(ControllerNode(context=ros.context, cli_args=from_file + guards + [
        '-p', 'controller:move_start:=0.2', '-p', 'controller:move_duration:=1.5',
        '-p', 'controller:goal_position:=[1.0, 3.0]', '-p', 'controller:lockstep:=true']))
    true = ros.collect(JointState, 'joint_states_true')
    est = ros.collect(JointState, 'joint_states_estimated')
    cmds = ros.collect(Float64MultiArray, 'effort_controller/commands')
    push = ros.publisher(Float64MultiArray, '/sim_arm/disturbance_effort')
    upper = sim.arm.upper_limit[1]

    def arm_time():
        return stamp_to_seconds(true[-1].header.stamp)

    # wall-time bounds: a lockstep run goes at the speed the machine allows
    assert ros.spin_until(lambda: ctl.trajectory is not None and true and abs(
        true[-1].position[1] - 3.0) < 0.01 and ctl.supervisor.mode == 'tracking', 60.0)
    n_est = len(est)
    push.publish(Float64MultiArray(data=[0.0, 40.0]))
    assert ros.spin_until(lambda: sim.events['disturbance'] == 1, 5.0)
    t_push = arm_time()
    assert ros.spin_until(lambda: arm_time() - t_push > 1.0, 30.0)
    push.publish(Float64MultiArray(data=[]))     # the push ends
    assert ros.spin_until(lambda: sim.events['disturbance'] == 2, 5.0)
    highest = max(m.position[1] for m in true)
    print(f'limit_overshoot {overshoot}: elbow up to {highest:.3f} rad (limit {upper:.3f}); '
          f'observer rejected {dict(obs.pipeline.rejected)}, events {dict(obs.pipeline.events)}')
    assert highest > upper + 0.05, highest      # it went past the limit and its margin
    if not overshoot:
        # without the overshoot the samples out there are refused: the estimates stop
        assert obs.pipeline.rejected['out_of_limits'] > 0
        return
    assert obs.pipeline.rejected['out_of_limits'] == 0 and obs.pipeline.events['past_limit'] > 0
    # brought back inside, to the goal, tracking
    assert ros.spin_until(lambda: abs(true[-1].position[1] - 3.0) < 0.01
                          and ctl.supervisor.mode == 'tracking', 60.0), (
        true[-1].position, ctl.supervisor.mode, ctl.supervisor.log[-3:])
    # estimates all along: no sample of the push lost to the observer
    stamps = [stamp_to_seconds(m.header.stamp) for m in est[n_est:]]
    assert max(np.diff(stamps)) < 0.05, max(np.diff(stamps))
    limit = np.asarray(ctl.arm.effort_limit)
    assert not any(np.any(np.abs(c.data) >= 0.99 * limit) for c in cmds)


#: s of simulated time of the absurd-command test's lockstep runs, and when the command comes:
#: the move has ended by 0.6 s, and the nodes' graph checks (every 0.1 s of the arm's time)
#: are 50 ms away, so that none sees the second publisher in the few milliseconds it lives
ABSURD_RUN, ABSURD_AT = 2.6, 2.05


def _resting_lockstep_run(absurd_command: bool) -> tuple:
    """
    Run the three nodes in lockstep, the arm at rest; return what the arm and the observer said.

    With ``absurd_command`` a second publisher sends one 1e6 N m command at ABSURD_AT s of the
    arm's time and is gone once the arm and the observer have taken it (as ``ros2 topic pub
    --once``). Returns (joint_states_true, joint_states_estimated, the arm's rejections, the
    observer's) with the states as (stamp, position, velocity, effort).
    """
    import struct
    from ros_helpers import Harness
    ros = Harness()
    try:
        from_file = ['--ros-args', '--params-file', PARAMS, '-p', 'use_sim_time:=true']
        sim = ros.add(SimArmNode(context=ros.context, cli_args=from_file + [
            '-p', 'sim_arm:lockstep:=true', '-p', f'sim_arm:lockstep_duration:={ABSURD_RUN}']))
        obs = ros.add(ObserverNode(context=ros.context, cli_args=from_file + [
            '-p', 'observer:lockstep:=true']))
        ctl = ros.add(ControllerNode(context=ros.context, cli_args=from_file + [
            '-p', 'controller:move_start:=0.1', '-p', 'controller:move_duration:=0.5',
            '-p', 'controller:goal_position:=[0.0, 0.0]', '-p', 'controller:lockstep:=true']))
        true = ros.collect(JointState, 'joint_states_true')
        est = ros.collect(JointState, 'joint_states_estimated')
        taken = []
        for node in (sim, obs):
            sub = next(s for s in node.subscriptions
                       if s.topic_name == '/effort_controller/commands')

            def counted(raw, inner=sub.callback, who=node.get_name()):
                taken.extend([who] if struct.pack('<d', 1e6) in raw else [])
                inner(raw)
            sub.callback = counted
        # wall-time bounds: a lockstep run goes at the speed the machine allows
        if absurd_command:
            assert ros.spin_until(lambda: true and stamp_to_seconds(
                true[-1].header.stamp) >= ABSURD_AT + 1.0, 60.0)
            pub = ros.tester.create_publisher(Float64MultiArray, 'effort_controller/commands',
                                              10)
            assert ros.spin_until(lambda: pub.get_subscription_count() >= 2, 5.0)
            pub.publish(Float64MultiArray(data=[1e6, 1e6]))
            assert ros.spin_until(lambda: len(taken) == 2, 5.0), taken   # both have taken it
            ros.tester.destroy_publisher(pub)
        assert ros.spin_until(lambda: sim.done, 60.0)
        n_true = sim._sample
        assert ros.spin_until(lambda: len(true) >= n_true and len(est) >= n_true, 10.0)
        assert ctl.trajectory is not None and ctl.trajectory.t_end < ABSURD_AT + 1.0 - 0.3

        def states(msgs):
            return [(stamp_to_seconds(m.header.stamp), tuple(m.position), tuple(m.velocity),
                     tuple(m.effort)) for m in msgs]
        return states(true), states(est), dict(sim.rejected), dict(obs.pipeline.rejected)
    finally:
        ros.close()


def test_one_absurd_effort_command_from_a_second_publisher_leaves_the_resting_arm_still():
    # in lockstep (the arm owns the clock), so that the arm at rest is at rest on a loaded
    # machine too (a stall of the wall-clock loop moves it by degrees), and the run with the
    # command can be compared with the same run without it
    true, est, arm_rejected, obs_rejected = _resting_lockstep_run(absurd_command=True)
    ref_true, ref_est, _, _ = _resting_lockstep_run(absurd_command=False)
    t_cmd = ABSURD_AT + 1.0   # s, the arm's origin is at 1 s
    q_rest = np.array([q for t, q, _, _ in true if t <= t_cmd][-1])
    moved = np.degrees(np.max(np.abs([np.array(q) - q_rest for t, q, _, _ in true
                                      if t > t_cmd]), axis=0))
    print(f'one 1e6 N m command at rest: the arm moved {moved} deg; sim_arm rejected '
          f'{arm_rejected}; observer rejected {obs_rejected}')
    assert np.all(moved < 1.0), moved
    # refused by both, it changed nothing: the arm and the estimates are the run without it
    assert true == ref_true
    assert est == ref_est
    assert arm_rejected == {'beyond_effort_limit': 1}
    assert obs_rejected == {'effort_beyond_limit': 1}
