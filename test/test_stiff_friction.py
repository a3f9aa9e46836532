"""The model-based estimators on a real arm's wrist: friction over inertia past 1 / Delta."""

import functools
import warnings

from manip_observer.core.model import ArmModel, gaussian, ModelError, sech2
from manip_observer.core.plant import Plant
from manip_observer.estimators import make_estimator
from manip_observer.offline.mismatch import published_friction
import numpy as np
import pytest

#: a light wrist joint: 0.0013 kg m^2 about a vertical axis (no gravity torque), 0.5 N m s/rad
#: viscous friction
WRIST = """<robot name="wrist"><link name="base"/>
<link name="hand"><inertial><origin xyz="0 0 0"/><mass value="1.0"/>
<inertia ixx="0.001" ixy="0" ixz="0" iyy="0.001" iyz="0" izz="0.0013"/></inertial></link>
<joint name="wrist" type="revolute"><parent link="base"/><child link="hand"/>
<axis xyz="0 0 1"/><limit lower="-2.9" upper="2.9" effort="12" velocity="2.6"/>
<dynamics damping="0.5"/></joint></robot>"""
VISCOUS = 0.5          # N m s/rad
COULOMB_VELOCITY = 0.05  # rad/s
PHYSICS_RATE = 4200.0  # Hz: a multiple of every sample rate below
DURATION = 1.5         # s
V0 = 0.3               # rad/s, the arm's start velocity; every estimator starts from 0


def wrist(slope: float) -> ArmModel:
    """Return the wrist with friction slope ``slope`` at rest: viscous plus a Coulomb part."""
    arm = ArmModel.from_urdf_string(WRIST)
    arm.set_friction([VISCOUS], [(slope - VISCOUS) * COULOMB_VELOCITY], [COULOMB_VELOCITY])
    return arm


def estimation_errors(arm: ArmModel, estimator, rate: float) -> np.ndarray:
    """Return the estimate's error (rad/s) at each sample of the wrist under a sine effort."""
    plant = Plant(arm, np.zeros(1), np.array([V0]), PHYSICS_RATE)
    every = int(round(PHYSICS_RATE / rate))
    errors = []
    for k in range(int(DURATION * PHYSICS_RATE)):
        t = k / PHYSICS_RATE
        tau = np.array([0.3 * np.sin(3.0 * np.pi * t) + 0.2 * np.sin(0.8 * np.pi * t)])  # N m
        if k % every == 0:
            errors.append(estimator.update(t, plant.q.copy(), tau)[0] - plant.v[0])
        plant.step(tau)
    return np.array(errors)


