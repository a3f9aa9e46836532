"""The three nodes: each alone against scripted inputs, then together in one executor."""

from pathlib import Path
import subprocess
import sys

from manip_observer.bag.bagfile import stamp_to_ns
from manip_observer.bag.cdr import encode_joint_state
from manip_observer.config.params import LIVE_KD, LIVE_KP
from manip_observer.config.tables import ParamError
from manip_observer.core.controller import ComputedTorqueController
from manip_observer.core.plant import Plant
from manip_observer.core.safety import SafetyError
from manip_observer.ros.controller_node import ControllerNode
from manip_observer.ros.messages import joint_state, ns_to_stamp, stamp_to_seconds
from manip_observer.ros.observer_node import ObserverNode
from manip_observer.ros.run_composed import hand_over_in_memory
from manip_observer.ros.sim_arm_node import SimArmNode
from manip_observer.runtime.pipeline import EstimationPipeline
import numpy as np
import pytest
from rclpy.parameter import Parameter
from ros_helpers import params
from rosgraph_msgs.msg import Clock as ClockMsg
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, Header

pytestmark = pytest.mark.timeout(60)

ROOT = Path(__file__).resolve().parent.parent
UR5 = next(Path(sys.prefix).glob('lib/python3*/site-packages/cmeel.prefix/share/'
                                 'example-robot-data/robots/ur_description/urdf/ur5_robot.urdf'),
           None)


def finite(msgs, field):
    return all(np.all(np.isfinite(getattr(m, field))) for m in msgs)


# -- sim_arm -----------------------------------------------------------------------------------
def test_sim_arm_falls_under_zero_effort_like_the_plant(ros):
    q0 = [0.3, -0.2]
    # one command, then free fall: the command time-out (test_faults) is switched off here
    sim = ros.add(SimArmNode(context=ros.context, parameter_overrides=params(
        noise_stddev_deg=0.0, initial_position=q0, command_timeout=0.0)))
    meas = ros.collect(JointState, 'joint_states')
    true = ros.collect(JointState, 'joint_states_true')
    cmd = ros.publisher(Float64MultiArray, 'effort_controller/commands')
    assert ros.spin_until(lambda: len(true) >= 20, 5.0)
    # held by gravity compensation before the first command: at rest, effort g(q0)
    held = list(true)
    g0 = sim.arm.gravity(np.array(q0))
    for m in held:
        np.testing.assert_allclose(m.position, q0, atol=1e-12)
        np.testing.assert_allclose(m.velocity, 0.0, atol=1e-12)
        np.testing.assert_allclose(m.effort, g0, atol=1e-12)
    cmd.publish(Float64MultiArray(data=[0.0, 0.0]))
    assert ros.spin_until(lambda: sim.last_command is not None, 5.0)

    # the command applies from the first physics step starting at or after its receipt
    t_cmd, k_cmd = sim.last_command
    assert sim.step_time_ns(k_cmd - 1) < t_cmd <= sim.step_time_ns(k_cmd)
    # every later sample equals the Plant from rest, stepped (K - k_cmd) times under zero effort
    # (the samples the tester's queues took in: a stall may make them drop some)
    plant = Plant(sim.arm, np.array(q0), physics_rate=1500.0)
    steps = {sim.sample_time_ns(i): i * sim.steps_per_sample for i in range(1, 2000)}

    def after_command():
        return [m for m in true if steps[stamp_to_ns(m.header.stamp)] > k_cmd]

    assert ros.spin_until(lambda: len(after_command()) >= 50, 10.0)
    moving = after_command()
    for m in moving:
        while plant.steps < steps[stamp_to_ns(m.header.stamp)] - k_cmd:
            plant.step(np.zeros(2))
        np.testing.assert_allclose(m.position, plant.q, rtol=0, atol=1e-9)
        np.testing.assert_allclose(m.velocity, plant.v, rtol=0, atol=1e-9)
        np.testing.assert_allclose(m.effort, 0.0, atol=0)
    # it falls: the first step's acceleration is pin.aba's under zero effort, q goes down
    qdd = sim.arm.psi(np.array(q0), np.zeros(2), np.zeros(2))
    assert np.all(qdd < 0) and np.all(np.array(moving[-1].position) < np.array(q0))

    # joint_states: the same stamps, noise-free positions here, velocity and effort empty
    by_stamp = {stamp_to_ns(m.header.stamp): m for m in true}
    both = [m for m in meas if stamp_to_ns(m.header.stamp) in by_stamp]
    assert len(both) >= 50
    for m in both:
        assert m.name == ['shoulder', 'elbow'] and not m.velocity and not m.effort
        np.testing.assert_array_equal(m.position, by_stamp[stamp_to_ns(m.header.stamp)].position)
    # 150 Hz stamps exactly (to the nanosecond rounding), in order; the first two samples may
    # reach the tester out of step while discovery completes. (After a stall of the machine
    # the timer publishes the samples due at once, and the tester's depth-10 queue may drop
    # some: how many arrive is the machine's, that each is on the grid is not)
    stamps = np.array([stamp_to_ns(m.header.stamp) for m in meas[2:]])
    periods = (stamps - stamps[0]) * 150.0 / 1e9
    assert np.all(np.diff(stamps) > 0) and np.all(np.abs(periods - np.round(periods)) < 1e-6)
    stats = sim.timing_stats()
    assert len(meas) <= stats['samples']
    # the timer runs at the sample rate: every sample is published on its grid stamp (above)
    # even when a tick is late. The rate is the timer's period (exact); the achieved mean
    # period only ever lengthens on a loaded machine, so only a timer too fast shows in it
    # (jitter is measured by benchmarks/live_latency.py)
    assert abs(sim.timer.timer_period_ns - 1e9 / 150.0) <= 1.0, sim.timer.timer_period_ns
    assert stats['mean_period'] > 0.9 / 150.0, stats
    print('sim_arm alone:', stats)


