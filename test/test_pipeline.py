"""The held effort, joint-state validation and the shared estimation pipeline."""

from manip_observer.core.effort import HeldEffort
from manip_observer.core.validation import JointStateValidator
from manip_observer.estimators import ReducedOrderObserver
from manip_observer.runtime.pipeline import EstimationPipeline
import numpy as np
import pytest

NAMES = ['shoulder', 'elbow']


def test_held_effort_time_weighted_mean():
    e = HeldEffort(2)
    assert e.mean(0.0, 1.0) is None
    e.add(0.0, [1.0, 0.0])
    e.add(0.5, [3.0, 2.0])
    np.testing.assert_allclose(e.mean(0.0, 1.0), [2.0, 1.0])
    np.testing.assert_allclose(e.mean(0.25, 0.75), [2.0, 1.0])
    np.testing.assert_allclose(e.mean(0.6, 0.9), [3.0, 2.0])     # inside the last hold
    np.testing.assert_allclose(e.mean(2.0, 3.0), [3.0, 2.0])     # held after the last one


def test_held_effort_before_first_command_and_out_of_order():
    e = HeldEffort(1)
    e.add(0.4, [10.0])
    np.testing.assert_allclose(e.mean(0.0, 1.0, before=[0.0]), [6.0])
    e2 = HeldEffort(1)
    e2.add(0.5, [3.0])
    e2.add(0.0, [1.0])                       # arrives late, placed in time order
    np.testing.assert_allclose(e2.mean(0.0, 1.0), [2.0])
    e2.add(0.5, [5.0])                       # same time replaces
    np.testing.assert_allclose(e2.mean(0.0, 1.0), [3.0])


def test_held_effort_drops_superseded_commands():
    e = HeldEffort(1)
    for k in range(100):
        e.add(k * 0.01, [float(k)])
    e.mean(0.5, 0.51)
    assert len(e) <= 52


@pytest.mark.parametrize('names, positions, reason', [
    ([], [], 'empty'),
    (NAMES, [0.1], 'length_mismatch'),
    (['shoulder', 'shoulder'], [0.1, 0.2], 'duplicate_joint'),
    (['shoulder', 'wrist'], [0.1, 0.2], 'missing_joint'),
    (NAMES, [0.1, float('nan')], 'non_finite'),
    (NAMES, [float('inf'), 0.0], 'non_finite'),
])
def test_validator_rejects_by_reason(names, positions, reason):
    v = JointStateValidator(NAMES)
    verdict = v.check(1.0, names, positions)
    assert not verdict.ok and verdict.reason == reason
    assert v.rejected == {reason: 1} and v.accepted == 0


def test_validator_matches_by_name_and_ignores_extra_joints():
    v = JointStateValidator(NAMES)
    verdict = v.check(1.0, ['gripper', 'elbow', 'shoulder'], [9.0, 0.2, 0.1])
    assert verdict.ok
    np.testing.assert_array_equal(verdict.q, [0.1, 0.2])


def test_validator_stamps():
    v = JointStateValidator(NAMES, max_gap=0.05)
    assert v.check(1.0, NAMES, [0, 0]).ok
    assert v.check(1.0, NAMES, [0, 0]).reason == 'duplicate_stamp'
    assert v.check(0.99, NAMES, [0, 0]).reason == 'backward_stamp'
    assert v.check(float('nan'), NAMES, [0, 0]).reason == 'non_finite_stamp'
    ok = v.check(1.01, NAMES, [0, 0])
    assert ok.ok and ok.restart == ''
    gap = v.check(1.2, NAMES, [0, 0])
    assert gap.ok and gap.restart == 'gap'
    jump = v.check(0.5, NAMES, [0, 0])
    assert jump.ok and jump.restart == 'backward_jump'
    assert v.restarts == {'gap': 1, 'backward_jump': 1}
    assert v.rejected == {'duplicate_stamp': 1, 'backward_stamp': 1, 'non_finite_stamp': 1}


def test_pipeline_feeds_the_time_weighted_effort(arm):
    pipe = EstimationPipeline(arm, 'observer', [20.0, 30.0])
    ref = ReducedOrderObserver(arm, [20.0, 30.0])
    q0, q1, q2 = np.array([0.1, 0.2]), np.array([0.101, 0.199]), np.array([0.103, 0.197])
    d = 1.0 / 150.0
    pipe.add_joint_state(0.0, NAMES, q0)
    ref.update(0.0, q0)
    # no command yet: the estimator takes the arm as held, g(q)
    np.testing.assert_array_equal(pipe.add_joint_state(d, NAMES, q1).v, ref.update(d, q1))
    # two commands over the next interval, one from its start, one from its middle
    pipe.add_effort(d, [40.0, 5.0])
    pipe.add_effort(1.5 * d, [44.0, 3.0])
    got = pipe.add_joint_state(2 * d, NAMES, q2).v
    np.testing.assert_allclose(got, ref.update(2 * d, q2, np.array([42.0, 4.0])), atol=1e-12)


