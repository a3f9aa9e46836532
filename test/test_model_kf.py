"""The model-aided Kalman filter ``model_kf``: its defining properties against its neighbours."""

from pathlib import Path
import sys

from estimator_runs import noisy_run_errors, wrong_start_errors
from manip_observer.config.params import controller_defaults, load_arm
from manip_observer.core.model import ModelError
from manip_observer.core.safety import check_estimate_noise, SafetyError
from manip_observer.estimators import ESTIMATORS, make_estimator
from manip_observer.estimators.base import measured_noise_gain
from manip_observer.estimators.model_kf import disturbance_density, DISTURBANCE_RMS
from manip_observer.offline.closed_loop import scaled_last_link
import numpy as np
import pytest

DELTA = 1.0 / 150.0  # s
SIGMA = np.deg2rad(0.0818)  # rad


def test_registered_by_name_with_its_default_disturbance(arm):
    est = make_estimator('model_kf', arm)
    assert ESTIMATORS['model_kf'] is type(est) and est.needs_effort
    # no identification residual on the URDF model: DISTURBANCE_RMS on every joint
    np.testing.assert_allclose(est.gains, 2.0 * DISTURBANCE_RMS**2 / est.correlation_time)


def test_default_density_follows_the_models_torque_residual(arm):
    model = arm.fork()
    model.torque_residual_rms = np.array([0.5, 0.1])   # N m, as identify_model reports it
    est = make_estimator('model_kf', model, correlation_time=0.5)
    np.testing.assert_allclose(est.gains, [2 * 0.25 / 0.5, 2 * 0.01 / 0.5])
    # the Gauss-Markov torque of that density has the residual as its stationary RMS
    np.testing.assert_allclose(np.sqrt(est.gains * 0.5 / 2.0), [0.5, 0.1])
    np.testing.assert_allclose(disturbance_density([1.0], np.inf), [2.0])


def test_without_dynamics_it_is_the_constant_acceleration_kalman_filter(arm):
    # same S, same sigma, same jittered stamps and noisy samples: the same numbers to rounding
    kalman = make_estimator('kalman', arm, [3000.0, 300.0])
    kin = make_estimator('model_kf', arm, [3000.0, 300.0], dynamics=False)
    assert not kin.needs_effort
    rng = np.random.default_rng(3)
    t, worst = 0.0, 0.0
    for _ in range(1500):
        t += DELTA + rng.normal(0.0, 2e-4)
        q = np.array([np.sin(t), 0.5 * np.cos(2 * t)]) + SIGMA * rng.standard_normal(2)
        worst = max(worst, float(np.max(np.abs(kalman.update(t, q) - kin.update(t, q)))))
    assert worst < 1e-10          # rad/s; the two differ only in the order of floating ops
    np.testing.assert_allclose(kin.noise_gain(), kalman.noise_gain(), rtol=1e-9)


def test_exact_model_converges_from_a_wrong_start_like_the_observer(arm):
    # the same moving, noise-free run of an exact model, both started at v^ = 0
    kf = wrong_start_errors(arm, 'model_kf', None, 3.0)
    obs = wrong_start_errors(arm, 'observer', None, 3.0)
    start = kf[0]
    np.testing.assert_allclose(start, [0.8, 0.6])
    # the observer decays at rate K (20, 30 1/s): below 1 % of the start within 0.5 s (75
    # samples); the filter must do so too, and end (last second) no worse than the observer
    assert np.all(obs[75] < 0.01 * start)
    assert np.all(kf[75] < 0.01 * start)
    rms_kf = np.sqrt(np.mean(kf[-150:] ** 2, axis=0))
    rms_obs = np.sqrt(np.mean(obs[-150:] ** 2, axis=0))
    assert np.all(rms_kf <= rms_obs)


def _kinematic_and_observer(arm, plant, extra=(0.0, 0.0)):
    # kalman at S = 30 rad^2/s^5: the best of 30 / 300 / 3000 on this run (0.027 rad/s elbow)
    return noisy_run_errors(arm, plant, {
        'observer': ('observer', None, {}), 'kinematic': ('kalman', [30.0], {}),
        'model_kf': ('model_kf', None, {})}, 5.0, extra_torque=extra)