def test_sim_arm_integrates_at_a_command_only_the_steps_that_start_before_it(ros):
    sim = ros.add(SimArmNode(context=ros.context, parameter_overrides=params(
        noise_stddev_deg=0.0, command_timeout=0.0)))
    true = ros.collect(JointState, 'joint_states_true')
    assert ros.spin_until(lambda: len(true) >= 3, 5.0)
    done, sample = sim._step, sim._sample
    assert done == sample * sim.steps_per_sample  # a tick integrates to its sample only
    # a command's receipt at clock time t: the steps starting before t are final; integrated
    # now, without the command (still queued)
    t = sim.step_time_ns(done + 3) + 1
    sim._commands.append((t, np.zeros(2)))
    sim._integrate_ahead(t)
    assert sim._step == done + 4 and len(sim._commands) == 1 and sim.last_command is None
    # later, the steps to the next sample's (never past it), the command from step done + 4:
    # the first one starting at or after its receipt
    sim._integrate_ahead(sim.sample_time_ns(sample + 5))
    assert sim._step == (sample + 1) * sim.steps_per_sample and not sim._commands
    assert sim.last_command == (t, done + 4)
    np.testing.assert_array_equal(sim.applied, np.zeros(2))
    # the tick publishes that sample as it is, on its grid stamp
    due = sim.sample_time_ns(sample + 1)
    mine = lambda: [m for m in true if stamp_to_ns(m.header.stamp) == due]  # noqa: E731
    assert ros.spin_until(lambda: mine(), 5.0)
    np.testing.assert_array_equal(mine()[0].effort, np.zeros(2))


def test_sim_arm_waits_for_its_subscribers_so_none_misses_the_first_sample(ros):
    sim = ros.add(SimArmNode(context=ros.context, parameter_overrides=params(
        wait_for_subscribers=2, start_timeout=60.0)))
    created = sim._origin_ns
    first = ros.collect(JointState, 'joint_states')
    ros.spin_for(0.3)  # 45 sample periods with one of the two subscribers
    assert not sim.started and first == [] and sim.timing_stats()['samples'] == 0
    second = ros.collect(JointState, 'joint_states')
    assert ros.spin_until(lambda: len(first) >= 10 and len(second) >= 10, 10.0)
    assert sim.started
    # the grid starts a whole number of sample periods after the timer did, so its samples
    # fall due on the timer's ticks (not between them: that makes about a fifth of them late)
    periods = (sim._origin_ns - created) * 150.0 / 1e9
    assert periods >= 45 and abs(periods - round(periods)) < 1e-6
    # both got the arm's first sample, stamped on the grid that starts with the arm
    for got in (first, second):
        assert stamp_to_ns(got[0].header.stamp) == sim.sample_time_ns(1)


def test_sim_arm_starts_anyway_after_start_timeout(ros):
    sim = ros.add(SimArmNode(context=ros.context, parameter_overrides=params(
        wait_for_subscribers=5, start_timeout=0.2)))
    meas = ros.collect(JointState, 'joint_states')
    assert ros.spin_until(lambda: len(meas) >= 5, 10.0)
    assert sim.started


def test_sim_arm_rejects_bad_commands_and_keeps_the_last_one(ros):
    sim = ros.add(SimArmNode(context=ros.context, parameter_overrides=params(
        noise_stddev_deg=0.0, initial_position=[0.0, 0.0])))
    true = ros.collect(JointState, 'joint_states_true')
    cmd = ros.publisher(Float64MultiArray, 'effort_controller/commands')
    good = sim.arm.gravity(np.zeros(2)) + [0.0, 1.0]
    cmd.publish(Float64MultiArray(data=good.tolist()))
    assert ros.spin_until(lambda: sim.last_command is not None, 5.0)
    cmd.publish(Float64MultiArray(data=[1.0]))
    cmd.publish(Float64MultiArray(data=[float('nan'), 0.0]))
    cmd.publish(Float64MultiArray(data=[0.0, float('inf')]))
    assert ros.spin_until(lambda: sum(sim.rejected.values()) == 3, 5.0)
    n = len(true)
    assert ros.spin_until(lambda: len(true) >= n + 5, 2.0)
    assert sim.rejected == {'effort_length': 1, 'effort_non_finite': 2}
    np.testing.assert_array_equal(true[-1].effort, good)
    assert finite(true, 'position') and finite(true, 'velocity') and finite(true, 'effort')


def test_sim_arm_refuses_rates_that_are_not_multiples(ros):
    with pytest.raises(ParamError, match='physics_rate'):
        SimArmNode(context=ros.context, parameter_overrides=params(physics_rate=1000.0))


def test_sim_arm_noise_model_parameters(ros):
    node = ros.add(SimArmNode(context=ros.context, parameter_overrides=params(
        noise_model='spikes', spike_probability=1.0, spike_amplitude_sigma=20.0,
        position_noise_stddev_deg=0.1)))
    sensor = node.sensor
    assert sensor.noise_model == 'spikes' and sensor.sigma == pytest.approx(np.deg2rad(0.1))
    q = sensor.measure(np.zeros(2))          # every sample spikes: 20 sigma, give or take noise
    assert np.all(np.abs(q) > 15 * sensor.sigma) and list(sensor.spikes) == [1, 1]
    with pytest.raises(ParamError, match='noise_model'):
        SimArmNode(context=ros.context, parameter_overrides=params(noise_model='pink'))


# -- observer ----------------------------------------------------------------------------------
def drive_observer(ros, node, script, timeout=5.0):
    """
    Play ``script`` to the observer in lockstep, each message handled before the next.

    :param script: ('effort', values) and ('js', names, positions) items; a joint state is
        stamped with the tester's clock when it is sent
    :returns: the estimates received and the joint states sent (stamp, names, positions)
    """
    out = ros.collect(JointState, 'joint_states_estimated')
    pub_js = ros.publisher(JointState, 'joint_states')
    pub_cmd = ros.publisher(Float64MultiArray, 'effort_controller/commands')
    sent = []
    for item in script:
        handled = sum(node.pipeline.rejected.values()) + node.pipeline.effort_accepted + \
            node.published
        if item[0] == 'effort':
            pub_cmd.publish(Float64MultiArray(data=list(item[1])))
        else:
            stamp = ros.tester.get_clock().now().to_msg()
            pub_js.publish(joint_state(item[1], stamp, item[2]))
            sent.append((stamp, item[1], item[2]))

        def done():
            return sum(node.pipeline.rejected.values()) + node.pipeline.effort_accepted + \
                node.published > handled
        assert ros.spin_until(done, timeout), f'the observer did not handle {item}'
    assert ros.spin_until(lambda: len(out) >= node.published, 2.0)
    return out, sent