@functools.lru_cache(maxsize=None)
def differentiation_error(slope: float, rate: float) -> float:
    """Return filtered differentiation's error RMS (rad/s) over the run's second half."""
    arm = wrist(slope)
    errors = estimation_errors(arm, make_estimator('filtered_diff', arm), rate)
    return float(np.sqrt(np.mean(errors[len(errors) // 2:] ** 2)))


@pytest.mark.parametrize('rate', [70.0, 100.0, 150.0])
@pytest.mark.parametrize('slope', [VISCOUS, 5.0])
@pytest.mark.parametrize('name', ['observer', 'full_order', 'model_kf'])
def test_a_stiff_wrist_is_accepted_stable_and_converges(name, slope, rate):
    arm = wrist(slope)
    assert (slope / 0.0013) / rate > 2.5                    # friction/inertia past 2 / Delta
    est = make_estimator(name, arm, period=1.0 / rate)      # accepted: no friction check
    errors = estimation_errors(arm, est, rate)
    assert np.all(np.isfinite(errors))
    assert np.max(np.abs(errors)) <= V0 * 1.01              # stable: never above the start error
    late = float(np.sqrt(np.mean(errors[len(errors) // 2:] ** 2)))
    baseline = differentiation_error(slope, rate)
    print(f'{name} slope {slope} at {rate:g} Hz: late RMS {late:.3g} rad/s, '
          f'filtered_diff {baseline:.3g}')
    # converged, with the exact model, to a fraction of what differentiation gives
    assert late < 0.25 * baseline


def test_the_explicit_law_diverges_on_the_same_wrist():
    # eq. (5) as printed, on the stiffest case: what the implicit friction step replaces
    arm = wrist(5.0)
    rate = 70.0
    plant = Plant(arm, np.zeros(1), np.array([V0]), PHYSICS_RATE)
    every = int(round(PHYSICS_RATE / rate))
    x, q_prev, worst = np.zeros(1), None, 0.0
    k_gain = np.array([20.0])
    for k in range(int(0.3 * PHYSICS_RATE)):
        tau = np.array([0.3])
        if k % every == 0:
            q = plant.q.copy()
            if q_prev is not None:
                psi = arm.psi(q_prev, x, tau)
                x = x + k_gain * (q - q_prev) + (1.0 / rate) * (psi - k_gain * x)
            q_prev = q
            worst = max(worst, float(np.abs(x - plant.v)[0]))
        plant.step(tau)
    assert not worst < 10.0 * V0          # diverged (or NaN)


def test_the_sigmoid_friction_its_slope_and_its_bound():
    arm = wrist(VISCOUS)
    arm.set_sigmoid_friction([0.30301], [17.133], [-0.021047])   # Gaz et al.'s joint 6
    v = np.linspace(-1.0, 1.0, 2001)
    f = np.array([arm.friction(np.array([x]))[0] for x in v])
    assert arm.friction(np.zeros(1))[0] == pytest.approx(0.0, abs=1e-15)   # zero at rest
    numeric = np.gradient(f, v)
    exact = np.array([arm.friction_derivative(np.array([x]))[0] for x in v])
    np.testing.assert_allclose(numeric[1:-1], exact[1:-1], rtol=0, atol=2e-4)
    assert np.max(exact) <= arm.friction_slope()[0] + 1e-12            # the bound holds
    assert np.max(exact) == pytest.approx(arm.friction_slope()[0], rel=1e-4)
    assert not arm.linear_friction


def test_the_published_panda_friction_is_for_the_panda_only():
    # the gaz_friction case builds on a Panda; on another arm it is refused in one line
    with pytest.raises(ModelError, match='published friction gaz_panda: for joints panda_joint1'):
        published_friction(wrist(VISCOUS), 'gaz_panda')


def stribeck_wrist() -> ArmModel:
    """Return the wrist with a sharp Coulomb friction (v_s = 1 mrad/s) and a Stribeck excess."""
    arm = ArmModel.from_urdf_string(WRIST)
    arm.set_friction([VISCOUS], [0.3], [1e-3])
    arm.set_stribeck_friction([0.2], [0.05])
    return arm


def naive_derivative(arm: ArmModel, v: np.ndarray) -> np.ndarray:
    """Return f'(v) in the textbook form, 1 / cosh^2 and exp(-x^2) (N m s/rad)."""
    vs, (fe, vst) = arm.coulomb_velocity, arm.stribeck
    sech2 = 1.0 / np.cosh(v / vs) ** 2
    return (arm.F + arm.coulomb / vs * sech2
            + fe * np.exp(-(v / vst) ** 2) * (sech2 / vs - 2.0 * v / vst ** 2 * np.tanh(v / vs)))


@pytest.mark.parametrize('ratio', [1e3, -1e3, 1e6])
def test_the_friction_and_its_derivative_far_from_rest_raise_and_warn_nothing(ratio):
    # |v| / v_s = 1e3: 1 / cosh(v / v_s)^2 overflows there (cosh past 710)
    arm = stribeck_wrist()
    v = np.array([ratio * arm.coulomb_velocity[0]])
    with warnings.catch_warnings():
        warnings.simplefilter('error')
        with np.errstate(all='raise'):
            d = arm.friction_derivative(v)
            f = arm.friction(v)
    # sech^2 is below 1e-260 and exp(-(v / v_st)^2) below 1e-173: the viscous slope is left
    assert d[0] == pytest.approx(VISCOUS, rel=1e-15)
    assert f[0] == pytest.approx(VISCOUS * v[0] + 0.3 * np.sign(v[0]), rel=1e-15)


def test_the_friction_derivative_equals_the_textbook_form_near_rest():
    x = np.linspace(-20.0, 20.0, 4001)        # v / v_s, where 1 / cosh^2 is fine
    # each form is a handful of float64 roundings (1.1e-16 relative each) of the same value,
    # exp and cosh correctly rounded within an ulp: they agree within ~9 ulp, 2e-15
    np.testing.assert_allclose(sech2(x), 1.0 / np.cosh(x) ** 2, rtol=2e-15, atol=0)
    np.testing.assert_allclose(gaussian(x), np.exp(-x ** 2), rtol=2e-15, atol=0)
    arm = stribeck_wrist()
    v = x * arm.coulomb_velocity[0]
    exact = np.array([arm.friction_derivative(np.array([y]))[0] for y in v])
    naive = np.array([naive_derivative(arm, np.array([y]))[0] for y in v])
    # the terms cancel where f' crosses 0: compared against the size of its largest term,
    # F_c / v_s = 300 N m s/rad, at the same 2e-15
    np.testing.assert_allclose(exact, naive, rtol=0, atol=2e-15 * 300.0)
