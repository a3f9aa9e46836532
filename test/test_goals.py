"""Goals at run time: joint trajectories through points, their checks, the supervised switch."""

from manip_observer.core.controller import ComputedTorqueController
from manip_observer.core.goals import (check_goal, CHECK_SAMPLES, GoalError, Limits,
                                       parse_goal, PathEffort, plan, spline_knots)
from manip_observer.core.plant import Plant
from manip_observer.runtime.supervisor import Supervisor
import numpy as np
import pytest
from scipy.interpolate import CubicSpline

NAMES = ['shoulder', 'elbow']
REST = (np.array([1.0, 1.5]), np.zeros(2), np.zeros(2))
A_MAX = np.array([5.0, 5.0])   # rad/s^2


def points(*rows):
    """Return points of positions only: (positions, time) pairs."""
    return [(list(q), [], [], t) for q, t in rows]


def path(traj, t0, t1, count=4001):
    ts = np.linspace(t0, t1, count)
    return ts, np.array([np.concatenate(traj.sample(t)) for t in ts])


def test_parse_goal_orders_joints_by_name_and_refuses_whole_with_one_line(arm):
    goal = parse_goal(NAMES, ['elbow', 'shoulder'], points(([0.9, 0.6], 2.0), ([0.5, 0.2], 4.0)))
    np.testing.assert_array_equal(goal.positions, [[0.6, 0.9], [0.2, 0.5]])
    assert goal.velocities is None and goal.duration == 4.0
    bad = {
        'unknown joint': (['shoulder', 'wrist'], points(([1.0, 1.0], 1.0))),
        'given twice': (['shoulder', 'shoulder'], points(([1.0, 1.0], 1.0))),
        'non-finite': (NAMES, points(([1.0, float('nan')], 1.0))),
        'does not increase': (NAMES, points(([1.0, 1.0], 1.0), ([1.0, 1.0], 1.0))),
        '3 positions for 2 joints': (NAMES, points(([1.0, 1.0, 1.0], 1.0))),
        'missing': (['shoulder'], points(([1.0], 1.0))),
        'some points only': (NAMES, [([1.0, 1.0], [0.0, 0.0], [], 1.0),
                                     ([1.0, 1.0], [], [], 2.0)]),
        '1 velocities': (NAMES, [([1.0, 1.0], [0.0], [], 1.0)]),
    }
    for words, (names, pts) in bad.items():
        with pytest.raises(GoalError, match=words) as info:
            parse_goal(NAMES, names, pts)
        assert '\n' not in str(info.value)
    partial = parse_goal(NAMES, ['elbow'], points(([0.3], 1.0)), allow_partial=True)
    np.testing.assert_array_equal(partial.joints, [1])


def test_spline_through_points_is_c2_from_a_moving_start_and_ends_at_rest():
    state = (np.array([1.0, 1.5]), np.array([0.2, -0.1]), np.array([0.5, 0.3]))
    goal = parse_goal(NAMES, NAMES, points(([0.6, 0.9], 2.0), ([0.2, 0.5], 4.0),
                                           ([0.4, 0.4], 5.0)))
    traj = plan(goal, 10.0, state, A_MAX)
    for t, q in ((12.0, [0.6, 0.9]), (14.0, [0.2, 0.5]), (15.0, [0.4, 0.4])):
        np.testing.assert_allclose(traj.sample(t)[0], q, atol=1e-12)
    for got, want in zip(traj.sample(10.0), state):   # starts at the desired state: no step
        np.testing.assert_allclose(got, want, atol=1e-12)
    ts, s = path(traj, 10.0, 15.01)
    jumps = np.max(np.abs(np.diff(s, axis=0)), axis=0)
    # position, velocity and acceleration continuous (steps of the 1.25 ms grid only)
    assert np.all(jumps[:2] < 2e-3) and np.all(jumps[2:4] < 5e-3) and np.all(jumps[4:] < 2e-2)
    np.testing.assert_allclose(traj.sample(15.0)[1], 0.0, atol=1e-12)
    # the knots' velocities are the clamped cubic spline's (scipy's, for a check)
    knots = np.array([0.0, 2.0, 4.0, 5.0])
    q = np.array([[1.0, 1.5], [0.6, 0.9], [0.2, 0.5], [0.4, 0.4]])
    v, a = spline_knots(knots, q, state[1], np.zeros(2))
    ref = CubicSpline(knots, q, bc_type=((1, state[1]), (1, np.zeros(2))))
    np.testing.assert_allclose(v, ref(knots, 1), atol=1e-12)
    np.testing.assert_allclose(a[1:-1], ref(knots[1:-1], 2), atol=1e-12)