def replay_reference(node, script, sent, estimator, gains=None):
    """Feed an EstimationPipeline the same calls the node made (effort at its receipt times)."""
    ref = EstimationPipeline(node.arm, estimator, gains, max_gap=0.05)
    effort_times = iter(node.effort_times)
    js = iter(sent)
    estimates = []
    for item in script:
        if item[0] == 'effort':
            values = np.asarray(item[1], dtype=float)
            if values.size == node.arm.nv and np.all(np.isfinite(values)):
                assert ref.add_effort(next(effort_times), values)
            else:
                assert not ref.add_effort(0.0, values)
        else:
            stamp, names, positions = next(js)
            est = ref.add_joint_state(stamp_to_seconds(stamp), names, positions)
            if est is not None:
                estimates.append(est)
    return ref, estimates


def puma_script(n_samples=40):
    """Shuffled names with an extra joint, efforts between samples, and bad messages."""
    names = ['elbow', 'gripper', 'shoulder']
    script = []
    for i in range(n_samples):
        t = i / 150.0
        shoulder, elbow = 0.2 * np.sin(2.0 * t), -0.1 + 0.3 * t
        script.append(('effort', [40.0 + 5.0 * np.cos(t), 10.0 - i * 0.1]))
        script.append(('js', names, [elbow, 0.04, shoulder]))
        if i == 10:
            script += [('js', names, [float('nan'), 0.0, 0.1]),        # non-finite
                       ('js', ['elbow', 'gripper'], [0.1, 0.0]),        # shoulder missing
                       ('js', names, [0.1, 0.2]),                       # 3 names, 2 positions
                       ('effort', [1.0, 2.0, 3.0]),                     # wrong length
                       ('effort', [float('nan'), 1.0])]                 # non-finite effort
    return script


@pytest.mark.parametrize('estimator', ['observer', 'filtered_diff', 'kalman', 'levant',
                                       'full_order', 'model_kf'])
def test_observer_node_equals_the_pipeline_fed_the_same_messages(ros, estimator):
    # kalman's default S is for replay: in the live loop it needs S >= 50 (the delay margin)
    live = {'kalman_gains': [100.0]} if estimator == 'kalman' else {}
    node = ros.add(ObserverNode(context=ros.context, parameter_overrides=params(
        estimator=estimator, **live)))
    script = puma_script()
    out, sent = drive_observer(ros, node, script)
    ref, expected = replay_reference(node, script, sent, estimator, live.get('kalman_gains'))
    assert len(out) == len(expected) == 40
    for msg, est in zip(out, expected):
        assert msg.name == ['shoulder', 'elbow']
        assert stamp_to_seconds(msg.header.stamp) == est.t
        np.testing.assert_array_equal(msg.position, est.q)
        np.testing.assert_array_equal(msg.velocity, est.v)
        # effort: model_kf's disturbance estimate d^ (N m), empty for the others
        np.testing.assert_array_equal(msg.effort, [] if est.d is None else est.d)
    assert (estimator == 'model_kf') == any(len(m.effort) for m in out)
    assert finite(out, 'velocity') and finite(out, 'position')
    assert np.any(np.abs([m.velocity for m in out]) > 0.05)  # the estimates are not trivial
    assert node.pipeline.rejected == ref.rejected == {
        'non_finite': 1, 'missing_joint': 1, 'length_mismatch': 1, 'effort_length': 1,
        'effort_non_finite': 1}
    # the stamps are the measurements' stamps
    assert [m.header.stamp for m in out] == [s[0] for s in sent if not np.isnan(s[2][0])
                                             and len(s[1]) == 3 and len(s[2]) == 3]


def test_observer_node_gains_callback_refuses_bad_gains(ros):
    node = ros.add(ObserverNode(context=ros.context))
    assert list(node.get_parameter('gains').value) == [20.0, 30.0]
    for bad in ([1.0, 2.0, 3.0], [-1.0, 30.0], [400.0, 30.0]):
        result = node.set_parameters([Parameter('gains', value=bad)])[0]
        assert not result.successful and result.reason, bad
        assert list(node.get_parameter('gains').value) == [20.0, 30.0]
        np.testing.assert_array_equal(node.pipeline.estimator.gains, [20.0, 30.0])
    result = node.set_parameters([Parameter('gains', value=[400.0])])[0]
    assert 'keep the rate below' in result.reason
    result = node.set_parameters([Parameter('gains', value=[10.0, 15.0])])[0]
    assert result.successful
    np.testing.assert_array_equal(node.pipeline.estimator.gains, [10.0, 15.0])
    ro = node.set_parameters([Parameter('estimator', value='filtered_diff')])[0]
    assert not ro.successful and node.pipeline.estimator.name == 'observer'


def test_observer_node_tunes_the_active_estimators_own_gains_key(ros):
    node = ros.add(ObserverNode(context=ros.context, parameter_overrides=params(
        estimator='full_order', sample_period=0.02)))
    assert list(node.get_parameter('full_order_gains').value) == [5.0, 5.0]
    # checked at sample_period = 20 ms: w = 90 1/s is unstable there (stable at 150 Hz)
    result = node.set_parameters([Parameter('full_order_gains', value=[90.0])])[0]
    assert not result.successful and 'sample_period' in result.reason
    assert node.set_parameters([Parameter('full_order_gains', value=[15.0])])[0].successful
    np.testing.assert_array_equal(node.pipeline.estimator.gains, [15.0, 15.0])
    kf = ros.add(ObserverNode(context=ros.context, parameter_overrides=params(
        estimator='kalman', kalman_steady_state=True, kalman_gains=[50.0],
        position_noise_stddev_deg=0.2, max_loop_delay=0.0)))  # S = 50 lags: delay unchecked
    est = kf.pipeline.estimator
    assert est.steady_state and est.sigma == pytest.approx(np.deg2rad(0.2))
    np.testing.assert_array_equal(est.gains, [50.0, 50.0])
    mkf = ros.add(ObserverNode(context=ros.context, parameter_overrides=params(
        estimator='model_kf', model_kf_correlation_time=0.25, position_noise_stddev_deg=0.2)))
    est = mkf.pipeline.estimator
    assert est.correlation_time == 0.25 and est.sigma == pytest.approx(np.deg2rad(0.2))
    # no identification residual: 1 N m RMS, S = 2 rms^2 / T
    assert list(mkf.get_parameter('model_kf_gains').value) == [8.0, 8.0]
    assert mkf.set_parameters([Parameter('model_kf_gains', value=[1.0, 40.0])])[0].successful
    np.testing.assert_array_equal(est.gains, [1.0, 40.0])


