"""The held effort, joint-state validation and the shared estimation pipeline."""

from manip_observer.config import load_arm
from manip_observer.effort import HeldEffort
from manip_observer.estimators import ReducedOrderObserver
from manip_observer.pipeline import EstimationPipeline
from manip_observer.validation import JointStateValidator
import numpy as np
import pytest

NAMES = ['shoulder', 'elbow']


@pytest.fixture(scope='module')
def arm():
    return load_arm()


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
    pipe = EstimationPipeline(arm, 'observer')
    pipe.add_joint_state(0.0, NAMES, [0.0, 0.0])
    pipe.add_effort(0.0, [1e308, 1e308])         # finite, but overflows the model
    outs = [pipe.add_joint_state(0.01 * k, NAMES, [0.0, 0.0]) for k in range(1, 4)]
    assert outs[0] is not None and np.all(np.isfinite(outs[0].v))   # huge, still finite
    assert outs[1] is None                        # then it overflows: not handed out
    assert pipe.rejected == {'non_finite_estimate': 1}
    assert outs[2] is not None and np.all(outs[2].v == 0.0)         # started again
    pipe.add_effort(0.035, [10.0, 1.0])
    est = pipe.add_joint_state(0.04, NAMES, [0.0, 0.0])
    assert est is not None and np.all(np.isfinite(est.v))
