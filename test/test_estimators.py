"""The observer against eq. (5) by hand, the theorem discretised, the baseline's ramp lag."""

import closed_forms as cf
from estimator_runs import wrong_start_errors
from manip_observer.core.model import ModelError
from manip_observer.core.plant import Plant
from manip_observer.estimators import FilteredDifferentiator, make_estimator, ReducedOrderObserver
from manip_observer.runtime.pipeline import EstimationPipeline
import numpy as np
import pytest

DELTA = 1.0 / 150.0  # s


@pytest.mark.parametrize('friction_step', ['auto', 'explicit', 'implicit'])
def test_observer_first_steps_equal_hand_computation(arm, friction_step):
    K = np.array([20.0, 30.0])
    obs = ReducedOrderObserver(arm, K, friction_step=friction_step)
    ts = [0.0, 0.0066, 0.0135, 0.0199]           # uneven stamps: Delta is measured
    qs = [np.array([0.1, 0.2]), np.array([0.103, 0.195]), np.array([0.108, 0.19]),
          np.array([0.112, 0.186])]
    taus = [None, np.array([40.0, 5.0]), np.array([42.0, 4.0]), np.array([41.0, 4.5])]
    x = np.zeros(2)
    out0 = obs.update(ts[0], qs[0])
    np.testing.assert_array_equal(out0, x)        # published from the first sample on: 0
    for i in range(1, 4):
        tau = taus[i] if taus[i] is not None else cf.g(qs[i - 1])
        d = ts[i] - ts[i - 1]
        psi = np.linalg.solve(cf.H(qs[i - 1]),
                              tau - cf.C(qs[i - 1], x) @ x - cf.F @ x - cf.g(qs[i - 1]))
        step = K * (qs[i] - qs[i - 1]) + d * (psi - K * x)
        if friction_step == 'implicit':
            # the friction's damping implicit: (I + Delta H^-1 F)^-1 step
            step = np.linalg.solve(np.eye(2) + d * np.linalg.solve(cf.H(qs[i - 1]), cf.F),
                                   step)
        # auto on the PUMA (max Delta lambda(H^-1 F) = 0.03): eq. (5) as printed
        x = x + step
        np.testing.assert_allclose(obs.update(ts[i], qs[i], taus[i]), x, rtol=0, atol=1e-12)


def test_without_friction_the_step_is_eq_5_as_printed(arm):
    frictionless = arm.fork()
    frictionless.F = np.zeros(2)
    K = np.array([20.0, 30.0])
    obs = ReducedOrderObserver(frictionless, K)
    ts = [0.0, 0.0066, 0.0135]
    qs = [np.array([0.1, 0.2]), np.array([0.103, 0.195]), np.array([0.108, 0.19])]
    tau = np.array([40.0, 5.0])
    x = np.zeros(2)
    obs.update(ts[0], qs[0])
    for i in range(1, 3):
        psi = frictionless.psi(qs[i - 1], x, tau)
        x = x + K * (qs[i] - qs[i - 1]) + (ts[i] - ts[i - 1]) * (psi - K * x)
        np.testing.assert_array_equal(obs.update(ts[i], qs[i], tau), x)


def test_no_command_means_held_arm_gravity(arm):
    a = ReducedOrderObserver(arm)
    b = ReducedOrderObserver(arm)
    q0, q1 = np.array([0.3, -0.4]), np.array([0.31, -0.41])
    a.update(0.0, q0)
    b.update(0.0, q0)
    np.testing.assert_array_equal(a.update(DELTA, q1, None),
                                  b.update(DELTA, q1, cf.g(q0)))


def test_exact_model_at_rest_estimate_stays_zero(arm):
    obs = ReducedOrderObserver(arm)
    q = np.array([0.2, 0.5])
    for i in range(300):
        v = obs.update(i * DELTA, q, arm.gravity(q))
    assert np.max(np.abs(v)) < 1e-12