def test_observer_node_checks_its_loop_on_the_controllers_gains_and_follows_them(ros):
    obs = ros.add(ObserverNode(context=ros.context))
    assert obs.loop is None and obs.loop_checks == 0   # no controller: not checked
    # the controller's own delay checks off, so that it takes gains the observer's loop cannot
    ctl = ros.add(ControllerNode(context=ros.context, parameter_overrides=params(
        max_loop_delay=0.0)))
    assert ros.spin_until(lambda: obs.loop is not None, 10.0), 'the controller was not seen'
    np.testing.assert_array_equal(obs.loop['kp'], LIVE_KP)
    np.testing.assert_array_equal(obs.loop['kd'], LIVE_KD)
    assert obs.loop['control_rate'] == 250.0 and obs.loop_error == ''
    # the paper's elbow gains, set live on the controller: the observer's check runs again on
    # them, and its 25 ms of margin is less than 2 x max_loop_delay
    result = ctl.set_parameters_atomically([Parameter('kp', value=[100.0, 500.0]),
                                            Parameter('kd', value=[55.0, 48.0])])
    assert result.successful, result.reason
    assert ros.spin_until(lambda: 'ms of extra delay on joint elbow' in obs.loop_error, 5.0)
    np.testing.assert_array_equal(obs.loop['kp'], [100.0, 500.0])
    # and its own gains are checked in that loop: refused while the controller runs these
    assert not obs.set_parameters([Parameter('gains', value=[25.0, 35.0])])[0].successful
    result = ctl.set_parameters_atomically([Parameter('kp', value=list(LIVE_KP)),
                                            Parameter('kd', value=[200.0, 18.0])])
    assert result.successful, result.reason
    assert ros.spin_until(lambda: obs.loop_error == '' and obs.loop['kd'][0] == 200.0, 5.0)
    # the noise of larger observer gains through the controller's K_d: refused
    result = obs.set_parameters([Parameter('gains', value=[120.0, 30.0])])[0]
    assert not result.successful and 'noise torque' in result.reason
    np.testing.assert_array_equal(obs.pipeline.estimator.gains, [20.0, 30.0])
    assert obs.loop_checks == 3


@pytest.mark.skipif(UR5 is None, reason='example-robot-data is not installed')
def test_observer_node_on_the_ur5(ros):
    # the PUMA values of the package's parameter file do not apply to the UR5: ignored
    node = ros.add(ObserverNode(context=ros.context, parameter_overrides=params(
        urdf_path=str(UR5), rotor_inertia=[4.71, 0.83], gains=[20.0, 30.0])))
    joints = node.arm.joint_names
    assert len(joints) == 6 and list(node.get_parameter('gains').value) == [20.0] * 6
    rng = np.random.default_rng(1)
    names = list(reversed(joints)) + ['finger_joint']
    q = np.array([0.1, -1.0, 1.2, -0.5, 0.3, 0.0])
    script = []
    for i in range(30):
        q = q + 0.0005 * np.arange(1, 7) + 1e-4 * rng.standard_normal(6)
        script.append(('effort', (node.arm.gravity(q) + 0.5).tolist()))
        script.append(('js', names, list(reversed(q.tolist())) + [0.0]))
    out, sent = drive_observer(ros, node, script)
    ref, expected = replay_reference(node, script, sent, 'observer')
    assert len(out) == len(expected) == 30
    for msg, est in zip(out, expected):
        assert msg.name == joints
        np.testing.assert_array_equal(msg.velocity, est.v)
    assert finite(out, 'velocity') and not node.pipeline.rejected


# -- controller --------------------------------------------------------------------------------
def test_controller_node_commands_eq6_limited_in_joint_order(ros):
    # one measurement and one estimate: the watchdog's time-out and rate limit are lifted here
    # (test_faults covers them)
    # the arm held still under a moving goal: the runaway guard (its own tests) is off here
    node = ros.add(ControllerNode(context=ros.context, parameter_overrides=params(
        move_start=0.1, move_duration=0.5, input_timeout=10.0, max_loop_delay=0.0,
        max_effort_rate=[1e12],
        runaway_saturation=0)))
    cmds = ros.collect(Float64MultiArray, 'effort_controller/commands')
    desired = ros.collect(JointState, 'desired_joint_states')
    pub_js = ros.publisher(JointState, 'joint_states')
    pub_est = ros.publisher(JointState, 'joint_states_estimated')
    q = np.array([0.2, -0.3])
    v = np.array([0.5, -0.4])
    stamp = ros.tester.get_clock().now().to_msg()
    # shuffled order, an extra joint
    pub_js.publish(joint_state(['gripper', 'elbow', 'shoulder'], stamp, [0.0, q[1], q[0]]))
    assert ros.spin_until(lambda: node.q is not None, 5.0)
    assert not cmds  # nothing before the first estimate
    pub_est.publish(joint_state(['elbow', 'shoulder'], stamp, q[::-1], v[::-1]))
    assert ros.spin_until(lambda: len(desired) >= 60, 5.0)
    assert ros.spin_until(lambda: len(cmds) >= len(desired), 1.0)
    np.testing.assert_array_equal(node.trajectory.q_start, q)  # from the measured position
    np.testing.assert_array_equal(node.trajectory.q_goal, [1.0, 1.5])
    reference = ComputedTorqueController(node.arm, LIVE_KP, LIVE_KD)
    limit = node.arm.effort_limit
    saturated = 0
    for cmd, des in zip(cmds, desired):
        t = stamp_to_seconds(des.header.stamp)
        qd, qd_dot, qd_ddot = node.trajectory.sample(t)
        tau, ff = reference.compute(q, v, qd, qd_dot, qd_ddot)
        np.testing.assert_array_equal(cmd.data, tau)
        np.testing.assert_array_equal(des.position, qd)
        np.testing.assert_array_equal(des.velocity, qd_dot)
        np.testing.assert_array_equal(des.effort, ff)
        assert des.name == ['shoulder', 'elbow']
        assert np.all(np.abs(cmd.data) <= limit)
        saturated += np.any(np.abs(cmd.data) == limit)
    # q held at 0.2 while q_d goes to 1.5 on the elbow: K_p (1.8) saturates it by the end
    assert saturated > 0
    # the quiet timer at control_rate (one estimate only): the median interval, which a stall
    # of the test process (one 47 ms gap seen) does not move
    stamps = [stamp_to_seconds(d.header.stamp) for d in desired]
    assert 0.8 * 0.004 < np.median(np.diff(stamps)) < 1.2 * 0.004


