"""
Safe gains and set-points, not only finite ones: the checks every executable shares.

- An estimator's rate times the sample interval stays at or below 1 (:data:`MAX_RATE_PERIOD`)
  with the worst friction damping H^-1 F over the joint range: the error then decays without
  alternating sign, and its noise stays within sqrt(2) of K sigma.
- The noise torque that K_d makes of an estimate's noise, 3 K_d sigma_v, stays below half the
  effort limit (:data:`NOISE_TORQUE_FRACTION`).
- K_p and K_d keep the sampled closed loop of eq. (6) stable at the control rate.
- Goal and initial positions lie inside the URDF limits.

Each check raises :class:`SafetyError` (a :class:`~manip_observer.core.model.ModelError`) with one
line naming the value, what it would do and what to change.
"""

from typing import Optional, Sequence

import numpy as np
from scipy.linalg import expm

from .blas import one_blas_thread
from .model import ArmModel, ModelError


#: an estimator's (K + H^-1 F) Delta must not exceed this
MAX_RATE_PERIOD = 1.0


#: the predicted noise torque, NOISE_TORQUE_SIGMAS K_d sigma_v, must stay below this share of
#: the effort limit
NOISE_TORQUE_FRACTION = 0.5
NOISE_TORQUE_SIGMAS = 3.0


#: configurations over the joint range at which the worst cases are taken
CHECK_CONFIGURATIONS = 64


class SafetyError(ModelError):
    """A gain or set-point that is finite but unsafe; the message is one line."""


def worst_damping_rate(arm: ArmModel, count: int = CHECK_CONFIGURATIONS) -> np.ndarray:
    """
    Return, per joint, the largest |(H^-1(q) F)_jj| over the joint range (1/s).

    F is the friction's damping slope (viscous, plus a smooth Coulomb friction's slope at rest
    when the model has one). The observer's error decays at K + H^-1 F.

    :param arm: the model
    :param count: configurations sampled over the joint range (q = 0 among them)
    """
    slope = np.diag(arm.friction_slope())
    worst = np.zeros(arm.nv)
    for q in arm.configurations(count):
        worst = np.maximum(worst, np.abs(np.diag(np.linalg.solve(arm.inertia(q), slope))))
    return worst


def worst_friction_rate(arm: ArmModel, count: int = CHECK_CONFIGURATIONS) -> float:
    """
    Return the largest eigenvalue of H^-1(q) D over the joint range (1/s), D the friction slope.

    D = diag(f') with f' the friction's largest slope per joint (``friction_slope``). H^-1 D
    couples the joints, so this is the whole arm's fastest friction damping, not a joint's:
    the explicit friction step diverges where Delta times it reaches 2. Its eigenvalues are
    those of the symmetric D^1/2 H^-1 D^1/2, real and >= 0.

    :param arm: the model
    :param count: configurations sampled over the joint range (q = 0 among them)
    """
    root = np.sqrt(arm.friction_slope())
    if not np.any(root > 0.0):
        return 0.0
    worst = 0.0
    for q in arm.configurations(count):
        m = root[:, None] * np.linalg.inv(arm.inertia(q)) * root[None, :]
        worst = max(worst, float(np.linalg.eigvalsh(m)[-1]))
    return worst


def check_rate(what: str, arm: ArmModel, rate: np.ndarray, period: float) -> None:
    """
    Refuse a per-joint rate (1/s) whose product with ``period`` exceeds :data:`MAX_RATE_PERIOD`.

    :param what: the parameter, for the message (e.g. ``'observer gains'``)
    :param arm: the model (for joint names)
    :param rate: 1/s per joint, the discrete law's rate (e.g. K + worst H^-1 F)
    :param period: the sample interval (s)
    :raises SafetyError: naming the worst joint and the largest gain that would pass
    """
    product = np.asarray(rate, dtype=float) * period
    j = int(np.argmax(product))
    if product[j] > MAX_RATE_PERIOD:
        raise SafetyError(
            f'{what}: rate x sample_period = {product[j]:.4g} > {MAX_RATE_PERIOD:g} on joint '
            f'{arm.joint_names[j]} at sample_period {period:.4g} s; keep the rate below '
            f'{MAX_RATE_PERIOD / period:.4g} 1/s')


def noise_torque(kd: np.ndarray, sigma_v: np.ndarray) -> np.ndarray:
    """Return the predicted noise torque 3 K_d sigma_v per joint (N m)."""
    return NOISE_TORQUE_SIGMAS * np.asarray(kd, dtype=float) * np.asarray(sigma_v, dtype=float)


def check_noise_torque(what: str, arm: ArmModel, kd: np.ndarray, sigma_v: np.ndarray) -> None:
    """
    Refuse a gain set whose noise torque 3 K_d sigma_v exceeds half the effort limit.

    :param what: the gain set, for the message
    :param arm: the model (effort limits; a joint without a limit is not checked)
    :param kd: N m s/rad per joint, K_d of eq. (6)
    :param sigma_v: rad/s per joint, the estimate's noise standard deviation
    :raises SafetyError: naming the joint, the torque and the limit
    """
    tau = noise_torque(kd, sigma_v)
    limit = np.where(arm.effort_limit > 0, arm.effort_limit, np.inf) * NOISE_TORQUE_FRACTION
    bad = np.flatnonzero(tau > limit)
    if bad.size:
        j = int(bad[0])
        raise SafetyError(
            f'{what}: predicted noise torque 3 K_d sigma_v = {tau[j]:.3g} N m on joint '
            f'{arm.joint_names[j]} (K_d {kd[j]:g}, sigma_v {sigma_v[j]:.3g} rad/s) exceeds half '
            f'its effort limit ({limit[j]:.3g} N m); lower the gain or K_d')


