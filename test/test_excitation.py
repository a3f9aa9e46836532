"""The excitation trajectory: from rest, periodic, inside the limits; in the controller node."""

from manip_observer.config.tables import ParamError
from manip_observer.core.trajectory import (excitation, ExcitationError, ExcitationSettings,
                                            ExcitationTrajectory, random_coefficients)
from manip_observer.offline.closed_loop import Setup, simulate
from manip_observer.ros.controller_node import ControllerNode
from manip_observer.ros.messages import joint_state
import numpy as np
import pytest
from ros_helpers import params
from sensor_msgs.msg import JointState


def _dense(traj, arm):
    # ten times the construction's sampling (500 per period of the highest harmonic), over the
    # blend and one period and a half more: what the limits are checked against here
    t = traj.t0 + np.linspace(0.0, traj.blend + 1.5 * traj.period,
                              int(500 * traj.harmonics * traj.base_frequency
                                  * (traj.blend + 1.5 * traj.period)) + 1)
    q, v, a = traj.sample_many(t)
    tau = np.array([arm.inverse_dynamics(*x) for x in zip(q, v, a)])
    return q, v, tau


def test_starts_at_rest_at_the_start_position_and_is_periodic_after_the_blend(arm):
    q0 = np.array([0.3, -0.4])
    traj = excitation(arm, q0, 2.0)
    for t in (0.0, 1.0, 2.0):                 # held before t0, at rest at t0
        q, v, a = traj.sample(t)
        np.testing.assert_array_equal(q, q0)
        np.testing.assert_array_equal(v, 0.0)
        np.testing.assert_array_equal(a, 0.0)
    q, v, a = traj.sample(2.0 + 1e-3)         # leaves smoothly: v ~ t^2, a ~ t
    assert np.all(np.abs(v) < 1e-4) and np.all(np.abs(a) < 0.1)
    t = 2.0 + traj.blend + np.array([0.3, 1.7])
    for x, y in zip(traj.sample_many(t), traj.sample_many(t + traj.period)):
        np.testing.assert_allclose(x, y, atol=1e-9)
    q, v, _ = traj.sample_many(t)
    assert np.all(np.abs(q - q0) > 0.0) and np.all(np.abs(v) > 0.0)   # every joint moves


def test_unit_coefficients_peak_at_one_radian(arm):
    coef = random_coefficients(2, 4, seed=7)
    unit = ExcitationTrajectory(np.zeros(2), 0.0, 1.0, coef, 1.0)
    e = unit.series(np.linspace(0.0, 1.0, 20001))[0]
    np.testing.assert_allclose(np.max(np.abs(e), axis=0), 1.0, rtol=1e-3)
    assert not np.allclose(coef, random_coefficients(2, 4, seed=8))


@pytest.mark.parametrize('settings, binding', [
    (ExcitationSettings(), None),                                           # fits as asked
    (ExcitationSettings(amplitude=[1.5], base_frequency=0.5), 'effort'),    # scaled down
    (ExcitationSettings(amplitude=[4.0], base_frequency=0.05, harmonics=2), 'position'),
])
def test_limits_hold_over_the_whole_period(arm, settings, binding):
    q0 = np.array([0.2, 0.3])
    traj = excitation(arm, q0, 0.0, settings)
    q, v, tau = _dense(traj, arm)
    share = settings.limit_share
    # the construction samples at a tenth of this rate: a peak between its samples is at most
    # 1 - cos(pi / 50) = 0.2 % higher, hence the 1.005
    low = arm.lower_limit + settings.position_margin
    high = arm.upper_limit - settings.position_margin
    assert np.all(q >= low - 5e-3 * (high - low)) and np.all(q <= high + 5e-3 * (high - low))
    assert np.all(np.abs(v) <= 1.005 * share * arm.velocity_limit)
    ratio = np.max(np.abs(tau) / arm.effort_limit, axis=0)
    assert np.all(ratio <= 1.005 * share)
    if binding is None:
        assert traj.scale == 1.0
        np.testing.assert_allclose(np.max(np.abs(q - q0), axis=0), 0.5, rtol=2e-2)
    else:
        assert traj.scale < 1.0
        # scaled no more than needed: the binding limit is reached (within the bisection)
        if binding == 'effort':
            assert np.max(ratio) > 0.99 * share
        else:
            reach = np.maximum((q.max(axis=0) - q0) / (high - q0), (q0 - q.min(axis=0))
                               / (q0 - low))
            assert np.max(reach) > 0.99