def test_controller_node_on_estimates_steps_on_each_estimate_then_on_its_timer(ros):
    node, cmds, desired, pub_js, pub_est = controller_in_loop(ros, control_trigger='estimate')
    assert node.loop_rate == pytest.approx(150.0)
    names, q, v = ['shoulder', 'elbow'], [0.2, -0.3], [0.0, 0.0]
    t0 = ros.tester.get_clock().now().nanoseconds
    period = int(1e9 / 150)
    for i in range(20):
        stamp = ns_to_stamp(t0 + i * period)
        pub_js.publish(joint_state(names, stamp, q))
        assert ros.spin_until(lambda: node.q is not None, 5.0)
        before, published = node._last_event_tick, node.published
        pub_est.publish(joint_state(names, stamp, q, v))
        # the estimate's own step, in its callback (a timer step would not set the mark)
        assert ros.spin_until(lambda: node._last_event_tick != before, 5.0)
        assert node.published > published
    assert ros.spin_until(lambda: len(cmds) >= 20, 2.0)
    # no more estimates: the timer steps on at control_rate (the watchdog holds the arm)
    n = node.published
    assert ros.spin_until(lambda: node.published > n + 10, 2.0)


def test_controller_node_refuses_the_estimate_of_a_long_superseded_sample(ros):
    node, cmds, _, pub_js, pub_est = controller_in_loop(ros)
    names, q = ['shoulder', 'elbow'], [0.2, -0.3]
    now = ros.tester.get_clock().now().nanoseconds
    pub_js.publish(joint_state(names, ns_to_stamp(now), q))
    assert ros.spin_until(lambda: node.q is not None, 5.0)
    # input_timeout is 10 s here: an estimate 11 s behind the latest sample, delivered now
    pub_est.publish(joint_state(names, ns_to_stamp(now - 11 * 10**9), q, [1.0, 1.0]))
    assert ros.spin_until(lambda: node.rejected['estimate_stale'] == 1, 5.0)
    assert node.trajectory is None and node.supervisor.mode == 'waiting'
    pub_est.publish(joint_state(names, ns_to_stamp(now), q, [0.0, 0.0]))   # its own estimate
    assert ros.spin_until(lambda: node.trajectory is not None, 5.0)


def test_controller_node_in_lockstep_steps_on_the_clock_whatever_the_trigger(ros):
    node = ros.add(ControllerNode(context=ros.context, parameter_overrides=params(
        control_trigger='estimate', lockstep=True)))
    assert node.trigger == 'timer' and node.loop_rate == node.control_rate == 250.0


def test_controller_node_in_lockstep_waits_for_the_first_sample_whatever_comes_first(ros):
    # the arm's /clock at the first tick after its first sample may be taken before that
    # sample's joint_states (two topics, no order between them): that tick waits for the
    # sample and its estimate, as every later one does, or the run depends on the load
    node = ros.add(ControllerNode(context=ros.context, parameter_overrides=params(
        lockstep=True, input_timeout=10.0, max_loop_delay=0.0)))
    acks = ros.collect(Header, 'lockstep/ack')
    clock = ros.publisher(ClockMsg, '/clock')
    pub_js = ros.publisher(JointState, 'joint_states')
    pub_est = ros.publisher(JointState, 'joint_states_estimated')
    for t_ns in (1_000_000_000, 1_004_000_000):   # no sample due yet: acknowledged at once
        clock.publish(ClockMsg(clock=ns_to_stamp(t_ns)))
    assert ros.spin_until(lambda: len(acks) == 2, 5.0)
    clock.publish(ClockMsg(clock=ns_to_stamp(1_008_000_000)))
    assert ros.spin_until(lambda: node._clock_ns == 1_008_000_000, 5.0)
    sample = ns_to_stamp(1_006_666_667)   # the first sample, 1/150 s after the origin
    names, q = node.arm.joint_names, [0.0] * node.arm.nv
    pub_js.publish(joint_state(names, sample, q))
    assert ros.spin_until(lambda: node.q is not None, 5.0)
    pub_est.publish(joint_state(names, sample, q, [0.0] * node.arm.nv))
    assert ros.spin_until(lambda: len(acks) == 3, 5.0)
    assert [stamp_to_ns(a.stamp) for a in acks] == [1_000_000_000, 1_004_000_000, 1_008_000_000]
    assert [a.frame_id for a in acks] == ['idle', 'idle', 'commanded']


def controller_in_loop(ros, **overrides):
    """
    Start a controller node whose move starts 50 ms after the first estimate.

    Its watchdog's time-out and rate limit are lifted (one measurement drives it). Returns
    the node, its collected commands and desired states, and publishers of joint_states and
    joint_states_estimated.
    """
    # the arm held still under a moving goal: the feedback torque grows, so the runaway guard
    # (its own tests) is off here
    node = ros.add(ControllerNode(context=ros.context, parameter_overrides=params(
        move_start=0.05, move_duration=0.5, input_timeout=10.0, max_loop_delay=0.0,
        max_effort_rate=[1e12],
        runaway_saturation=0, **overrides)))
    return (node, ros.collect(Float64MultiArray, 'effort_controller/commands'),
            ros.collect(JointState, 'desired_joint_states'),
            ros.publisher(JointState, 'joint_states'),
            ros.publisher(JointState, 'joint_states_estimated'))