def test_given_velocities_are_used_and_a_moving_last_point_is_followed_by_a_stop():
    goal = parse_goal(NAMES, NAMES, [([0.8, 1.2], [-0.2, -0.3], [], 1.0),
                                     ([0.6, 1.0], [-0.1, -0.1], [], 2.0)])
    traj = plan(goal, 0.0, REST, A_MAX)
    np.testing.assert_allclose(traj.sample(1.0)[1], [-0.2, -0.3], atol=1e-12)
    assert traj.t_end > 2.0
    q_end = traj.sample(traj.t_end)[0]
    np.testing.assert_allclose(traj.sample(traj.t_end - 1e-9)[1], 0.0, atol=1e-6)
    assert np.all(q_end < [0.6, 1.0])   # it goes on a little past the last point, then rests


def test_feasibility_is_sampled_between_points_and_names_the_fastest_duration(arm):
    limits = Limits.of(arm, 0.8)
    goal = parse_goal(NAMES, ['elbow', 'shoulder'], points(([0.9, 0.6], 2.0), ([0.5, 0.2], 4.0)))
    check_goal(arm, goal, 0.0, REST, limits, A_MAX)   # the goal of docs/nodes.md: feasible
    with pytest.raises(GoalError, match='fastest feasible duration is') as info:
        check_goal(arm, goal.stretched(0.1), 0.0, REST, limits, A_MAX)
    fastest = float(str(info.value).split('duration is ')[1].split(' s')[0])
    assert 0.4 < fastest < 4.0
    check_goal(arm, goal.stretched(1.001 * fastest / 4.0), 0.0, REST, limits, A_MAX)
    with pytest.raises(GoalError):
        check_goal(arm, goal.stretched(0.97 * fastest / 4.0), 0.0, REST, limits, A_MAX)
    # from rest, one evaluation gives the effort at every stretch (the search's shortcut)
    path = PathEffort(arm, plan(goal, 0.0, REST, A_MAX))
    slower = PathEffort(arm, plan(goal.stretched(1.7), 0.0, REST, A_MAX))
    np.testing.assert_allclose(slower.effort(), path.effort(1.7), atol=1e-9)
    # the samples of a long goal stay bounded (the check runs in the control callback)
    many = parse_goal(NAMES, NAMES, points(*(([1.0, 1.5 - 0.01 * i], 0.1 * i)
                                             for i in range(1, 61))))
    traj = plan(many, 0.0, REST, A_MAX)
    assert len(traj.check_times()) <= max(CHECK_SAMPLES, 8 * 61) + 1
    # both points inside the limits, the spline between them not: refused
    near = parse_goal(NAMES, NAMES, points(([3.0, 1.5], 1.0), ([3.0, 1.5], 1.5),
                                           ([1.0, 1.5], 3.0)))
    traj = plan(near, 0.0, REST, A_MAX)
    assert max(traj.sample(t)[0][0] for t in np.linspace(0.0, 3.0, 601)) > arm.upper_limit[0]
    with pytest.raises(GoalError, match='position limits'):
        check_goal(arm, near, 0.0, REST, limits, A_MAX)
    # the effort share: gravity counts (stretched out, the shoulder holds g(0) = 45.7 N m)
    flat = parse_goal(NAMES, NAMES, points(([0.0, 0.0], 3.0)))
    check_goal(arm, flat, 0.0, REST, limits, A_MAX)
    with pytest.raises(GoalError, match='effort'):
        check_goal(arm, flat, 0.0, REST, Limits.of(arm, 0.2), A_MAX)


def supervised(arm, until, events):
    """
    Run the plant under the supervised eq. (6) with exact measurements; ``events`` maps a
    time to a callable of the supervisor. Return the supervisor and (t, q, tau) rows.
    """
    plant = Plant(arm, np.zeros(2), physics_rate=1500.0)
    sup = Supervisor(arm, ComputedTorqueController(arm, [100.0, 120.0], [55.0, 18.0]),
                     np.array([1.0, 1.5]), 0.5, 2.0)
    tau = arm.gravity(plant.q)
    rows, pending = [], sorted(events.items())
    for k in range(int(until * 1500) + 1):
        t = k / 1500.0
        while pending and t >= pending[0][0]:
            pending.pop(0)[1](sup, t)
        if k % 10 == 0:
            sup.on_measurement(t, t, NAMES, plant.q.copy())
            sup.on_estimate(t, plant.v.copy())
        if k % 6 == 0:
            cmd = sup.tick(t)
            if cmd is not None:
                tau = cmd.tau
            rows.append((t, plant.q.copy(), tau.copy()))
        plant.step(tau)
    return sup, rows