def check_estimate_noise(arm: ArmModel, estimator, kd: np.ndarray, noise_stddev: float,
                         period: float) -> None:
    """
    Refuse an estimator whose noise, through K_d, exceeds half the effort limit.

    :param arm: the model
    :param estimator: a :class:`~manip_observer.estimators.VelocityEstimator` (its gains and
        ``noise_gain``)
    :param kd: N m s/rad per joint
    :param noise_stddev: rad, the sensor's sigma
    :param period: s, the sample interval
    :raises SafetyError: see :func:`check_noise_torque`
    """
    sigma_v = estimator.noise_gain(period) * noise_stddev
    check_noise_torque(f'{estimator.name} gains {estimator.gains.tolist()} with kd', arm,
                       np.asarray(kd, dtype=float), sigma_v)


def closed_loop_radius(arm: ArmModel, kp: np.ndarray, kd: np.ndarray, control_rate: float,
                       q: np.ndarray) -> float:
    """
    Return the spectral radius of eq. (6)'s error dynamics sampled at ``control_rate``.

    Around a configuration q the tracking error e = q - q_d obeys H e'' + F e' = u with
    u = -K_p e - K_d e' computed from the sampled state and held (zero-order) over one control
    period; the exact discretisation of that loop is stable when the radius is below 1.

    :param arm: the model
    :param kp: N m/rad per joint
    :param kd: N m s/rad per joint
    :param control_rate: Hz
    :param q: rad, the configuration
    """
    return float(closed_loop_radii(arm, kp, kd, control_rate, np.asarray(q)[None])[0])


def closed_loop_radii(arm: ArmModel, kp: np.ndarray, kd: np.ndarray, control_rate: float,
                      qs: np.ndarray) -> np.ndarray:
    """
    Return :func:`closed_loop_radius` at each configuration of ``qs`` (rad, one per row).

    All configurations in one stacked ``expm`` and ``eigvals`` (one call each, not one per
    configuration).
    """
    n = arm.nv
    count = len(qs)
    h_inv = np.linalg.inv(np.array([arm.inertia(q) for q in qs]))
    aug = np.zeros((count, 3 * n, 3 * n))
    aug[:, :n, n:2 * n] = np.eye(n)
    aug[:, n:2 * n, n:2 * n] = -h_inv @ np.diag(arm.friction_slope())
    aug[:, n:2 * n, 2 * n:] = h_inv
    e = expm(aug / control_rate)
    phi, gamma = e[:, :2 * n, :2 * n], e[:, :2 * n, 2 * n:]
    k = np.hstack([np.diag(kp), np.diag(kd)])
    radii = np.full(count, np.inf)
    with np.errstate(over='ignore', invalid='ignore'):
        closed = phi - gamma @ k
        finite = np.isfinite(closed).all(axis=(1, 2))
        if finite.any():
            radii[finite] = np.abs(np.linalg.eigvals(closed[finite])).max(axis=1)
    return radii


def check_pd_gains(arm: ArmModel, kp: Sequence[float], kd: Sequence[float],
                   control_rate: float, count: int = CHECK_CONFIGURATIONS) -> None:
    """
    Refuse K_p, K_d that make the sampled loop of eq. (6) unstable anywhere in the joint range.

    :param arm: the model
    :param kp: N m/rad per joint, > 0
    :param kd: N m s/rad per joint, >= 0
    :param control_rate: Hz
    :param count: configurations checked
    :raises SafetyError: with the radius and the configuration
    """
    kp = np.asarray(kp, dtype=float)
    kd = np.asarray(kd, dtype=float)
    qs = arm.configurations(count)
    with one_blas_thread():  # small matrices: threaded OpenBLAS only slows them
        radii = closed_loop_radii(arm, kp, kd, control_rate, qs)
    for q, radius in zip(qs, radii):
        if not radius < 1.0:
            raise SafetyError(
                f'kp {kp.tolist()}, kd {kd.tolist()}: the sampled closed loop at '
                f'{control_rate:g} Hz is unstable (spectral radius {radius:.3g} >= 1 at q = '
                f'{np.round(q, 3).tolist()}); lower the gains or raise control_rate')


def check_within_limits(what: str, arm: ArmModel, q: np.ndarray,
                        margin: float = 0.0) -> None:
    """
    Refuse positions outside the URDF limits (by more than ``margin``).

    :param what: the parameter, for the message (e.g. ``'goal_position'``)
    :param arm: the model
    :param q: rad per joint
    :param margin: rad
    :raises SafetyError: naming the joint, the value and its range
    """
    q = np.asarray(q, dtype=float)
    outside = (q < arm.lower_limit - margin) | (q > arm.upper_limit + margin)
    if np.any(outside):
        j = int(np.flatnonzero(outside)[0])
        raise SafetyError(
            f'{what}: {q[j]:g} rad on joint {arm.joint_names[j]} is outside its URDF limits '
            f'[{arm.lower_limit[j]:g}, {arm.upper_limit[j]:g}]')


def acceleration_limit(arm: ArmModel, q: Optional[np.ndarray] = None,
                       share: float = 0.5) -> np.ndarray:
    """
    Return an acceleration bound per joint (rad/s^2): ``share`` of the effort limit over H_jj.

    Used to time-scale re-plans and stops so that they leave the rest of the effort for
    gravity and feedback. A joint without an effort limit gets 10 rad/s^2.

    :param arm: the model
    :param q: rad, the configuration for H (default the middle of the range)
    :param share: the part of the effort limit given to acceleration
    """
    if q is None:
        q = arm.configurations(1)[0]
    h = np.diag(arm.inertia(q))
    limit = np.where(arm.effort_limit > 0, arm.effort_limit, np.nan)
    a = share * limit / h
    return np.where(np.isfinite(a) & (a > 0), a, 10.0)