def test_controller_node_hold_compensation_evaluates_eq6_half_a_period_ahead(ros):
    # hold_compensation: q_d at the middle of the 4 ms hold of the 250 Hz timer's steps
    # (desired_joint_states stamped there), the measurement and estimate carried to that time
    # with the desired acceleration
    node, cmds, desired, pub_js, pub_est = controller_in_loop(ros, hold_compensation=True,
                                                              control_trigger='timer')
    q, v = np.array([0.2, -0.3]), np.array([0.5, -0.4])
    stamp = ros.tester.get_clock().now().to_msg()
    pub_js.publish(joint_state(['shoulder', 'elbow'], stamp, q))
    assert ros.spin_until(lambda: node.q is not None, 5.0)
    pub_est.publish(joint_state(['shoulder', 'elbow'], stamp, q, v))
    assert ros.spin_until(lambda: len(desired) >= 40, 5.0)
    assert ros.spin_until(lambda: len(cmds) >= len(desired), 1.0)
    assert node.supervisor.s.hold_lead == pytest.approx(0.5 / 250.0)
    reference = ComputedTorqueController(node.arm, LIVE_KP, LIVE_KD)
    t_meas = node.supervisor.t_meas          # the measurement's receipt, the controller's clock
    moved = 0.0
    for cmd, des in zip(cmds, desired):
        t_des = stamp_to_seconds(des.header.stamp)    # the tick + 2 ms
        qd, qd_dot, qd_ddot = node.trajectory.sample(t_des)
        # from the receipt, capped at the lead + two sample periods (no later sample comes)
        span = min(t_des - t_meas, 0.5 / 250.0 + 2.0 * node.sample_period)
        tau, _ = reference.compute(q + v * span + 0.5 * qd_ddot * span ** 2,
                                   v + qd_ddot * span, qd, qd_dot, qd_ddot)
        # times as float seconds since the epoch are 2.4e-7 s apart: K_p |v| 2.4e-7 < 1e-4 N m
        np.testing.assert_allclose(cmd.data, tau, rtol=0.0, atol=1e-3)
        np.testing.assert_allclose(des.position, qd, rtol=0.0, atol=1e-6)
        moved = max(moved, float(np.max(np.abs(
            np.asarray(cmd.data) - reference.compute(q, v, *node.trajectory.sample(
                t_des - 0.002))[0]))))
    assert moved > 1.0   # N m: not eq. (6) on the held measurement


def test_controller_node_cancels_the_estimates_disturbance_capped_and_counted(ros):
    # disturbance_feedforward: eq. (6) minus the estimate's effort field (model_kf's d^), in
    # joint order; an absurd d^ is capped at max_disturbance, a non-finite one or none is not
    # used; all counted
    node, cmds, desired, pub_js, pub_est = controller_in_loop(ros,
                                                              disturbance_feedforward=True)
    q, v = np.array([0.2, -0.3]), np.array([0.5, -0.4])
    cap = 0.2 * node.arm.effort_limit
    np.testing.assert_allclose(node.controller.max_disturbance, cap)
    reference = ComputedTorqueController(node.arm, LIVE_KP, LIVE_KD)
    stamp = ros.tester.get_clock().now().to_msg()
    pub_js.publish(joint_state(['shoulder', 'elbow'], stamp, q))
    assert ros.spin_until(lambda: node.q is not None, 5.0)

    def commands_with(effort, used):
        """Send an estimate whose effort is ``effort`` (elbow first); check d^ = ``used``."""
        start = len(desired)
        pub_est.publish(joint_state(['elbow', 'shoulder'], ros.tester.get_clock().now().to_msg(),
                                    q[::-1], v[::-1], effort))
        assert ros.spin_until(lambda: len(desired) >= start + 20, 5.0)
        assert ros.spin_until(lambda: len(cmds) >= len(desired), 1.0)
        for cmd, des in list(zip(cmds, desired))[start + 2:]:   # past the estimate's receipt
            tau, ff = reference.compute(q, v, *node.trajectory.sample(
                stamp_to_seconds(des.header.stamp)), used)
            np.testing.assert_allclose(cmd.data, tau, rtol=0.0, atol=1e-9)
            np.testing.assert_allclose(des.effort, ff, rtol=0.0, atol=1e-9)

    commands_with([-3.0, 2.0], np.array([2.0, -3.0]))
    commands_with([0.0, 1e6], np.array([cap[0], 0.0]))   # finite, absurd: capped
    assert node.rejected['disturbance_capped'] >= 1
    commands_with([float('nan'), 1.0], None)
    assert node.rejected['disturbance_non_finite'] == 1
    commands_with([], None)                                 # e.g. the observer: eq. (6) alone
    assert node.rejected['disturbance_missing'] == 1
    assert finite(cmds, 'data')
    # a cap that is no cap is refused at start
    with pytest.raises(ParamError, match='max_disturbance: must be >= 0'):
        ControllerNode(context=ros.context, parameter_overrides=params(max_disturbance=[-1.0]))


def test_controller_node_rejects_bad_inputs_and_never_sends_non_finite(ros):
    node = ros.add(ControllerNode(context=ros.context, parameter_overrides=params(
        input_timeout=10.0, max_loop_delay=0.0)))
    cmds = ros.collect(Float64MultiArray, 'effort_controller/commands')
    pub_js = ros.publisher(JointState, 'joint_states')
    pub_est = ros.publisher(JointState, 'joint_states_estimated')
    names = ['shoulder', 'elbow']
    clock = ros.tester.get_clock()
    pub_js.publish(joint_state(names, clock.now().to_msg(), [0.0, float('nan')]))
    pub_js.publish(joint_state(['shoulder'], clock.now().to_msg(), [0.0]))
    assert ros.spin_until(lambda: sum(node.rejected.values()) == 2, 5.0)
    assert node.q is None
    pub_js.publish(joint_state(names, clock.now().to_msg(), [0.0, 0.0]))
    # finite but absurd: K_d v overflows to infinity, the command must not go out
    pub_est.publish(joint_state(names, clock.now().to_msg(), [0.0, 0.0], [1e308, 0.0]))
    assert ros.spin_until(lambda: node.rejected['non_finite_effort'] >= 3, 5.0)
    assert not cmds
    pub_est.publish(joint_state(names, clock.now().to_msg(), [0.0, 0.0], [float('nan'), 0.0]))
    assert ros.spin_until(lambda: node.rejected['estimate_non_finite'] == 1, 5.0)
    pub_est.publish(joint_state(names, clock.now().to_msg(), [0.0, 0.0], [0.0, 0.0]))
    assert ros.spin_until(lambda: len(cmds) >= 5, 5.0)
    assert finite(cmds, 'data')
    assert dict(node.rejected, non_finite_effort=0) == {
        'joint_states_non_finite': 1, 'joint_states_missing_joint': 1,
        'estimate_non_finite': 1, 'non_finite_effort': 0}


def test_controller_node_refuses_gains_without_delay_margin_and_keeps_the_old(ros):
    node = ros.add(ControllerNode(context=ros.context))
    # the paper's elbow gains: the hold on the fallback filter takes 26 ms, not 2 x 15 ms
    result = node.set_parameters_atomically([Parameter('kp', value=[100.0, 500.0]),
                                             Parameter('kd', value=[55.0, 48.0])])
    assert not result.successful and 'ms of extra delay on joint elbow' in result.reason
    np.testing.assert_array_equal(node.controller.kp, LIVE_KP)
    np.testing.assert_array_equal(node.controller.kd, LIVE_KD)
    with pytest.raises(SafetyError, match='max_loop_delay'):
        ControllerNode(context=ros.context, parameter_overrides=params(
            kp=[100.0, 500.0], kd=[55.0, 48.0]))


