"""Controller eq. (6), effort limits, the plant, quintic trajectories and the potentiometer."""

import closed_forms as cf
from manip_observer.config.params import load_arm
from manip_observer.core.controller import ComputedTorqueController, limit_effort, NonFiniteEffort
from manip_observer.core.plant import Plant
from manip_observer.core.sensor import Potentiometer
from manip_observer.core.trajectory import QuinticTrajectory
import numpy as np
import pytest

KP, KD = np.array([100.0, 500.0]), np.array([55.0, 48.0])


def test_eq6_against_closed_forms(arm):
    ctrl = ComputedTorqueController(arm, KP, KD)
    q, v = np.array([0.3, 0.4]), np.array([0.5, -0.2])
    qd, vd, ad = np.array([0.31, 0.38]), np.array([0.45, -0.25]), np.array([1.0, -2.0])
    tau, ff = ctrl.compute(q, v, qd, vd, ad)
    ff_ref = cf.H(q) @ ad + cf.C(q, v) @ vd + cf.F @ vd + cf.g(q)
    ref = ff_ref - KD * (v - vd) - KP * (q - qd)
    np.testing.assert_allclose(ff, ff_ref, atol=1e-9)
    np.testing.assert_allclose(tau, ref, atol=1e-9)


def test_eq6_minus_the_disturbance_capped(arm):
    # the disturbance feed-forward: eq. (6) - d^, d^ capped at max_disturbance (default 0.2 x
    # the effort limit) and part of the feed-forward; a NaN is refused, not capped
    ctrl = ComputedTorqueController(arm, KP, KD)
    np.testing.assert_allclose(ctrl.max_disturbance, 0.2 * arm.effort_limit)
    q, v = np.array([0.3, 0.4]), np.array([0.5, -0.2])
    qd, vd, ad = np.array([0.31, 0.38]), np.array([0.45, -0.25]), np.array([1.0, -2.0])
    tau0, ff0 = ctrl.compute(q, v, qd, vd, ad)
    d = np.array([3.0, -1.5])
    tau, ff = ctrl.compute(q, v, qd, vd, ad, d)
    np.testing.assert_allclose(tau, tau0 - d, atol=1e-12)
    np.testing.assert_allclose(ff, ff0 - d, atol=1e-12)
    tau, _ = ctrl.compute(q, v, qd, vd, ad, np.array([1e6, -1e6]))   # finite, absurd
    np.testing.assert_allclose(tau, tau0 - [1.0, -1.0] * ctrl.max_disturbance, atol=1e-9)
    small = ComputedTorqueController(arm, KP, KD, max_disturbance=[0.5, 0.0])
    np.testing.assert_allclose(small.compute(q, v, qd, vd, ad, d)[0], tau0 - [0.5, 0.0],
                               atol=1e-12)
    with pytest.raises(NonFiniteEffort):
        ctrl.compute(q, v, qd, vd, ad, np.array([np.nan, 0.0]))
    with pytest.raises(ValueError, match='max_disturbance'):
        ComputedTorqueController(arm, KP, KD, max_disturbance=[-1.0, 1.0])


def test_effort_limits_after_rejecting_non_finite(arm):
    np.testing.assert_array_equal(limit_effort(np.array([500.0, -500.0]), arm.effort_limit),
                                  [186.4, -89.4])
    with pytest.raises(NonFiniteEffort):
        limit_effort(np.array([np.nan, 0.0]), arm.effort_limit)
    ctrl = ComputedTorqueController(arm, KP, KD)
    with pytest.raises(NonFiniteEffort):
        ctrl.compute(np.zeros(2), np.array([np.inf, 0.0]), np.zeros(2), np.zeros(2), np.zeros(2))


def test_plant_under_zero_effort_falls_as_aba_predicts(arm):
    q0 = np.array([0.2, 0.3])
    plant = Plant(arm, q0, physics_rate=1000.0)
    a0 = arm.psi(q0, np.zeros(2), np.zeros(2))
    assert np.all(a0 < 0)                              # it falls
    plant.step(np.zeros(2))
    h = 1e-3
    np.testing.assert_allclose(plant.q, q0 + 0.5 * a0 * h**2, rtol=0, atol=1e-8)
    for _ in range(499):
        plant.step(np.zeros(2))
    assert plant.q[0] < q0[0] - 0.1                    # fallen well below the start
    # RK4: fourth order; halving the step cuts the error about 16 times

    def end(rate):
        p = Plant(arm, q0, physics_rate=rate)
        for _ in range(int(0.5 * rate)):
            p.step(np.zeros(2))
        return p.q
    ref = end(8000.0)
    e1 = np.linalg.norm(end(250.0) - ref)
    e2 = np.linalg.norm(end(500.0) - ref)
    assert 10 < e1 / e2 < 20


