"""The computed-torque tracking controller of eq. (6), fed by any velocity estimate."""

from typing import Optional, Sequence, Tuple

import numpy as np

from .model import ArmModel, per_joint
from .validation import all_true, any_true


class NonFiniteEffort(ValueError):
    """An effort command with a NaN or an infinity: it must not reach the arm."""


def limit_effort(tau: np.ndarray, limit: np.ndarray) -> np.ndarray:
    """
    Clamp ``tau`` to [-limit, limit] after rejecting non-finite values.

    (``max(-L, min(L, nan))`` would be +L: a NaN must be refused, not clamped.)

    :param tau: effort per joint (N m)
    :param limit: the effort limit per joint (N m), > 0; a non-positive or non-finite limit
        means no limit
    :raises NonFiniteEffort: when any value of ``tau`` is NaN or infinite
    """
    return _clamp(tau, usable_limit(limit))


#: a command beyond the effort limit by more than this share is absurd: refused (by the sim arm
#: and the estimation pipeline alike), not clamped. The package's controller never sends more
#: than the limit (it clamps its own output), so such a value is no saturating controller's but
#: a fault, and clamped it would be full torque for as long as it holds; within the share
#: (another controller's rounding of the limits) it is clamped
ABSURD_EFFORT_SHARE = 0.01


def beyond_limit(tau: np.ndarray, limit: np.ndarray) -> np.ndarray:
    """
    Return per joint whether ``|tau|`` exceeds its limit by more than ABSURD_EFFORT_SHARE.

    :param tau: effort per joint (N m), finite
    :param limit: the effort limit per joint (N m); a non-positive or non-finite one is none
    """
    return np.abs(tau) > usable_limit(limit) * (1.0 + ABSURD_EFFORT_SHARE)


def usable_limit(limit: np.ndarray) -> np.ndarray:
    """Return the effort limit (N m) with a non-positive or non-finite one as no limit (inf)."""
    return np.where((limit > 0) & np.isfinite(limit), limit, np.inf)


def _clamp(tau: np.ndarray, lim: np.ndarray) -> np.ndarray:
    # limit_effort with the limit already through usable_limit
    tau = np.asarray(tau, dtype=float)
    if not all_true(np.isfinite(tau)):
        raise NonFiniteEffort(f'non-finite effort {tau.tolist()}')
    # np.clip's result for finite values, without its Python-level dispatch (per command)
    return np.minimum(np.maximum(tau, -lim), lim)


def hold_lead(control_rate: float, on: bool) -> float:
    """
    Return how far ahead (s) eq. (6) is evaluated: half a control period with hold compensation.

    A command is held for one control period; the middle of that hold is where its torque acts
    on average. Without compensation (the paper's eq. 6): 0.
    """
    return 0.5 / float(control_rate) if on else 0.0


#: the longest extrapolation of hold compensation, in sample periods past the lead: a
#: measurement older than that (samples lost) is not carried further on its estimate
MAX_EXTRAPOLATED_SAMPLES = 2.0


def extrapolated_state(q: np.ndarray, v: np.ndarray, a: np.ndarray, span: float,
                       max_span: float = float('inf')) -> Tuple[np.ndarray, np.ndarray]:
    """
    Return the measured position and velocity estimate carried ``span`` seconds ahead.

    Hold compensation feeds eq. (6) the state at the middle of the command's hold: by then the
    latest measurement and its estimate are ``span`` = their age + :func:`hold_lead` old. The
    acceleration over that span is the desired one, ``a`` (noise-free; the arm's while it
    tracks): q + v span + a span^2 / 2, v + a span.

    :param max_span: s, ``span`` is cut to this (lost samples: no guess beyond it)
    """
    span = min(max(span, 0.0), max_span)
    return q + v * span + (0.5 * span * span) * a, v + a * span


def eq6_inputs(sample, t: float, lead: float, q: np.ndarray, v: np.ndarray, t_meas: float,
               max_span: float) -> tuple:
    """
    Return (t_d, q_d, q_d', q_d'', q, v): what eq. (6) is evaluated on at tick ``t``.

    With hold compensation (``lead`` > 0) the desired state at t_d = t + lead and the
    measurement ``q`` (received at ``t_meas``) and its velocity ``v`` carried there by
    :func:`extrapolated_state`; without (``lead`` 0) the desired state at ``t`` and ``q``, ``v``
    as they are. The one step the controller node's watchdog and the offline loop share.

    :param sample: ``sample(t) -> (q_d, q_d', q_d'')`` of the desired trajectory
    """
    t_des = t + lead
    qd, vd, ad = sample(t_des)
    if lead:
        q, v = extrapolated_state(q, v, ad, t_des - t_meas, max_span)
    return t_des, qd, vd, ad, q, v


