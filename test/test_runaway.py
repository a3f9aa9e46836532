"""The runaway guard (manip_observer.runtime.supervisor): a loop running away is damped."""

from manip_observer.config.params import LIVE_KD, LIVE_KP
from manip_observer.core.controller import ComputedTorqueController
from manip_observer.core.plant import Plant
from manip_observer.estimators import make_estimator
from manip_observer.runtime.supervisor import RunawayGuard, Supervisor, WatchdogSettings
import numpy as np


def test_the_guard_trips_on_saturated_commands_within_the_window(arm):
    guard = RunawayGuard(arm.effort_limit, WatchdogSettings())
    limit = arm.effort_limit
    signs = [guard.update(k * 0.004, np.array([0.0, limit[1]]), np.zeros(2)) for k in range(10)]
    assert signs[:9] == [''] * 9 and 'commands at an effort limit' in signs[9]
    # spread over more than the window: no trip
    guard.clear()
    signs = [guard.update(k * 0.05, np.array([0.0, limit[1]]), np.zeros(2)) for k in range(20)]
    assert not any(signs)


def test_the_guard_trips_on_a_growing_feedback_envelope_not_on_a_steady_one(arm):
    s = WatchdogSettings()
    t = np.arange(0.0, 3.0, 0.004)
    grow = RunawayGuard(arm.effort_limit, s)
    tau = 9.5 * np.exp(2.0 * t) * np.sin(2 * np.pi * 5 * t)     # N m on the elbow
    signs = [grow.update(tk, np.array([0.0, x]), np.array([0.0, x])) for tk, x in zip(t, tau)]
    first = next(i for i, x in enumerate(signs) if x)
    assert 'feedback torque growing' in signs[first] and t[first] < 1.0
    steady = RunawayGuard(arm.effort_limit, s)
    tau = 30.0 * np.sin(2 * np.pi * 5 * t)   # large, but not growing: a move's transient
    assert not any(steady.update(tk, np.array([0.0, x]), np.array([0.0, x]))
                   for tk, x in zip(t, tau))


def _run(arm, settings, delay=0.02, seconds=6.0):
    """
    The paper's gains and filtered differentiation, the command reaching the plant ``delay`` s
    late: a loop that runs away (11 ms of delay in all go on the elbow; 28 at half the gains).
    Return the commands sent and the supervisor.
    """
    rate = 1500
    goal = np.array([1.0, 1.5])
    ctrl = ComputedTorqueController(arm, [100.0, 500.0], [55.0, 48.0])
    sup = Supervisor(arm, ctrl, goal, 0.0, 1.0, settings)
    est = make_estimator('filtered_diff', arm, [20.0, 30.0])
    plant = Plant(arm, goal + np.array([0.0, 0.01]), physics_rate=float(rate))
    hold = arm.gravity(plant.q)
    line = [hold] * int(round(delay * rate))
    cmd, sent = hold, []
    for k in range(int(seconds * rate)):
        t = k / rate
        if k % 10 == 0:
            q = plant.q.copy()
            sup.on_measurement(t, t, arm.joint_names, q)
            sup.on_estimate(t, est.update(t, q, cmd))
        if k % 6 == 0:
            c = sup.tick(t)
            if c is not None:
                cmd = c.tau
                sent.append(c.tau)
        line.append(cmd)
        plant.step(line.pop(0))
    return np.array(sent), sup


def test_a_loop_running_away_is_damped_and_comes_to_rest(arm):
    limit = arm.effort_limit
    sent, sup = _run(arm, WatchdogSettings(runaway_saturation=0))   # no guard
    assert np.sum(np.any(np.abs(sent) >= 0.99 * limit, axis=1)) > 50
    sent, sup = _run(arm, WatchdogSettings())
    assert any(to == 'damped' for _, _, to, _ in sup.log), sup.log
    assert np.sum(np.any(np.abs(sent) >= 0.99 * limit, axis=1)) < 10
    last = sent[-250:]                  # the last second: calm, no oscillation
    assert np.ptp(last[:, 1]) < 0.05 * limit[1], np.ptp(last[:, 1])


def test_the_trip_that_latches_the_fault_stops_the_commands(arm):
    sent, sup = _run(arm, WatchdogSettings(runaway_trips=1))
    assert sup.mode == 'fault' and 'runaway' in sup.reason
    assert sup.tick(10.0) is None


def test_a_legitimate_move_and_its_re_plans_never_trip_the_guard(arm):
    # the live gains on the observer: the move, the estimate lost for 0.2 s at its fastest
    # (hold: a stop), then back (a re-plan to the goal), and lost again at the end
    rate = 1500
    goal = np.array([1.0, 1.5])
    sup = Supervisor(arm, ComputedTorqueController(arm, LIVE_KP, LIVE_KD), goal, 0.2, 3.0,
                     WatchdogSettings())
    est = make_estimator('observer', arm, [20.0, 30.0])
    plant = Plant(arm, np.zeros(2), physics_rate=float(rate))
    cmd, sent, modes = arm.gravity(plant.q), [], set()
    for k in range(int(9.0 * rate)):
        t = k / rate
        if k % 10 == 0:
            q = plant.q.copy()
            sup.on_measurement(t, t, arm.joint_names, q)
            v = est.update(t, q, cmd)
            if not (1.7 <= t < 1.9 or 5.0 <= t < 5.3):   # the estimate lost twice
                sup.on_estimate(t, v)
        if k % 6 == 0:
            c = sup.tick(t)
            modes.add(sup.mode)
            if c is not None:
                cmd = c.tau
                sent.append(c.tau)
        plant.step(cmd)
    assert 'holding' in modes                      # the loss was seen, a stop and a re-plan
    assert sup.trips == 0 and 'damped' not in modes, sup.log
    assert np.degrees(np.max(np.abs(plant.q - goal))) < 0.5 and sup.mode == 'tracking'
    assert not np.any(np.abs(np.array(sent)) >= 0.99 * arm.effort_limit)
