"""Fifth-order polynomial trajectories, one per joint: rest-to-rest moves, re-plans and stops."""

from typing import Optional, Tuple

import numpy as np

#: samples per trajectory when its peak velocity and acceleration are checked
_CHECK_SAMPLES = 101


class QuinticTrajectory:
    """
    q_d(t) from ``q_start`` to ``q_goal`` over [t0, t0 + duration], at rest at the end.

    The start may be moving (``v_start``, ``a_start``: a re-plan from the arm's state); by
    default it is at rest too, and with s = (t - t0) / T:
    q_d = q0 + (q1 - q0)(10 s^3 - 15 s^4 + 6 s^5). Held at q0 before t0 and at q1 after.
    """

    def __init__(self, q_start: np.ndarray, q_goal: np.ndarray, t0: float, duration: float,
                 v_start: Optional[np.ndarray] = None, a_start: Optional[np.ndarray] = None):
        """
        Create the move.

        :param q_start: rad per joint
        :param q_goal: rad per joint
        :param t0: start time (s)
        :param duration: move time T (s), > 0
        :param v_start: rad/s per joint at t0, default 0
        :param a_start: rad/s^2 per joint at t0, default 0
        """
        if not duration > 0.0:
            raise ValueError(f'trajectory duration: must be > 0 s, got {duration}')
        self.q_start = np.asarray(q_start, dtype=float)
        self.q_goal = np.asarray(q_goal, dtype=float)
        if self.q_start.shape != self.q_goal.shape:
            raise ValueError('trajectory: start and goal have different joint counts')
        zero = np.zeros_like(self.q_start)
        self.v_start = zero if v_start is None else np.asarray(v_start, dtype=float)
        self.a_start = zero if a_start is None else np.asarray(a_start, dtype=float)
        self.t0 = float(t0)
        self.duration = float(duration)
        T = self.duration
        h = self.q_goal - self.q_start
        v0, a0 = self.v_start, self.a_start
        # coefficients of q_d(t0 + tau) = sum c_k tau^k with q_d'(T) = q_d''(T) = 0
        self._c = np.array([
            self.q_start, v0, a0 / 2.0,
            (20 * h - 12 * v0 * T - 3 * a0 * T**2) / (2 * T**3),
            (-30 * h + 16 * v0 * T + 3 * a0 * T**2) / (2 * T**4),
            (12 * h - 6 * v0 * T - a0 * T**2) / (2 * T**5)])
        # per sample: the rows and the derivatives' multiples, not re-made at every call
        c = self._c
        self._rows = tuple(c)
        self._scaled = (2 * c[2], 3 * c[3], 4 * c[4], 6 * c[3], 12 * c[4])

    @property
    def t_end(self) -> float:
        """Return the time the move ends (s)."""
        return self.t0 + self.duration

    def sample(self, t: float) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
        """
        Return q_d (rad), q_d' (rad/s) and q_d'' (rad/s^2) at time ``t`` (s).

        :param t: time (s)
        """
        if t < self.t0:
            return self.q_start.copy(), np.zeros(self.q_start.size), np.zeros(self.q_start.size)
        if t >= self.t_end:
            return self.q_goal.copy(), np.zeros(self.q_start.size), np.zeros(self.q_start.size)
        tau = t - self.t0
        c0, c1, c2, c3, c4, c5 = self._rows
        c2x2, c3x3, c4x4, c3x6, c4x12 = self._scaled  # k c_k, computed once (the same values)
        q = c0 + tau * (c1 + tau * (c2 + tau * (c3 + tau * (c4 + tau * c5))))
        v = c1 + tau * (c2x2 + tau * (c3x3 + tau * (c4x4 + tau * 5 * c5)))
        a = c2x2 + tau * (c3x6 + tau * (c4x12 + tau * 20 * c5))
        return q, v, a

    def peaks(self) -> Tuple[np.ndarray, np.ndarray]:
        """Return the largest |q_d'| (rad/s) and |q_d''| (rad/s^2) per joint over the move."""
        ts = self.t0 + np.linspace(0.0, self.duration, _CHECK_SAMPLES)[:-1]
        samples = [self.sample(t) for t in ts]
        v = np.max(np.abs([s[1] for s in samples]), axis=0)
        a = np.max(np.abs([s[2] for s in samples]), axis=0)
        return v, a


def time_scaled(q_start: np.ndarray, q_goal: np.ndarray, t0: float, v_max: np.ndarray,
                a_max: np.ndarray, v_start: Optional[np.ndarray] = None,
                min_duration: float = 0.1, max_duration: float = 60.0) -> QuinticTrajectory:
    """
    Return the shortest quintic from (q_start, v_start, 0) to rest at q_goal within the limits.

    The peak |q_d'| stays within ``v_max`` (or the start speed, if that is already above it) and
    the peak |q_d''| within ``a_max``, checked on samples of the move; the duration is found by
    bisection between ``min_duration`` and ``max_duration``.

    :param q_start: rad per joint
    :param q_goal: rad per joint
    :param t0: start time (s)
    :param v_max: rad/s per joint, > 0 (e.g. the URDF velocity limits)
    :param a_max: rad/s^2 per joint, > 0
    :param v_start: rad/s per joint at t0 (e.g. the velocity estimate), default 0
    :param min_duration: s, the shortest move considered
    :param max_duration: s, the longest; used when nothing shorter fits
    """
    v0 = np.zeros_like(np.asarray(q_start, dtype=float)) if v_start is None else v_start
    v_cap = np.maximum(np.asarray(v_max, dtype=float), np.abs(v0))

    def fits(T: float) -> bool:
        v, a = QuinticTrajectory(q_start, q_goal, t0, T, v0).peaks()
        return bool(np.all(v <= v_cap * (1 + 1e-9)) and np.all(a <= a_max))

    if fits(min_duration):
        return QuinticTrajectory(q_start, q_goal, t0, min_duration, v0)
    lo, hi = min_duration, min_duration
    while not fits(hi):
        lo, hi = hi, hi * 2.0
        if hi >= max_duration:
            return QuinticTrajectory(q_start, q_goal, t0, max_duration, v0)
    for _ in range(20):
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if fits(mid) else (mid, hi)
    return QuinticTrajectory(q_start, q_goal, t0, hi, v0)


def stopping(q: np.ndarray, v: np.ndarray, a: np.ndarray, t0: float, a_max: np.ndarray,
             min_duration: float = 0.25) -> QuinticTrajectory:
    """
    Return a smooth stop from the desired state (q, v, a): q_d' and q_d'' continuous, no step.

    The stop ends at rest at q + v T / 2 + a T^2 / 12, which makes the polynomial a quartic
    whose speed falls monotonically (for a = 0, v (1 - s)^2 (1 + 2 s)); T is the longest of
    ``min_duration`` and 1.5 |v| / a_max over the joints (its peak deceleration is 1.5 v / T).

    :param q: rad per joint, the desired position when the stop starts
    :param v: rad/s per joint
    :param a: rad/s^2 per joint
    :param t0: s, when the stop starts
    :param a_max: rad/s^2 per joint, > 0
    :param min_duration: s
    """
    T = float(max(min_duration, np.max(1.5 * np.abs(v) / a_max)))
    goal = q + v * T / 2.0 + a * T**2 / 12.0
    return QuinticTrajectory(q, goal, t0, T, v, a)