def test_pipeline_first_command_mid_interval_uses_gravity_before(arm):
    pipe = EstimationPipeline(arm, 'observer')
    ref = ReducedOrderObserver(arm)
    q0, q1 = np.array([0.1, 0.2]), np.array([0.101, 0.199])
    d = 0.01
    pipe.add_joint_state(0.0, NAMES, q0)
    ref.update(0.0, q0)
    pipe.add_effort(0.25 * d, [40.0, 5.0])
    tau = 0.25 * arm.gravity(q0) + 0.75 * np.array([40.0, 5.0])
    np.testing.assert_allclose(pipe.add_joint_state(d, NAMES, q1).v, ref.update(d, q1, tau),
                               atol=1e-12)


def test_pipeline_rejects_bad_effort_and_samples(arm):
    pipe = EstimationPipeline(arm, 'observer')
    assert not pipe.add_effort(0.0, [1.0])
    assert not pipe.add_effort(0.0, [1.0, float('nan')])
    assert pipe.add_effort(0.0, [1.0, 2.0])
    assert pipe.add_joint_state(0.0, NAMES, [0.0, float('nan')]) is None
    assert 'non_finite' in pipe.last_rejection
    assert pipe.rejected == {'effort_length': 1, 'effort_non_finite': 1, 'non_finite': 1}


def test_pipeline_restarts_after_a_gap(arm):
    pipe = EstimationPipeline(arm, 'filtered_diff', max_gap=0.05)
    pipe.add_joint_state(0.0, NAMES, [0.0, 0.0])
    assert np.any(pipe.add_joint_state(0.01, NAMES, [0.01, 0.0]).v != 0)
    est = pipe.add_joint_state(1.0, NAMES, [0.5, 0.0])
    assert est.restart == 'gap'
    np.testing.assert_array_equal(est.v, [0.0, 0.0])


def test_pipeline_never_returns_a_non_finite_estimate(arm):
    free = arm.fork()
    free.effort_limit[:] = 0.0                    # no effort limit: nothing is clamped
    pipe = EstimationPipeline(free, 'observer')
    pipe.add_joint_state(0.0, NAMES, [0.0, 0.0])
    pipe.add_effort(0.0, [1e308, 1e308])         # finite, but overflows the model
    outs = [pipe.add_joint_state(0.01 * k, NAMES, [0.0, 0.0]) for k in range(1, 4)]
    # never a NaN, never beyond the URDF velocity limit: restarted from the measurements
    for est in outs:
        assert est is not None and np.all(np.isfinite(est.v))
        assert np.all(np.abs(est.v) <= free.velocity_limit)
    assert pipe.events['restart_overspeed'] + pipe.events['restart_non_finite_estimate'] >= 2
    np.testing.assert_allclose(outs[-1].v, 0.0, atol=1e-12)   # the arm is still: slope 0
    assert pipe.rejected == {}


def test_an_effort_just_past_the_limit_is_clamped_and_an_absurd_one_refused(arm):
    pipe = EstimationPipeline(arm, 'observer')
    ref = EstimationPipeline(arm, 'observer')
    pipe.add_joint_state(0.0, NAMES, [0.0, 0.0])
    ref.add_joint_state(0.0, NAMES, [0.0, 0.0])
    assert pipe.add_effort(0.0, [186.4 * 1.005, -89.4 * 1.005])   # within 1 %: clamped
    ref.add_effort(0.0, [186.4, -89.4])
    assert pipe.events['effort_clamped'] == 1
    # 1e6 N m, or 2 % past the limit: refused, the previous command holds (as on the arm)
    assert not pipe.add_effort(0.5 / 150.0, [1e6, -1e6])
    assert not pipe.add_effort(0.5 / 150.0, [0.0, 89.4 * 1.02])
    assert pipe.rejected['effort_beyond_limit'] == 2
    for k in range(1, 4):
        a = pipe.add_joint_state(k / 150.0, NAMES, [0.0, 0.0])
        b = ref.add_joint_state(k / 150.0, NAMES, [0.0, 0.0])
        np.testing.assert_array_equal(a.v, b.v)   # exactly as if the limit had been sent