def max_extrapolation(lead: float, sample_period: float) -> float:
    """Return the longest span (s) of :func:`extrapolated_state` for ``lead`` and the sensor."""
    return lead + MAX_EXTRAPOLATED_SAMPLES * sample_period


#: the disturbance feed-forward's default cap, as a share of each joint's effort limit
DISTURBANCE_LIMIT_SHARE = 0.2


def disturbance_limit(effort_limit: np.ndarray, share: float = DISTURBANCE_LIMIT_SHARE
                      ) -> np.ndarray:
    """Return the cap (N m per joint) of the disturbance feed-forward: ``share`` x the limit."""
    return share * usable_limit(np.asarray(effort_limit, dtype=float))


class ComputedTorqueController:
    """
    The computed-torque controller of eq. (6).

        tau = H(q) q_d'' + C(q, v) q_d' + F q_d' + g(q) - K_d (v - q_d') - K_p (q - q_d) - d^

    with q the measured position and v the velocity estimate (observer or baseline). d^ is
    the disturbance feed-forward: the model error torque that an estimator with a disturbance
    state (``model_kf``) estimates, entering the arm as H v' + C v + F v + g = tau + d; it is
    0 (eq. 6 as written) unless given, and limited to ``disturbance_limit`` per joint.
    """

    def __init__(self, model: ArmModel, kp: Sequence[float], kd: Sequence[float],
                 max_disturbance: Optional[Sequence[float]] = None):
        """
        Create the controller.

        :param model: the arm
        :param kp: K_p per joint or one for all (N m/rad), > 0
        :param kd: K_d per joint or one for all (N m s/rad), >= 0
        :param max_disturbance: N m per joint or one for all, >= 0: the cap of the disturbance
            feed-forward (default :func:`disturbance_limit` of the URDF effort limits)
        """
        self.model = model.fork()
        self.kp = per_joint(kp, model.joint_names, 'kp')
        self.kd = per_joint(kd, model.joint_names, 'kd')
        if np.any(self.kp <= 0):
            raise ValueError('kp: must be > 0')
        if np.any(self.kd < 0):
            raise ValueError('kd: must be >= 0')
        self._limit = usable_limit(self.model.effort_limit)  # N m, made once
        self.max_disturbance = (disturbance_limit(self.model.effort_limit)
                                if max_disturbance is None else
                                per_joint(max_disturbance, model.joint_names, 'max_disturbance'))
        if not all_true(self.max_disturbance >= 0.0):   # NaN fails too
            raise ValueError('max_disturbance: must be >= 0')

    def feedforward(self, q: np.ndarray, v: np.ndarray, qd: np.ndarray, qd_dot: np.ndarray,
                    qd_ddot: np.ndarray) -> np.ndarray:
        """
        Return H(q) q_d'' + C(q, v) q_d' + F q_d' + g(q) (N m); g(q) at rest.

        A model in water (``model_water``) adds the drag at q_d' beside F q_d' (its H, C and
        g carry the added mass and the buoyancy).
        """
        m = self.model
        if not (any_true(qd_dot != 0.0) or any_true(qd_ddot != 0.0)):
            # a trajectory at rest (before and after the move): the other terms are zeros
            return m.gravity(q)
        tau = (m.inertia(q) @ qd_ddot + m.coriolis(q, v) @ qd_dot + m.friction(qd_dot)
               + m.gravity(q))
        if m.water is not None:
            tau = tau - m.water_drag(q, qd_dot)
        return tau

    def compute(self, q: np.ndarray, v: np.ndarray, qd: np.ndarray, qd_dot: np.ndarray,
                qd_ddot: np.ndarray, disturbance: Optional[np.ndarray] = None
                ) -> Tuple[np.ndarray, np.ndarray]:
        """
        Return the limited effort command and its feed-forward part (both N m).

        :param disturbance: N m per joint, the estimated model error d^ to cancel (None: eq. 6
            as written); limited to ``max_disturbance``, and part of the returned feed-forward
        :raises NonFiniteEffort: when the command is not finite (nothing must be sent then)
        """
        ff = self.feedforward(q, v, qd, qd_dot, qd_ddot)
        if disturbance is not None:
            cap = self.max_disturbance
            ff = ff - np.minimum(np.maximum(disturbance, -cap), cap)   # a NaN stays: refused
        tau = ff - self.kd * (v - qd_dot) - self.kp * (q - qd)
        return _clamp(tau, self._limit), ff