def test_a_goal_replaces_the_move_from_the_desired_state_without_a_torque_step(arm):
    goal = parse_goal(NAMES, ['elbow', 'shoulder'], points(([0.9, 0.6], 2.0), ([0.5, 0.2], 4.0)))
    refused = []

    def bad(sup, t):
        with pytest.raises(GoalError) as info:
            sup.submit(t, parse_goal(NAMES, NAMES, points(([4.0, 0.0], 1.0))))
        refused.append(str(info.value))

    # mid-move (the start-up move runs 0.5 - 2.5 s): the goal takes over while moving
    sup, rows = supervised(arm, 8.0, {1.5: lambda s, t: s.submit(t, goal), 1.0: bad})
    t = np.array([r[0] for r in rows])
    q = np.array([r[1] for r in rows])
    tau = np.array([r[2] for r in rows])
    assert refused and 'position limits' in refused[0]
    np.testing.assert_allclose(sup.goal, [0.2, 0.5])
    at = lambda x: int(np.argmin(np.abs(t - x)))  # noqa: E731
    assert np.degrees(np.max(np.abs(q[at(3.5)] - [0.6, 0.9]))) < 2.0
    assert np.degrees(np.max(np.abs(q[at(7.5)] - [0.2, 0.5]))) < 0.5
    # no torque step where the goal started: the change per tick stays that of a smooth move
    steps = np.max(np.abs(np.diff(tau, axis=0)), axis=1)
    around = steps[(t[1:] > 1.4) & (t[1:] < 1.6)]
    assert np.max(around) < 3.0 * np.max(steps[(t[1:] > 1.0) & (t[1:] < 1.4)]) + 0.5


def test_a_stop_a_future_start_and_goals_refused_while_waiting(arm):
    sup = Supervisor(arm, ComputedTorqueController(arm, [100.0, 120.0], [55.0, 18.0]),
                     np.array([1.0, 1.5]), 0.0, 2.0)
    with pytest.raises(GoalError, match='waiting'):
        sup.submit(0.0, None)

    def tick(t):
        sup.on_measurement(t, t, NAMES, [0.0, 0.0])   # the arm still: the inputs fresh
        sup.on_estimate(t, np.zeros(2))
        sup.tick(t)

    tick(0.0)
    goal = parse_goal(NAMES, NAMES, points(([0.5, 0.5], 1.0)))
    assert sup.submit(1.0, goal, t_start=1.5) == 'starts in 0.500 s'
    first = sup.trajectory
    tick(1.4)
    assert sup.trajectory is first and sup.mode == 'tracking'
    tick(1.5)
    assert sup.trajectory is not first and sup.trajectory.t0 == 1.5
    before = sup.trajectory.sample(2.0)
    sup.submit(2.0, None)   # an empty goal: a smooth stop from the desired state
    for got, want in zip(sup.trajectory.sample(2.0), before):
        np.testing.assert_allclose(got, want, atol=1e-12)
    np.testing.assert_allclose(sup.trajectory.sample(10.0)[1], 0.0)
    np.testing.assert_allclose(sup.goal, sup.trajectory.q_goal)
    assert 'a move of' in sup.submit_position(3.0, np.array([0.1, 0.2]))
    np.testing.assert_allclose(sup.trajectory.sample(20.0)[0], [0.1, 0.2])


def test_a_partial_goal_moves_its_joints_and_the_others_continue(arm):
    start = plan(parse_goal(NAMES, NAMES, points(([0.5, 0.5], 2.0))), 0.0, REST, A_MAX)
    state = start.sample(0.5)
    partial = parse_goal(NAMES, ['elbow'], points(([0.2], 1.0)), allow_partial=True)
    traj = check_goal(arm, partial, 0.5, state, Limits.of(arm, 0.8), A_MAX, previous=start)
    for t in (0.5, 1.0, 1.5, 2.5):
        np.testing.assert_allclose(traj.sample(t)[0][0], start.sample(t)[0][0], atol=1e-12)
    np.testing.assert_allclose(traj.sample(1.5)[0][1], 0.2, atol=1e-12)
    np.testing.assert_allclose(traj.q_goal, [0.5, 0.2])
    assert traj.t_end == start.t_end


def test_the_watchdog_applies_to_a_goal_and_refuses_goals_while_it_holds(arm):
    sup = Supervisor(arm, ComputedTorqueController(arm, [100.0, 120.0], [55.0, 18.0]),
                     np.array([1.0, 1.5]), 0.0, 2.0)

    def tick(t, estimate=True):
        sup.on_measurement(t, t, NAMES, [0.0, 0.0])
        if estimate:
            sup.on_estimate(t, np.zeros(2))
        sup.tick(t)

    tick(0.0)
    sup.submit(0.1, parse_goal(NAMES, NAMES, points(([0.5, 0.4], 2.0), ([0.3, 0.6], 3.0))))
    goal = sup.trajectory
    tick(0.5)
    tick(0.6, estimate=False)   # the estimate 0.1 s old: stale, the arm held
    assert sup.mode == 'holding' and sup.trajectory is not goal
    with pytest.raises(GoalError, match='watchdog holds the arm'):
        sup.submit(0.6, parse_goal(NAMES, NAMES, points(([0.1, 0.1], 1.0))))
    with pytest.raises(GoalError, match='watchdog holds the arm'):
        sup.submit_position(0.6, np.array([0.1, 0.1]))
    tick(0.7)   # fresh again: re-planned to where the goal ends
    assert sup.mode == 'tracking'
    np.testing.assert_allclose(sup.trajectory.q_goal, [0.3, 0.6])
