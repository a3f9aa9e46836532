"""
The delay margin of the live loop: eq. (6) sampled, with the velocity estimator inside it.

The loop, per joint, around rest (computed torque cancels gravity and the coupling; the joint
sees its effective inertia m = 1 / (H^-1)_jj and its friction slope f):

- the potentiometer samples q every ``sample_period``; the estimator updates on each sample
  (its own discrete law, below) and the controller takes that sample and estimate;
- the controller ticks at ``control_rate`` and computes u = -K_p q_s - K_d v_s from the latest
  sample q_s and estimate v_s (the measurement's age, up to one sample period, comes out of the
  two clocks);
- the command reaches the arm ``transport`` s later (the middleware's hops) plus any extra
  delay, and is held until the next one arrives (zero-order hold);
- the plant m v' + f v = u is integrated exactly between events.

The loop is periodic over the two clocks' common period; its one-period map is linear, and
the loop is stable when that map's spectral radius is below 1. The delay margin is the largest
extra command delay that keeps it so (:func:`delay_margin`). The estimators' laws are those of
:mod:`manip_observer.estimators` on this plant: the reduced-order observer (with the exact
model), filtered differentiation, and the steady-state kinematic Kalman filter. The other
estimators have no linear law here (:data:`LINEAR_ESTIMATORS`).
"""

from dataclasses import dataclass
import math
from typing import Optional, Sequence, Tuple

import numpy as np
from scipy.linalg import expm

from ..core.model import ArmModel
from ..core.safety import SafetyError
from ..core.sensor import NOMINAL_NOISE_STDDEV_DEG
from ..estimators.kalman import steady_state_gain, transition

#: the estimators whose discrete law the margin models
LINEAR_ESTIMATORS = ('observer', 'filtered_diff', 'kalman')
#: s, the finest time step of the model; delays are whole multiples of it
TIME_STEP = 1.0 / 1500.0
#: s, the longest extra delay searched for
MAX_SEARCHED_DELAY = 0.12
#: s, the nominal transport from a sample to its command at the arm (two middleware hops)
NOMINAL_TRANSPORT = 0.002
#: s, the default extra delay the live loop must take twice over (the parameter
#: max_loop_delay): the 99th percentile of sample -> estimate on an idle 2-core machine is
#: below it (docs/performance.md)
MAX_LOOP_DELAY = 0.015


@dataclass(frozen=True)
class Joint:
    """One joint's loop: inertia (kg m^2), friction slope (N m s/rad), gains of eq. (6)."""

    inertia: float
    friction: float
    kp: float
    kd: float


@dataclass(frozen=True)
class Estimator:
    """An estimator's law on one joint: its name, its gain (1/s, or S for kalman), sigma (rad)."""

    name: str
    gain: float
    sigma: float = math.radians(NOMINAL_NOISE_STDDEV_DEG)


def _steps(period: float) -> int:
    steps = period / TIME_STEP
    if abs(steps - round(steps)) > 1e-6 * steps or round(steps) < 1:
        raise ValueError(f'{period:g} s is not a whole multiple of {TIME_STEP:g} s')
    return int(round(steps))


def _common_steps(a: int, b: int) -> int:
    return a * b // math.gcd(a, b)