@pytest.mark.parametrize('friction_step', ['explicit', 'implicit'])
def test_wrong_start_decays_at_rate_k_plus_hinv_f(arm, friction_step):
    # arm at rest and held (tau = g): the error dynamics (4) is x' = -(K + H^-1 (C + F)) x;
    # from a small wrong estimate it must follow the linear discrete prediction: explicit,
    # x(i) = (I - Delta (K + H^-1 F)) x(i-1); the friction implicit,
    # x(i) = (I + Delta H^-1 F)^-1 (I - Delta K) x(i-1)
    K = np.array([20.0, 30.0])
    obs = ReducedOrderObserver(arm, K, friction_step=friction_step)
    q = np.array([0.2, 0.5])
    obs.update(0.0, q, arm.gravity(q))
    x0 = np.array([0.02, -0.03])
    obs.estimate = x0.copy()
    hinv_f = np.linalg.solve(cf.H(q), cf.F)
    if friction_step == 'explicit':
        A = np.eye(2) - DELTA * (np.diag(K) + hinv_f)
    else:
        A = np.linalg.solve(np.eye(2) + DELTA * hinv_f, np.eye(2) - DELTA * np.diag(K))
    pred = x0.copy()
    errs = []
    for i in range(1, 31):
        v = obs.update(i * DELTA, q, arm.gravity(q))
        pred = A @ pred
        errs.append(np.linalg.norm(v))
        np.testing.assert_allclose(v, pred, rtol=0, atol=1e-3 * np.linalg.norm(x0))
    # "about rate K": after 0.2 s the error is down by roughly exp(-K t), at least as fast
    ratio = np.abs(v) / np.abs(x0)
    assert np.all(ratio < np.exp(-K * 30 * DELTA) * 1.05)
    lam = np.linalg.eigvals(np.diag(K) + np.linalg.solve(cf.H(q), cf.F)).real
    assert np.all(lam > K.min()) and np.all(lam < K.max() + 30.0)  # rates near K, above it


def moving_arm_floor(arm, sample_rate: float, physics_rate: float = 3000.0) -> np.ndarray:
    """RMS estimation error of the noise-free observer on an arm moving under open-loop effort."""
    plant = Plant(arm, np.array([0.0, 0.0]), np.array([0.5, -0.4]), physics_rate)
    pipe = EstimationPipeline(arm, 'observer', [20.0, 30.0], max_gap=1.0)
    every = int(round(physics_rate / sample_rate))
    errs = []
    for k in range(int(3.0 * physics_rate) + 1):
        t = k / physics_rate
        if k % every == 0:
            est = pipe.add_joint_state(t, arm.joint_names, plant.q)
            if t >= 1.0:
                errs.append(est.v - plant.v)
        tau = arm.gravity(plant.q) + np.array([15.0 * np.sin(3 * t), 4.0 * np.cos(5 * t)])
        pipe.add_effort(t, tau)
        plant.step(tau)
    return np.sqrt(np.mean(np.square(errs), axis=0))


def test_moving_arm_error_floor_is_of_order_delta(arm):
    # the exact observer on a moving arm settles to a floor of order Delta: halving Delta
    # halves it (first-order discretisation of eq. 5)
    e150 = moving_arm_floor(arm, 150.0)
    e300 = moving_arm_floor(arm, 300.0)
    assert np.all(e150 > 0)
    ratio = e300 / e150
    assert np.all((ratio > 0.4) & (ratio < 0.6)), ratio


def test_wrong_start_on_moving_arm_decays_to_the_floor(arm):
    errs = wrong_start_errors(arm, 'observer', [20.0, 30.0], 1.5)
    assert np.all(errs[0] > 0.5)                 # starts at x = 0: the error is the speed
    assert np.all(errs[-30:].max(axis=0) < 0.01 * errs[0])


def test_gains_breaking_discrete_stability_refused(arm):
    # K Delta <= 1: just outside refused, just inside accepted (the friction is implicit)
    k = 1.0 / DELTA
    with pytest.raises(ModelError, match=r'rate x sample_period = 1\S* > 1 on joint shoulder'):
        ReducedOrderObserver(arm, [k + 0.01, 30.0])
    ReducedOrderObserver(arm, [k - 0.01, 30.0])
    # K = 290 keeps K Delta below the law's bound of 2; its noise is 2.3 rad/s
    with pytest.raises(ModelError, match='keep the rate below 150'):
        ReducedOrderObserver(arm, [290.0, 30.0])
    with pytest.raises(ModelError, match='filtered_diff gains'):
        FilteredDifferentiator(arm, [151.0])
    FilteredDifferentiator(arm, [150.0])
    with pytest.raises(ModelError, match='> 0'):
        ReducedOrderObserver(arm, [20.0, -1.0])
    with pytest.raises(ModelError, match='3 values for 2 joints'):
        ReducedOrderObserver(arm, [20.0, 30.0, 40.0])
    # a study that runs an unsafe gain on purpose says so
    ReducedOrderObserver(arm, [290.0, 30.0], unsafe=True)