def test_refuses_with_one_line_when_no_excitation_fits(arm):
    with pytest.raises(ExcitationError, match='inside its limits') as info:
        excitation(arm, np.array([3.1, 0.0]), 0.0)           # beyond the limit minus margin
    assert '\n' not in str(info.value)
    # holding the stretched-out arm takes g1 + g2 = 45.7 N m on the shoulder: > 1 % of 186
    with pytest.raises(ExcitationError, match='holding joint shoulder'):
        excitation(arm, np.zeros(2), 0.0, ExcitationSettings(limit_share=0.01))
    with pytest.raises(ExcitationError, match='amplitude'):
        excitation(arm, np.zeros(2), 0.0, ExcitationSettings(amplitude=[0.1, 0.2, 0.3]))


def test_run_experiment_tracks_the_excitation(arm):
    setup = Setup.from_params()
    setup.trajectory, setup.duration = 'excitation', 5.0
    run = simulate(setup, 'observer', 0)
    qd = run.q_des
    assert np.all(np.ptp(qd[len(qd) // 2:], axis=0) > 0.1)      # both joints excited
    assert np.all(np.array(run.metrics()['pos_err_rms_deg']) < 1.0)
    setup.trajectory = 'spline'
    with pytest.raises(ValueError, match='trajectory'):
        simulate(setup, 'observer', 0)


def test_controller_node_runs_the_excitation_from_the_measured_position(ros):
    with pytest.raises(ParamError, match='trajectory'):
        ControllerNode(context=ros.context, parameter_overrides=params(trajectory='spline'))
    with pytest.raises(ParamError, match='need 4 finite values'):
        ControllerNode(context=ros.context, parameter_overrides=params(
            trajectory='excitation', excitation_harmonics=1, excitation_coefficients=[0.1]))
    given = ros.add(ControllerNode(context=ros.context, parameter_overrides=params(
        trajectory='excitation', excitation_harmonics=1,
        excitation_coefficients=[0.1, 0.0, -0.2, 0.05])))
    traj = given._excitation(np.zeros(2), 0.0)
    np.testing.assert_array_equal(traj.coefficients, [[0.1, 0.0], [-0.2, 0.05]])
    assert traj.scale == 1.0        # small and slow: fits as given
    # gone before the next one starts: two controllers on one arm hold it (test_faults)
    ros.remove(given)
    node = ros.add(ControllerNode(context=ros.context, parameter_overrides=params(
        trajectory='excitation', move_start=0.0, input_timeout=10.0, max_loop_delay=0.0,
        excitation_amplitude=[0.3], excitation_seed=4)))
    desired = ros.collect(JointState, 'desired_joint_states')
    q = np.array([0.2, -0.3])
    stamp = ros.tester.get_clock().now().to_msg()
    names = ['shoulder', 'elbow']
    ros.publisher(JointState, 'joint_states').publish(joint_state(names, stamp, q))
    assert ros.spin_until(lambda: node.q is not None, 5.0)
    ros.publisher(JointState, 'joint_states_estimated').publish(
        joint_state(['shoulder', 'elbow'], stamp, q, [0.0, 0.0]))
    assert ros.spin_until(lambda: len(desired) >= 20, 5.0)
    traj = node.trajectory
    assert isinstance(traj, ExcitationTrajectory)
    np.testing.assert_array_equal(traj.q_start, q)
    expected = excitation(node.arm, q, traj.t0, ExcitationSettings(amplitude=[0.3], seed=4))
    np.testing.assert_array_equal(traj.coefficients, expected.coefficients)
    assert traj.scale == expected.scale
    np.testing.assert_allclose(desired[0].position, q, atol=1e-6)   # from rest at q