def test_plant_held_by_gravity_stays(arm):
    q0 = np.array([0.2, 0.3])
    plant = Plant(arm, q0)
    for _ in range(1500):
        plant.step(arm.gravity(plant.q))
    np.testing.assert_allclose(plant.q, q0, atol=1e-9)


def test_quintic_boundary_conditions():
    q0, q1 = np.array([0.0, 0.2]), np.array([1.0, 1.5])
    tr = QuinticTrajectory(q0, q1, 1.0, 3.0)
    for t, q in ((0.0, q0), (1.0, q0), (4.0, q1), (9.0, q1)):
        qd, vd, ad = tr.sample(t)
        np.testing.assert_allclose(qd, q, atol=1e-12)
        np.testing.assert_allclose(vd, 0.0, atol=1e-12)
        np.testing.assert_allclose(ad, 0.0, atol=1e-12)
    qd, vd, ad = tr.sample(2.5)
    np.testing.assert_allclose(qd, 0.5 * (q0 + q1), atol=1e-12)
    np.testing.assert_allclose(vd, 1.875 * (q1 - q0) / 3.0, atol=1e-12)
    np.testing.assert_allclose(ad, 0.0, atol=1e-12)
    # derivatives are consistent with the position
    eps = 1e-6
    for t in (1.3, 2.0, 3.7):
        np.testing.assert_allclose((tr.sample(t + eps)[0] - tr.sample(t - eps)[0]) / (2 * eps),
                                   tr.sample(t)[1], atol=1e-7)
        np.testing.assert_allclose((tr.sample(t + eps)[1] - tr.sample(t - eps)[1]) / (2 * eps),
                                   tr.sample(t)[2], atol=1e-6)


def test_potentiometer_noise_and_seed():
    q = np.array([0.3, -0.2])
    a = Potentiometer(2, 0.0818, seed=5)
    b = Potentiometer(2, 0.0818, seed=5)
    xs = np.array([a.measure(q) for _ in range(20000)])
    ys = np.array([b.measure(q) for _ in range(20000)])
    np.testing.assert_array_equal(xs, ys)
    sd = np.rad2deg(xs.std(axis=0))
    assert np.all(np.abs(sd - 0.0818) < 0.0818 * 0.03)        # 20000 samples: about 0.5 %
    assert np.all(np.abs(np.rad2deg(xs.mean(axis=0) - q)) < 0.005)


def test_potentiometer_quantization_after_noise():
    p = Potentiometer(1, 0.0818, seed=1, bits=12, low=[-np.pi], high=[np.pi])
    step = 2 * np.pi / 4095
    xs = np.array([p.measure(np.array([0.1234]))[0] for _ in range(2000)])
    counts = (xs + np.pi) / step
    np.testing.assert_allclose(counts, np.round(counts), atol=1e-9)
    assert len(np.unique(xs)) > 1                 # the noise (0.0014 rad) spans levels (0.0015)
    noiseless = Potentiometer(1, 0.0, bits=12, low=[-np.pi], high=[np.pi])
    assert noiseless.measure(np.array([10.0]))[0] == pytest.approx(np.pi)   # saturates


def test_closed_loop_converges_without_noise(arm):
    from manip_observer.offline.closed_loop import Setup, simulate
    setup = Setup(noise_stddev_deg=0.0, duration=8.0)
    run = simulate(setup, 'observer', 0, arm)
    err_end = np.abs(run.q_true[-1] - run.q_des[-1])
    assert np.all(err_end < 1e-5)
    np.testing.assert_allclose(run.q_des[-1], setup.goal_position, atol=1e-12)
    assert np.max(np.abs(run.v_est[-20:] - run.v_true_s[-20:])) < 1e-6