def loop_radius(joint: Joint, est: Estimator, sample_period: float, control_rate: float,
                delay: float) -> float:
    """
    Return the spectral radius of the loop's one-period map at a command delay of ``delay`` s.

    :param joint: the joint's plant and gains
    :param est: the estimator in the loop
    :param sample_period: s, the potentiometer's sample interval
    :param control_rate: Hz
    :param delay: s from a control tick to the arm (transport and any extra)
    """
    ns = _steps(sample_period)
    nc = _steps(1.0 / control_rate)
    nd = int(round(delay / TIME_STEP))
    period = _common_steps(ns, nc)
    m, f = joint.inertia, joint.friction
    ts = ns * TIME_STEP
    # state: e, v, applied u, integral of u since the last sample, q_s, v_s, command register,
    # the estimator's states, then the delay line (oldest first)
    if est.name == 'observer':
        n_est = 2      # x^, q of the previous sample
    elif est.name == 'filtered_diff':
        n_est = 1      # q_f
    elif est.name == 'kalman':
        n_est = 3      # q^, v^, a^
        a_k = transition(ts)
        l_k = steady_state_gain(ts, est.gain, est.sigma)
    else:
        raise ValueError(f'{est.name}: no linear law (known: {", ".join(LINEAR_ESTIMATORS)})')
    E, V, U, ACC, QS, VS, C = range(7)
    X0 = 7
    D0 = X0 + n_est
    size = D0 + nd
    # exact plant step over TIME_STEP with u held
    cont = np.array([[0.0, 1.0, 0.0], [0.0, -f / m, 1.0 / m], [0.0, 0.0, 0.0]])
    step = expm(cont * TIME_STEP)
    phi, gamma = step[:2, :2], step[:2, 2]
    x = np.eye(size)
    for k in range(period):
        if k % ns == 0:
            q = x[E].copy()
            u_avg = x[ACC] / ts
            if est.name == 'observer':
                xh, qp = x[X0].copy(), x[X0 + 1].copy()
                psi = (u_avg - f * xh) / m
                x[X0] = xh + est.gain * (q - qp) + ts * (psi - est.gain * xh)
                x[X0 + 1] = q
                v_hat = x[X0]
            elif est.name == 'filtered_diff':
                qf = x[X0].copy()
                v_hat = est.gain * (q - qf)
                x[X0] = qf + est.gain * ts * (q - qf)
            else:
                pred = a_k @ x[X0:X0 + 3]
                x[X0:X0 + 3] = pred + np.outer(l_k, q - pred[0])
                v_hat = x[X0 + 1]
            x[ACC] = 0.0
            x[QS] = q
            x[VS] = v_hat
        if k % nc == 0:
            x[C] = -joint.kp * x[QS] - joint.kd * x[VS]
        if nd:
            u = x[D0].copy()
            x[D0:size - 1] = x[D0 + 1:size].copy()
            x[size - 1] = x[C]
        else:
            u = x[C].copy()
        x[U] = u
        ev = phi @ x[[E, V]] + np.outer(gamma, u)
        x[E], x[V] = ev[0], ev[1]
        x[ACC] = x[ACC] + u * TIME_STEP
    return float(np.abs(np.linalg.eigvals(x)).max())


def delay_margin(joint: Joint, est: Estimator, sample_period: float, control_rate: float,
                 transport: float = NOMINAL_TRANSPORT) -> float:
    """
    Return the extra command delay (s) beyond ``transport`` at which the loop goes unstable.

    0 when it is unstable already; :data:`MAX_SEARCHED_DELAY` when it holds that long.
    """
    def stable(extra: float) -> bool:
        return loop_radius(joint, est, sample_period, control_rate, transport + extra) < 1.0

    if not stable(0.0):
        return 0.0
    if stable(MAX_SEARCHED_DELAY):
        return MAX_SEARCHED_DELAY
    lo, hi = 0, int(round(MAX_SEARCHED_DELAY / TIME_STEP))
    while hi - lo > 1:     # stable at lo steps, unstable at hi
        mid = (lo + hi) // 2
        if stable(mid * TIME_STEP):
            lo = mid
        else:
            hi = mid
    return lo * TIME_STEP


def joints_of(arm: ArmModel, kp: Sequence[float], kd: Sequence[float],
              count: int = 16) -> Tuple[Joint, ...]:
    """
    Return each joint's loop at its lightest and heaviest effective inertia over the range.

    :param arm: the model (inertia, friction slope)
    :param kp: N m/rad per joint
    :param kd: N m s/rad per joint
    :param count: configurations sampled over the joint range
    """
    inv = np.array([np.diag(np.linalg.inv(arm.inertia(q))) for q in arm.configurations(count)])
    eff = 1.0 / inv
    f = arm.friction_slope()
    out = []
    for j in range(arm.nv):
        for m in (eff[:, j].min(), eff[:, j].max()):
            out.append(Joint(float(m), float(f[j]), float(kp[j]), float(kd[j])))
    return tuple(out)


def _loops(arm: ArmModel, kp: Sequence[float], kd: Sequence[float], estimator: str,
           gains: Sequence[float], sigma: float):
    """Yield (joint index, its loop, the estimator on it) at each joint's inertia extremes."""
    for i, joint in enumerate(joints_of(arm, kp, kd)):
        yield i // 2, joint, Estimator(estimator, float(gains[i // 2]), sigma)