def test_overspeed_restarts_from_a_least_squares_slope(arm):
    from manip_observer.runtime.pipeline import Guards
    pipe = EstimationPipeline(arm, 'observer', guards=Guards(max_velocity=[0.5]))
    rng = np.random.default_rng(1)
    sigma = np.radians(0.0818)
    speed = np.array([0.3, -0.2])                # rad/s, the arm's true motion
    outs = []
    for k in range(40):
        t = k / 150.0
        if k == 10:
            pipe.add_effort(t, [186.4, 89.4])    # a wrong effort drives the estimate away
        q = speed * t + sigma * rng.standard_normal(2)
        outs.append(pipe.add_joint_state(t, NAMES, q))
    restarts = [e for e in outs if e.restart == 'overspeed']
    assert restarts, 'the estimate beyond max_velocity must restart the estimator'
    first = restarts[0]
    # the restart velocity is the slope over the last samples, not a two-point difference:
    # within 0.1 rad/s of the true speed (a two-point difference has 0.3 rad/s of noise)
    np.testing.assert_allclose(first.v, speed, atol=0.1)
    assert all(np.all(np.abs(e.v) <= 0.5) for e in outs)


def test_outlier_gate_rejects_a_glitch_and_reacquires_a_real_jump(arm):
    pipe = EstimationPipeline(arm, 'filtered_diff')
    for k in range(10):
        assert pipe.add_joint_state(k / 150.0, NAMES, [0.1, 0.2]) is not None
    # one 0.3 rad glitch: rejected, the next good sample accepted
    assert pipe.add_joint_state(10 / 150.0, NAMES, [0.4, 0.2]) is None
    assert pipe.rejected['outlier'] == 1
    assert pipe.add_joint_state(11 / 150.0, NAMES, [0.1, 0.2]) is not None
    # a real jump (e.g. the sensor re-zeroed): rejected until 5 consistent samples, then taken
    outs = [pipe.add_joint_state((12 + k) / 150.0, NAMES, [0.6, 0.2]) for k in range(6)]
    assert outs[:4] == [None] * 4
    assert outs[4] is not None and outs[4].restart == 'reacquired'
    np.testing.assert_allclose(outs[4].v, 0.0, atol=1e-9)   # the consistent samples are still
    assert pipe.events['reacquired'] == 1 and pipe.rejected['outlier'] == 5
    # a 1e10 rad sample is outside the limits
    assert pipe.add_joint_state(20 / 150.0, NAMES, [1e10, 0.2]) is None
    assert pipe.rejected['out_of_limits'] == 1


def test_stale_effort_falls_back_to_the_kinematic_estimate(arm):
    pipe = EstimationPipeline(arm, 'observer')
    kin = EstimationPipeline(arm, 'filtered_diff')
    g0 = arm.gravity(np.zeros(2))
    pipe.add_effort(0.0, g0)
    flags = []
    for k in range(60):
        t = k / 150.0
        q = [0.2 * t, 0.0]
        est = pipe.add_joint_state(t, NAMES, q)
        ref = kin.add_joint_state(t, NAMES, q)
        flags.append(est.flag)
        if t > 0.1 + 1.0 / 150.0:                # the only effort is older than 0.1 s
            assert est.flag == 'stale_effort'
            np.testing.assert_array_equal(est.v, ref.v)
    assert flags[0] == '' and pipe.events['effort_stale'] == 1
    pipe.add_effort(60 / 150.0, g0)               # fresh again: the model-based estimate
    est = pipe.add_joint_state(60 / 150.0, NAMES, [0.2 * 60 / 150.0, 0.0])
    assert est.flag == '' and pipe.events['effort_resumed'] == 1


def test_stamp_checks_need_the_receipt_time(arm):
    pipe = EstimationPipeline(arm, 'filtered_diff')
    assert pipe.add_joint_state(0.0, NAMES, [0.0, 0.0], received=100.0) is None
    assert pipe.rejected['zero_stamp'] == 1
    assert pipe.add_joint_state(50.0, NAMES, [0.0, 0.0], received=100.0) is None
    assert pipe.rejected['clock_skew'] == 1
    assert pipe.add_joint_state(99.99, NAMES, [0.0, 0.0], received=100.0) is not None


def test_a_spike_inside_the_gate_does_not_reject_the_good_samples_after_it(arm):
    # a = 67, the sweep's best filter: the spike throws its prediction 2.4 deg off
    pipe = EstimationPipeline(arm, 'filtered_diff', [67.0])
    sigma = np.radians(0.0818)
    for k in range(20):
        assert pipe.add_joint_state(k / 150.0, NAMES, [0.1, 0.2]) is not None
    # a 20 sigma spike (1.6 deg) is inside the gate (4 rad/s x Delta + 6 sigma = 2.0 deg) ...
    assert pipe.add_joint_state(20 / 150.0, NAMES, [0.1 + 20 * sigma, 0.2]) is not None
    # ... and the good samples after it, which disagree with the prediction it made, are taken
    outs = [pipe.add_joint_state((21 + k) / 150.0, NAMES, [0.1, 0.2]) for k in range(5)]
    assert all(e is not None for e in outs)
    assert pipe.rejected['outlier'] == 0 and pipe.events['accepted_after_spike'] >= 1