def test_controller_node_refuses_an_input_timeout_longer_than_the_loop_takes(ros):
    node = ros.add(ControllerNode(context=ros.context))
    # kd 30: the loop on the fallback filter takes 32 ms of extra delay, over 2 x 15 ms but
    # under the 50 ms an input may be late
    result = node.set_parameters([Parameter('kd', value=[30.0])])[0]
    assert not result.successful
    assert result.reason.startswith('input_timeout 0.05 s:') and '32.0 ms' in result.reason
    np.testing.assert_array_equal(node.controller.kd, LIVE_KD)
    with pytest.raises(SafetyError, match='input_timeout 0.08 s: .* 50.0 ms of extra delay'):
        ControllerNode(context=ros.context, parameter_overrides=params(input_timeout=0.08))
    shorter = ros.add(ControllerNode(context=ros.context, parameter_overrides=params(
        input_timeout=0.03)))
    assert shorter.set_parameters([Parameter('kd', value=[30.0])])[0].successful


def test_controller_node_gain_callback(ros):
    node = ros.add(ControllerNode(context=ros.context))
    for name, bad in (('kp', [-1.0, 500.0]), ('kp', [1.0, 2.0, 3.0]), ('kd', [-5.0]),
                      ('kp', [float('nan'), 1.0])):
        result = node.set_parameters([Parameter(name, value=bad)])[0]
        assert not result.successful and result.reason, (name, bad)
    np.testing.assert_array_equal(node.controller.kp, list(LIVE_KP))
    np.testing.assert_array_equal(node.controller.kd, list(LIVE_KD))
    assert list(node.get_parameter('kp').value) == list(LIVE_KP)
    assert node.set_parameters([Parameter('kd', value=[15.0])])[0].successful
    np.testing.assert_array_equal(node.controller.kd, [15.0, 15.0])
    np.testing.assert_array_equal(node.controller.kp, list(LIVE_KP))
    assert not node.set_parameters([Parameter('control_rate', value=100.0)])[0].successful


def test_estimates_handed_over_in_memory_reach_the_controller_at_once(ros):
    # run_composed --handoff memory: each published estimate is the controller's before the
    # observer's callback returns, and the controller does not take them from the topic too
    obs = ros.add(ObserverNode(context=ros.context))
    ctl = ros.add(ControllerNode(context=ros.context))
    hand_over_in_memory([obs, ctl])
    steps = []   # (measurement's stamp, estimate's stamp) at each step of eq. (6)
    on_tick = ctl._on_tick

    def recorded(t_ns):
        steps.append(tuple(ctl._stamps))
        on_tick(t_ns)

    ctl._on_tick = recorded
    assert ctl.sub_est is None
    assert 'joint_states_estimated' not in {s.topic_name.lstrip('/') for s in ctl.subscriptions}
    cmds = ros.collect(Float64MultiArray, 'effort_controller/commands')
    pub_js = ros.publisher(JointState, 'joint_states')
    clock = ros.tester.get_clock()
    assert ros.spin_until(lambda: obs.sub_js.get_publisher_count() >= 1
                          and ctl.sub_js.get_publisher_count() >= 1, 5.0)
    for _ in range(5):
        stamp = clock.now().to_msg()
        pub_js.publish(joint_state(['shoulder', 'elbow'], stamp, [0.0, 0.0]))
        assert ros.spin_until(lambda: ctl._stamps[1] == stamp_to_seconds(stamp), 5.0)
    assert ros.spin_until(lambda: len(cmds) >= 1, 5.0)
    # an estimate handed over before this node has its sample (the observer's callback ran
    # first) waits for that sample's joint_states
    ahead = clock.now()
    before = len(steps)
    ctl._on_estimate_bytes(encode_joint_state(ahead.nanoseconds, ['shoulder', 'elbow'],
                                              [0.0, 0.0], [0.0, 0.0]))
    assert len(steps) == before
    pub_js.publish(joint_state(['shoulder', 'elbow'], ahead.to_msg(), [0.0, 0.0]))
    assert ros.spin_until(lambda: ctl._stamps[1] == stamp_to_seconds(ahead.to_msg()), 5.0)
    # every step on a handed-over estimate takes the measurement of that estimate's sample
    stepped = [s for s in steps if s[1] is not None]
    assert len(stepped) >= 6 and all(q == v for q, v in stepped), stepped
    # a cleanup and configure keep the handoff: no subscription comes back
    ctl.trigger_deactivate()
    ctl.trigger_cleanup()
    ctl.trigger_configure()
    assert ctl.sub_est is None and ctl.estimates_in_memory
    assert 'joint_states_estimated' not in {s.topic_name.lstrip('/') for s in ctl.subscriptions}


@pytest.mark.live
# -- executables -------------------------------------------------------------------------------
@pytest.mark.parametrize('exe', ['sim_arm_node', 'observer_node', 'controller_node'])
def test_executable_help_and_bad_input(exe):
    module = f'manip_observer.ros.{exe}'
    res = subprocess.run([sys.executable, '-m', module, '--help'], capture_output=True,
                         text=True, timeout=30, cwd=ROOT)
    assert res.returncode == 0 and 'urdf_path' in res.stdout and 'joints' in res.stdout
    res = subprocess.run([sys.executable, '-m', module, '--ros-args', '-p',
                          'urdf_path:=/no/such.urdf'], capture_output=True, text=True,
                         timeout=30, cwd=ROOT)
    assert res.returncode == 2, res.stderr
    assert res.stderr.strip().splitlines() == [f'{exe}: /no/such.urdf: URDF file not found']