def test_a_joint_whose_model_is_wrong_stays_near_the_kinematic_filter(arm):
    # an unmodelled constant 10 N m on the elbow: measured on this run (seed 0, 4 s after the
    # first second) the observer errs by 0.27 rad/s there, the kinematic filter 0.027 and
    # model_kf 0.032; the shoulder (model right) stays at model_kf's exact-model level
    err = _kinematic_and_observer(arm, arm, (0.0, 10.0))
    assert err['model_kf'][1] < 1.5 * err['kinematic'][1]
    assert err['model_kf'][1] < 0.25 * err['observer'][1]
    assert err['model_kf'][0] < 0.5 * min(err['kinematic'][0], err['observer'][0])


@pytest.mark.parametrize('case', ['mass x1.3', 'friction x2'])
def test_a_wrong_plant_leaves_it_no_worse_than_the_kinematic_filter_or_the_observer(arm, case):
    # measured (rad/s, shoulder/elbow): forearm mass x1.3: observer 0.051/0.066, kinematic
    # 0.030/0.027, model_kf 0.013/0.013; friction x2: 0.034/0.047, 0.030/0.027, 0.011/0.012
    if case == 'mass x1.3':
        plant = scaled_last_link(arm, 1.3)
    else:
        plant = arm.fork()
        plant.F = 2.0 * arm.F
    err = _kinematic_and_observer(arm, plant)
    assert np.all(err['model_kf'] < err['kinematic'])
    assert np.all(err['model_kf'] < err['observer'])


def test_noise_gain_from_the_steady_state_gain_matches_a_still_arm(arm):
    est = make_estimator('model_kf', arm, [100.0, 1.0e4])
    # 20000 samples: the measured standard deviation is good to about 2 % at these bandwidths
    # (kalman's test: 3 %); at S = 1 the estimate's correlation leaves too few independent
    # samples for that
    np.testing.assert_allclose(est.noise_gain(), measured_noise_gain(est, DELTA), rtol=0.03)


def test_safety_checks_cover_it(arm):
    # the friction is integrated exactly: any sample period is accepted
    make_estimator('model_kf', arm, period=1.0)
    # the noise torque through K_d: a very large S makes the filter pass the noise through
    loud = make_estimator('model_kf', arm, [1.0e9])
    with pytest.raises(SafetyError, match='noise torque'):
        check_estimate_noise(arm, loud, np.array([55.0, 48.0]), SIGMA, DELTA)
    check_estimate_noise(arm, make_estimator('model_kf', arm), np.array([55.0, 48.0]), SIGMA,
                         DELTA)


@pytest.mark.parametrize('options, match', [
    ({'correlation_time': 0.0}, 'correlation_time'),
    ({'position_noise_stddev_deg': 0.0}, 'position_noise_stddev_deg'),
    ({'dynamics': 'yes'}, 'dynamics'),
])
def test_bad_options_are_refused(arm, options, match):
    with pytest.raises(ModelError, match=match):
        make_estimator('model_kf', arm, **options)


def test_restart_starts_from_the_given_velocity_and_forgets_the_disturbance(arm):
    est = make_estimator('model_kf', arm)
    est.update(0.0, np.zeros(2))
    est.update(DELTA, np.full(2, 1e-3), arm.gravity(np.zeros(2)) + 5.0)
    assert np.any(est.disturbance != 0.0)
    est.reset([0.4, -0.1])
    np.testing.assert_array_equal(est.update(1.0, np.ones(2)), [0.4, -0.1])
    np.testing.assert_array_equal(est.disturbance, [0.0, 0.0])


def test_a_held_arm_with_the_right_model_stays_at_rest(arm):
    est = make_estimator('model_kf', arm)
    q0 = np.array([0.3, -0.2])
    for i in range(300):
        v = est.update(i * DELTA, q0, arm.gravity(q0))
    np.testing.assert_allclose(v, 0.0, atol=1e-12)
    np.testing.assert_allclose(est.disturbance, 0.0, atol=1e-9)


PANDA = next(Path(sys.prefix).glob('lib/python3*/site-packages/cmeel.prefix/share/'
                                   'example-robot-data/robots/panda_description/urdf/panda.urdf'),
             None)