def test_all_true_and_any_true_agree_with_numpy():
    # the per-sample checks' byte test against ndarray.all()/.any(), empty arrays included
    from manip_observer.core.validation import all_true, any_true
    rng = np.random.default_rng(7)
    for n in (0, 1, 2, 7, 9):
        for p_true in (0.0, 0.5, 0.9, 1.0):
            mask = rng.random(n) < p_true
            assert all_true(mask) == bool(mask.all())
            assert any_true(mask) == bool(mask.any())
            strided = np.repeat(mask, 2)[::2]  # not contiguous
            assert all_true(strided) == bool(mask.all())


def _held_mean_by_quadrature(times, values, t0, t1, before, steps=20000):
    # the zero-order-hold signal sampled at the midpoints of `steps` cells of [t0, t1]
    t = t0 + (np.arange(steps) + 0.5) * (t1 - t0) / steps
    k = np.searchsorted(times, t, side='right') - 1
    held = np.where(k[:, None] >= 0, np.asarray(values)[np.maximum(k, 0)], before)
    return held.mean(axis=0)


def test_held_effort_mean_against_quadrature():
    # HeldEffort.mean's interval arithmetic against the signal itself, on random commands
    # (irregular times, some inside one interval); tolerance: the midpoint quadrature's
    # error, at most one cell (1/20000 of the interval) per switch times the value range
    rng = np.random.default_rng(3)
    for _ in range(30):
        times = np.sort(rng.uniform(0.0, 1.0, size=rng.integers(1, 6)))
        values = rng.uniform(-50.0, 50.0, size=(times.size, 2))
        before = rng.uniform(-50.0, 50.0, size=2)
        t0, t1 = np.sort(rng.uniform(-0.2, 1.2, size=2))
        if t1 - t0 < 1e-3:
            continue
        e = HeldEffort(2)
        for t, v in zip(times, values):
            e.add(float(t), v)
        got = e.mean(float(t0), float(t1), before=before)
        want = _held_mean_by_quadrature(times, values, t0, t1, before)
        np.testing.assert_allclose(got, want, atol=100.0 * 6 / 20000)


def test_stuck_detector_skipping_the_prediction_changes_no_outcome(arm):
    # the detector predicts only while a joint is still; an eager copy that predicts every
    # sample (the plain formula) must find the same joints at the same samples
    from manip_observer.core.monitors import StuckDetector

    class Eager(StuckDetector):
        def update(self, t, q, v, tau=None):
            if self._t0 is not None and t - self._t <= 0.1:
                acc = self.model.forward_dynamics(q, v, self.model.gravity(q) if tau is None
                                                  else tau)
                dt = t - self._t
                qs = self._qs + v * dt + 0.5 * acc * dt * dt
                still = self._still & (np.abs(q - self._q0) <= self.still_band)
                sat = self._saturated & (np.abs(tau if tau is not None else 0.0)
                                         >= self.saturated_at)
                self._samples += 1
                self._t = t
                self._qs, self._still, self._saturated = qs, still, sat
                if t - self._t0 >= self.timeout and self._samples >= 10:
                    moved = np.abs(self._qs - self._q0)
                    driven = (moved > self.moved_band) | self._saturated
                    found = [n for n, s in zip(self.model.joint_names, still & driven) if s]
                    if found and not self.stuck:
                        self.detections += 1
                    self.stuck = found
                    self._open(t, q, v)
                return self.stuck
            return super().update(t, q, v, tau)

    rng = np.random.default_rng(11)
    detections = 0
    for case in range(6):
        lazy, eager = StuckDetector(arm, 0.5, 0.01), Eager(arm, 0.5, 0.01)
        q = np.array([0.2, 0.3])
        stuck_joint = case % 3          # 0, 1: that joint's sensor freezes; 2: none
        for i in range(600):
            t = i / 150.0
            moving = np.array([0.3 * np.sin(2.0 * t + case), 0.2 * np.cos(1.5 * t)])
            qm = q + (moving if case < 3 else 0.0) + 1e-3 * rng.standard_normal(2)
            if stuck_joint < 2 and i > 200:
                qm[stuck_joint] = 0.2
            v = (0.6 if case % 2 else 0.0) + rng.normal(0.0, 0.05, 2)  # rad/s: driven or not
            tau = None if i < 50 else arm.gravity(qm) + rng.normal(0.0, 30.0, 2)
            assert lazy.update(t, qm, v, tau) == eager.update(t, qm, v, tau), (case, i)
        assert lazy.detections == eager.detections
        detections += lazy.detections
    assert detections > 0  # the cases do find stuck joints