# -- the three together ------------------------------------------------------------------------
def test_three_nodes_track_the_trajectory(ros):
    yaml = str(ROOT / 'config' / 'manip_observer.yaml')
    # in lockstep (the arm owns the clock): the same run however loaded the machine, so that
    # tracking and estimation are measured, not the machine's stalls (test_faults has those)
    from_file = ['--ros-args', '--params-file', yaml, '-p', 'use_sim_time:=true']
    sim = ros.add(SimArmNode(context=ros.context, cli_args=from_file + [
        '-p', 'sim_arm:lockstep:=true']))
    obs = ros.add(ObserverNode(context=ros.context, cli_args=from_file + [
        '-p', 'observer:lockstep:=true']))
    ctl = ros.add(ControllerNode(context=ros.context, cli_args=from_file + [
        '-p', 'move_start:=0.3', '-p', 'move_duration:=3.0', '-p', 'controller:lockstep:=true']))
    true = ros.collect(JointState, 'joint_states_true')
    est = ros.collect(JointState, 'joint_states_estimated')
    desired = ros.collect(JointState, 'desired_joint_states')
    assert ros.spin_until(lambda: ctl.trajectory is not None, 10.0)
    first = ctl.trajectory  # a stall of the loaded machine may make the watchdog re-plan
    # to the end of the plan in force (a re-plan ends later)
    # wall-time bounds: a lockstep run goes at the speed the machine allows
    assert ros.spin_until(lambda: true and stamp_to_seconds(true[-1].header.stamp)
                          > ctl.trajectory.t_end + 0.2, 60.0)
    end = ctl.trajectory.t_end + 0.2
    assert ros.spin_until(lambda: len(est) >= len(true) - 2, 1.0)
    by_stamp = {stamp_to_ns(m.header.stamp): m for m in true}
    t0 = first.t0
    pairs = [(by_stamp[stamp_to_ns(e.header.stamp)], e) for e in est
             if stamp_to_ns(e.header.stamp) in by_stamp
             and t0 <= stamp_to_seconds(e.header.stamp) <= end]
    # the final position once the arm is at rest: a stall late in the move (e.g. 0.13 s, the
    # observer restarted) leaves it still settling 0.2 s after the plan's end
    settled = ros.spin_until(lambda: np.all(np.abs(true[-1].velocity) < 0.02), 30.0)
    final_deg = np.degrees(np.abs(np.array(true[-1].position) - [1.0, 1.5]))
    assert len(pairs) > 0.9 * 150 * 3.2
    t = np.array([stamp_to_seconds(m.header.stamp) for m, _ in pairs])
    q = np.array([m.position for m, _ in pairs])
    v = np.array([m.velocity for m, _ in pairs])
    v_hat = np.array([e.velocity for _, e in pairs])
    # q_d as the controller sent it (the first plan, or its re-plan after a stall)
    t_des = np.array([stamp_to_seconds(d.header.stamp) for d in desired])
    q_des = np.array([d.position for d in desired])
    q_d = np.stack([np.interp(t, t_des, q_des[:, j]) for j in range(2)], axis=1)
    est_rms = np.sqrt(np.mean((v_hat - v) ** 2, axis=0))
    pos_rms_deg = np.degrees(np.sqrt(np.mean((q - q_d) ** 2, axis=0)))
    pos_max_deg = np.degrees(np.max(np.abs(q - q_d), axis=0))
    stats = sim.timing_stats()
    ctl_period = np.diff([stamp_to_seconds(d.header.stamp) for d in desired])
    print(f'controller period mean {np.mean(ctl_period) * 1e3:.3f} ms, max '
          f'{np.max(ctl_period) * 1e3:.3f} ms')
    print(f'3 nodes: est_err_rms {est_rms} rad/s, pos_err_rms {pos_rms_deg} deg, max '
          f'{pos_max_deg} deg, final {final_deg} deg; peak speed {np.max(np.abs(v), axis=0)}; '
          f'timing {stats}; rejected {obs.pipeline.rejected} {ctl.rejected} {sim.rejected}; '
          f'watchdog {ctl.supervisor.log}')
    assert not obs.pipeline.rejected and not ctl.rejected and not sim.rejected
    # in lockstep the run is the same on any machine, one noise realisation of the loop that
    # the offline experiment runs on the same settings: each figure within that experiment's
    # mean + 3 standard deviations over 10 noise seeds (est_err_rms 0.029 / 0.044 rad/s,
    # pos_err_rms 0.089 / 0.107 deg, max error 0.155 / 0.207 deg; std 0.001 / 0.001,
    # 0.015 / 0.011, 0.028 / 0.026. Live: 0.028 / 0.044, 0.117 / 0.102, 0.212 / 0.204)
    mean, std = offline_reference(yaml, move_start=0.3, move_duration=3.0, window=end - t0)
    live = {'est_err_rms': est_rms, 'pos_err_rms_deg': pos_rms_deg,
            'pos_err_max_deg': pos_max_deg}
    for key, value in live.items():
        assert np.all(value <= mean[key] + 3.0 * std[key]), (key, value, mean[key], std[key])
    assert settled and np.all(final_deg < 0.5), (settled, final_deg)


def offline_reference(params: str, move_start: float, move_duration: float, window: float,
                      seeds: int = 10):
    """
    Return the offline closed loop's figures over ``window`` s from the plan's start.

    :param params: the parameter file
    :param move_start: s after the first estimate
    :param move_duration: s
    :param window: s of the run judged, from the plan's start
    :param seeds: noise seeds (0, 1, ...)
    :returns: (mean, std) over the seeds: dicts of per-joint arrays, as the test computes them
    """
    from dataclasses import replace

    from manip_observer.offline.closed_loop import Setup, simulate
    setup = replace(Setup.from_params(params), move_start=move_start,
                    move_duration=move_duration, duration=move_start + window + 0.1)
    figures = []
    for seed in range(seeds):
        run = simulate(setup, 'observer', seed)
        t0 = run.t_sample[0] + move_start
        at_samples = (run.t_sample >= t0) & (run.t_sample <= t0 + window)
        at_ticks = (run.t_ctrl >= t0) & (run.t_ctrl <= t0 + window)
        err = np.degrees(run.q_true[at_ticks] - run.q_des[at_ticks])
        figures.append({
            'est_err_rms': np.sqrt(np.mean(
                (run.v_est[at_samples] - run.v_true_s[at_samples]) ** 2, axis=0)),
            'pos_err_rms_deg': np.sqrt(np.mean(err ** 2, axis=0)),
            'pos_err_max_deg': np.max(np.abs(err), axis=0)})
    return ({k: np.mean([f[k] for f in figures], axis=0) for k in figures[0]},
            {k: np.std([f[k] for f in figures], axis=0) for k in figures[0]})


def test_stamp_conversions_round_trip():
    for ns in (0, 1, 999_999_999, 1_797_278_975_858_397_264):
        assert stamp_to_ns(ns_to_stamp(ns)) == ns