@pytest.mark.skipif(PANDA is None, reason='example-robot-data is not installed')
def test_light_wrist_joints_lean_on_the_measurements():
    # the same 1 N m disturbance RMS on every Panda joint is a far larger acceleration on the
    # wrist (diag H^-1 at q = 0: joint 7 183, joint 2 1.6 1/(kg m^2)): there the filter's
    # bandwidth, and so its noise gain, is higher (measured 124 against 13 1/s), and the
    # controller's default K_d still passes the noise-torque check on every joint
    arm = load_arm(str(PANDA), [f'panda_joint{i}' for i in range(1, 8)])
    est = make_estimator('model_kf', arm)
    gain = est.noise_gain()
    b = np.diag(np.linalg.inv(arm.inertia(np.zeros(7))))
    assert gain[6] > 5.0 * gain[1] and b[6] > 50.0 * b[1]
    assert np.argmax(gain) == np.argmax(b)
    kd = np.array(controller_defaults(arm)[1])
    check_estimate_noise(arm, est, kd, SIGMA, DELTA)


def test_first_start_from_rest_carries_no_differentiated_noise(arm):
    # the arm held at rest, the paper's noise: the filter's first second against its steady
    # state. With the kinematic filter's start variance, 1 (rad/s)^2, the first second's RMS
    # here is 0.020 / 0.037 rad/s (the differentiated noise of the first samples) against
    # 0.004 / 0.012 after; the rest prior (START_VELOCITY_STDDEV) gives 0.006 / 0.011
    from manip_observer.estimators.kalman import START_VELOCITY_VAR
    from manip_observer.estimators.model_kf import START_VELOCITY_STDDEV
    rng = np.random.default_rng(11)
    q0 = np.array([0.0, 0.5])
    tau = arm.gravity(q0)

    def first_and_after(est):
        out = np.array([est.update(i * DELTA, q0 + SIGMA * rng.standard_normal(2), tau)
                        for i in range(1500)])
        rms = lambda x: np.sqrt(np.mean(x ** 2, axis=0))   # noqa: E731
        return rms(out[:150]), rms(out[150:])

    est = make_estimator('model_kf', arm)
    first, after = first_and_after(est)
    print(f'model_kf at rest: first second {first}, after {after} rad/s')
    assert np.all(first <= 3.0 * after)
    # a restart (the arm may be moving then) keeps the wide variance: the measurements decide
    est.reset(np.array([0.3, -0.2]))
    est.update(1500 * DELTA, q0, tau)
    old = make_estimator('model_kf', arm)
    old.update(0.0, q0, tau)
    np.testing.assert_allclose(old.P[:, 1, 1], START_VELOCITY_STDDEV**2)
    np.testing.assert_allclose(est.P[:, 1, 1], START_VELOCITY_VAR)


@pytest.mark.parametrize('arm_name', ['puma', 'panda'])
def test_linearisation_is_the_predictions_jacobian_joints_coupled(arm, arm_name):
    # A's v and d columns against central differences of the prediction map at the interval's
    # start, A's linearisation point (one aba each; the filter evaluates psi half a period on):
    # the joints couple through H^-1, and the filter's A must say so, in the model's joint
    # order. On the Panda H^-1's off-diagonal terms are not small
    from test_any_arm import PANDA, PANDA_ARM
    model = arm if arm_name == 'puma' else load_arm(str(PANDA), PANDA_ARM)
    n = model.nv
    est = make_estimator('model_kf', model)
    rng = np.random.default_rng(5)
    q = np.clip(0.3 * rng.standard_normal(n), model.lower_limit, model.upper_limit)
    v = 0.2 * rng.standard_normal(n)
    tau = model.gravity(q) + 0.5 * rng.standard_normal(n)
    d = np.zeros(n)
    delta = DELTA

    def predict(v_, d_):
        acc = model.psi(q, v_, tau + d_)
        return np.concatenate([q + v_ * delta + 0.5 * acc * delta**2, v_ + acc * delta])

    bm, cm = est._input_gains(q)
    a, _ = est._matrices(delta, bm, cm)
    h = 1e-4
    jd = np.stack([(predict(v, d + h * e) - predict(v, d - h * e)) / (2 * h)
                   for e in np.eye(n)], axis=1)
    np.testing.assert_allclose(a[:2 * n, 2 * n:], jd, rtol=1e-6, atol=1e-12)
    off = np.abs(bm - np.diag(np.diag(bm))).max() / np.abs(np.diag(bm)).max()
    print(f'{arm_name}: largest off-diagonal of H^-1 / largest diagonal {off:.3f}')
    assert off > 0.01
    # the v columns: friction's slope through H^-1 (Coriolis neglected, so only without v)
    jv = np.stack([(predict(h * e, d) - predict(-h * e, d)) / (2 * h) for e in np.eye(n)],
                  axis=1)
    np.testing.assert_allclose(a[:2 * n, n:2 * n], jv, rtol=1e-4, atol=1e-9)