def worst_margin(arm: ArmModel, kp: Sequence[float], kd: Sequence[float], estimator: str,
                 gains: Sequence[float], sample_period: float, control_rate: float,
                 sigma: float, transport: float = NOMINAL_TRANSPORT) -> Tuple[float, int]:
    """
    Return the smallest delay margin over the joints (s) and the joint it is on.

    :param arm: the model
    :param kp: N m/rad per joint
    :param kd: N m s/rad per joint
    :param estimator: one of :data:`LINEAR_ESTIMATORS`
    :param gains: the estimator's gain per joint
    :param sample_period: s
    :param control_rate: Hz
    :param sigma: rad, the sensor's sigma (the Kalman filter's R)
    :param transport: s, the nominal transport
    """
    worst, where = math.inf, 0
    for j, joint, est in _loops(arm, kp, kd, estimator, gains, sigma):
        margin = delay_margin(joint, est, sample_period, control_rate, transport)
        if margin < worst:
            worst, where = margin, j
    return worst, where


def _short_loop(arm: ArmModel, kp: Sequence[float], kd: Sequence[float], estimator: str,
                gains: Sequence[float], sample_period: float, control_rate: float,
                sigma: float, extras: Sequence[float]) -> Optional[Tuple[str, float]]:
    """
    Return (joint, its delay margin) of the first loop unstable at one of ``extras``, or None.

    ``extras`` are extra command delays (s) beyond the nominal transport; the margin's search
    runs only for the message, on a loop that fails.
    """
    for j, joint, est in _loops(arm, kp, kd, estimator, gains, sigma):
        if all(loop_radius(joint, est, sample_period, control_rate,
                           NOMINAL_TRANSPORT + extra) < 1.0 for extra in extras):
            continue
        return arm.joint_names[j], delay_margin(joint, est, sample_period, control_rate)
    return None


def check_delay_margin(what: str, arm: ArmModel, kp: Sequence[float], kd: Sequence[float],
                       estimator: str, gains: Sequence[float], sample_period: float,
                       control_rate: float, sigma: float, max_loop_delay: float) -> None:
    """
    Refuse gains whose loop cannot take 2 x ``max_loop_delay`` of extra delay.

    :param what: the loop, for the message (e.g. ``'observer gains [20, 30]'``)
    :param arm: the model
    :param kp: N m/rad per joint
    :param kd: N m s/rad per joint
    :param estimator: one of :data:`LINEAR_ESTIMATORS`
    :param gains: the estimator's gain per joint
    :param sample_period: s
    :param control_rate: Hz
    :param sigma: rad, the sensor's sigma
    :param max_loop_delay: s, the extra delay the loop must take twice over; 0: not checked
    :raises SafetyError: with the margin, the joint and what to change
    """
    if max_loop_delay <= 0.0:
        return
    need = 2.0 * max_loop_delay
    # stable with no extra delay and with twice the budget
    short = _short_loop(arm, kp, kd, estimator, gains, sample_period, control_rate, sigma,
                        (0.0, need))
    if short is not None:
        joint, margin = short
        raise SafetyError(
            f'{what} with kp {list(map(float, kp))}, kd {list(map(float, kd))}: the loop takes '
            f'{margin * 1e3:.1f} ms of extra delay on joint {joint}, less than '
            f'2 x max_loop_delay ({need * 1e3:g} ms); lower kp and kd, or raise the '
            "estimator's gain (a lower one lags more)")


def check_input_timeout(what: str, arm: ArmModel, kp: Sequence[float], kd: Sequence[float],
                        estimator: str, gains: Sequence[float], sample_period: float,
                        control_rate: float, sigma: float, input_timeout: float) -> None:
    """
    Refuse an ``input_timeout`` longer than the extra delay the loop takes.

    An input is used until it is ``input_timeout`` old: until then the loop runs on late
    data, a delay of up to that long, and must stay stable through it.

    :param what: the loop, for the message
    :param arm: the model
    :param kp: N m/rad per joint
    :param kd: N m s/rad per joint
    :param estimator: one of :data:`LINEAR_ESTIMATORS`
    :param gains: the estimator's gain per joint
    :param sample_period: s
    :param control_rate: Hz
    :param sigma: rad, the sensor's sigma
    :param input_timeout: s
    :raises SafetyError: with the margin, the joint and what to change
    """
    short = _short_loop(arm, kp, kd, estimator, gains, sample_period, control_rate, sigma,
                        (input_timeout,))
    if short is not None:
        joint, margin = short
        raise SafetyError(
            f'input_timeout {input_timeout:g} s: {what} with kp {list(map(float, kp))}, kd '
            f'{list(map(float, kd))} takes {margin * 1e3:.1f} ms of extra delay on joint '
            f'{joint}; lower input_timeout to at most that, or lower kp and kd')