def test_gains_one_for_all(arm):
    np.testing.assert_array_equal(ReducedOrderObserver(arm, [25.0]).gains, [25.0, 25.0])
    np.testing.assert_array_equal(ReducedOrderObserver(arm).gains, [20.0, 30.0])


def test_unknown_estimator_refused(arm):
    with pytest.raises(ModelError, match='unknown name'):
        make_estimator('particle', arm)


@pytest.mark.parametrize('a', [20.0, 30.0, 5.0])
def test_filtered_diff_ramp_lag_is_one_over_a_minus_delta(arm, a):
    est = FilteredDifferentiator(arm, [a])
    r = np.array([0.7, -0.3])                    # rad/s
    for i in range(1500):                       # (1 - a Delta)^1500 < 1e-20: transient gone
        t = i * DELTA
        v = est.update(t, r * t)
    np.testing.assert_allclose(v, r, rtol=1e-9)
    lag = (r * t - est.q_f) / r                  # s
    np.testing.assert_allclose(lag, 1.0 / a - DELTA, rtol=1e-9)


def test_filtered_diff_first_samples(arm):
    est = FilteredDifferentiator(arm, [20.0, 30.0])
    q0, q1 = np.array([0.1, 0.2]), np.array([0.11, 0.18])
    np.testing.assert_array_equal(est.update(0.0, q0), [0.0, 0.0])
    qf1 = q0 + np.array([20.0, 30.0]) * DELTA * (q1 - q0)
    np.testing.assert_allclose(est.update(DELTA, q1), (qf1 - q0) / DELTA, atol=1e-12)


def test_reset_restarts_from_zero(arm):
    est = ReducedOrderObserver(arm)
    est.update(0.0, np.zeros(2))
    est.update(DELTA, np.array([0.01, 0.0]))
    est.reset()
    assert not est.initialised
    np.testing.assert_array_equal(est.update(1.0, np.ones(2)), np.zeros(2))


@pytest.mark.parametrize('name', ['observer', 'filtered_diff'])
def test_reset_with_a_start_velocity_starts_there(arm, name):
    est = make_estimator(name, arm)
    q = np.array([0.2, 0.5])
    est.update(0.0, q, arm.gravity(q))
    est.reset(np.array([0.3, -0.2]))
    np.testing.assert_array_equal(est.update(1.0, q, arm.gravity(q)), [0.3, -0.2])
    v = est.update(1.0 + DELTA, q + np.array([0.3, -0.2]) * DELTA, arm.gravity(q))
    assert np.all(np.abs(v - [0.3, -0.2]) < 0.1)   # it continues from there, no jump to 0
    with pytest.raises(ModelError, match='finite'):
        est.reset([np.nan, 0.0])


@pytest.mark.parametrize('name', ['observer', 'filtered_diff'])
def test_noise_gain_closed_form_matches_a_still_arm(arm, name):
    from manip_observer.estimators.base import measured_noise_gain
    est = make_estimator(name, arm, [20.0, 60.0])
    k = np.array([20.0, 60.0])
    np.testing.assert_allclose(est.noise_gain(DELTA), measured_noise_gain(est, DELTA),
                               rtol=0.03)
    if name == 'filtered_diff':
        np.testing.assert_allclose(est.noise_gain(DELTA), k * np.sqrt(2 / (2 - k * DELTA)))


def test_unsafe_skips_only_the_stability_check(arm):
    with pytest.raises(ModelError, match='rate x sample_period'):
        make_estimator('filtered_diff', arm, [400.0])
    est = make_estimator('filtered_diff', arm, [400.0], unsafe=True)
    np.testing.assert_array_equal(est.gains, [400.0, 400.0])
    with pytest.raises(ModelError, match='> 0'):
        make_estimator('filtered_diff', arm, [-1.0], unsafe=True)
    with pytest.raises(ModelError, match='finite'):
        make_estimator('observer', arm, [np.inf], unsafe=True)
    # the period the gains are checked at: 100 1/s is fine at 150 Hz, not at 50 Hz
    make_estimator('filtered_diff', arm, [100.0])
    with pytest.raises(ModelError, match='rate x sample_period'):
        make_estimator('filtered_diff', arm, [100.0], period=1.0 / 50.0)
    with pytest.raises(ModelError, match='unknown option'):
        make_estimator('observer', arm, bogus=1)