def _textbook_rk4(arm, q, v, tau, h):
    # classical RK4 on x = (q, q'), x' = (q', psi(q, q', tau)): the plain formula
    def f(q, v):
        return v, arm.forward_dynamics(q, v, tau)
    k1q, k1v = f(q, v)
    k2q, k2v = f(q + 0.5 * h * k1q, v + 0.5 * h * k1v)
    k3q, k3v = f(q + 0.5 * h * k2q, v + 0.5 * h * k2v)
    k4q, k4v = f(q + h * k3q, v + h * k3v)
    return (q + h / 6.0 * (k1q + 2 * k2q + 2 * k3q + k4q),
            v + h / 6.0 * (k1v + 2 * k2v + 2 * k3v + k4v))


@pytest.mark.parametrize('joints', [None, ['elbow', 'shoulder']])
def test_plant_step_is_the_textbook_rk4(joints):
    # Plant.step's inlined arithmetic (URDF order) and its general path (joints reversed)
    # against classical RK4 written out: the same operations, so the same bits
    arm = load_arm('', joints)
    rng = np.random.default_rng(2)
    for _ in range(20):
        q, v = rng.uniform(-1.0, 1.0, 2), rng.uniform(-3.0, 3.0, 2)
        tau = rng.uniform(-60.0, 60.0, 2)
        for rate in (750.0, 1500.0):
            plant = Plant(arm, q, v, rate)
            plant.step(tau)
            q_ref, v_ref = _textbook_rk4(arm, q, v, tau, 1.0 / rate)
            np.testing.assert_array_equal(plant.q, q_ref)
            np.testing.assert_array_equal(plant.v, v_ref)
            assert np.abs(plant.v - v).max() > 1e-6   # the step did move the state
            # advance(tau, m): one RK4 step m physics periods long, the same formula
            plant = Plant(arm, q, v, rate)
            plant.advance(tau, 3)
            q_ref, v_ref = _textbook_rk4(arm, q, v, tau, 3 * (1.0 / rate))
            np.testing.assert_array_equal(plant.q, q_ref)
            np.testing.assert_array_equal(plant.v, v_ref)
            assert plant.steps == 3 and plant.t == 3 / rate


def _radius_one_by_one(arm, kp, kd, rate, q):
    # the sampled loop's radius at one configuration, written out (one expm per q)
    from scipy.linalg import expm
    n = arm.nv
    h_inv = np.linalg.inv(arm.inertia(q))
    aug = np.zeros((3 * n, 3 * n))
    aug[:n, n:2 * n] = np.eye(n)
    aug[n:2 * n, n:2 * n] = -h_inv @ np.diag(arm.F)
    aug[n:2 * n, 2 * n:] = h_inv
    e = expm(aug / rate)
    closed = e[:2 * n, :2 * n] - e[:2 * n, 2 * n:] @ np.hstack([np.diag(kp), np.diag(kd)])
    return float(np.max(np.abs(np.linalg.eigvals(closed))))


@pytest.mark.parametrize('kp, kd', [([100.0, 500.0], [55.0, 48.0]), ([1e4, 1e4], [1e3, 1e3])])
def test_stacked_closed_loop_radii_equal_the_one_by_one_formula(arm, kp, kd):
    # check_pd_gains takes all configurations in one stacked expm; the radii must be those of
    # the per-configuration formula (to rounding: 1e-12), stable and unstable gains alike
    from manip_observer.core.safety import closed_loop_radii
    qs = arm.configurations(64)
    kp, kd = np.array(kp), np.array(kd)
    got = closed_loop_radii(arm, kp, kd, 250.0, qs)
    want = [_radius_one_by_one(arm, kp, kd, 250.0, q) for q in qs]
    np.testing.assert_allclose(got, want, rtol=1e-12)
    assert (max(want) < 1.0) == (kp[0] == 100.0)   # one stable, one unstable gain set


def test_one_blas_thread_limits_and_restores_every_blas_library():
    import scipy.linalg  # noqa: F401 - SciPy's own OpenBLAS loaded too
    from manip_observer.core.blas import one_blas_thread
    threadpoolctl = pytest.importorskip('threadpoolctl')

    def threads():
        return [d['num_threads'] for d in threadpoolctl.threadpool_info()
                if d['user_api'] == 'blas']
    with threadpoolctl.threadpool_limits(limits=2, user_api='blas'):   # whatever the env's
        before = threads()
        assert before and all(n == 2 for n in before)
        with one_blas_thread():
            assert all(n == 1 for n in threads())
        assert threads() == before