def test_the_disturbance_torque_reaches_the_pipelines_estimate_only_from_the_model(arm):
    # the controller's feed-forward takes d^ from the estimate: N m from model_kf with its
    # dynamics on; None from the others, from model_kf without dynamics (d is then rad/s^2),
    # and from the kinematic fallback when the effort is stale
    from manip_observer.runtime.pipeline import EstimationPipeline, Guards
    push = np.array([5.0, -2.0])
    names = arm.joint_names
    walk = {'correlation_time': float('inf')}   # a static model error: no pull towards 0
    for name, options, has in (('model_kf', walk, True), ('model_kf', {'dynamics': False}, False),
                               ('observer', {}, False), ('kalman', {}, False)):
        pipe = EstimationPipeline(arm, name, options=options,
                                  guards=Guards(effort_timeout=0.05))
        q0 = np.array([0.2, 0.3])
        tau = arm.gravity(q0) - push    # at rest: a torque of +push the model lacks holds it
        ests = []
        for i in range(300):
            t = i / 150.0
            pipe.add_effort(t, tau)
            ests.append(pipe.add_joint_state(t, names, q0))
        assert (ests[-1].d is not None) == has, (name, options)
        if has:
            np.testing.assert_allclose(ests[-1].d, push, rtol=0.05)
            np.testing.assert_array_equal(ests[-1].d, pipe.estimator.disturbance)
        # the effort stops: the fallback's estimates carry none
        stale = [pipe.add_joint_state(2.0 + i / 150.0, names, q0) for i in range(1, 20)]
        assert stale[-1].flag == ('stale_effort' if pipe.estimator.needs_effort else ''), name
        assert stale[-1].d is None


def test_an_exact_model_on_a_moving_arm_leaves_no_disturbance(arm):
    # noise-free samples of the model itself, moving at up to 1.25 rad/s: the disturbance
    # estimate must stay near 0 (the controller's feed-forward sends it to the arm). With the
    # acceleration taken at the interval's start, g(q) and C(q, v) would lag half a period and
    # d^ reach 0.28 / 0.066 N m here; at its middle, 0.003 / 0.0003
    from manip_observer.runtime.pipeline import EstimationPipeline
    from manip_observer.core.plant import Plant
    q0 = np.array([0.2, 0.2])
    plant = Plant(arm, q0, np.zeros(2), 1500.0)
    pipe = EstimationPipeline(arm, 'model_kf', options={'correlation_time': float('inf')})
    push = 5.0 * np.diag(arm.inertia(q0))     # N m, a sine effort of 5 rad/s^2 per joint
    d, speed = [], []
    for k in range(3 * 1500 + 1):
        t = k / 1500.0
        if k % 10 == 0:
            est = pipe.add_joint_state(t, arm.joint_names, plant.q)
            if t > 1.0:
                d.append(est.d)
                speed.append(np.abs(plant.v))
        tau = arm.gravity(plant.q) + push * np.sin(2.0 * t + np.arange(2))
        pipe.add_effort(t, tau)
        plant.step(tau)
    worst = np.abs(d).max(axis=0)
    print(f'exact model, moving: max |d^| {worst} N m, max speed {np.max(speed, axis=0)} rad/s')
    assert np.max(speed) > 1.0
    assert np.all(worst < 0.02)
