"""Rest-to-rest fifth-order polynomial trajectories, one per joint."""

from typing import Tuple

import numpy as np


class QuinticTrajectory:
    """
    q_d(t) from ``q_start`` to ``q_goal`` over [t0, t0 + duration], at rest at both ends.

    With s = (t - t0) / T: q_d = q0 + (q1 - q0)(10 s^3 - 15 s^4 + 6 s^5); held before and after.
    """

    def __init__(self, q_start: np.ndarray, q_goal: np.ndarray, t0: float, duration: float):
        """
        Create the move.

        :param q_start: rad per joint
        :param q_goal: rad per joint
        :param t0: start time (s)
        :param duration: move time T (s), > 0
        """
        if not duration > 0.0:
            raise ValueError(f'trajectory duration: must be > 0 s, got {duration}')
        self.q_start = np.asarray(q_start, dtype=float)
        self.q_goal = np.asarray(q_goal, dtype=float)
        if self.q_start.shape != self.q_goal.shape:
            raise ValueError('trajectory: start and goal have different joint counts')
        self.t0 = float(t0)
        self.duration = float(duration)

    @property
    def t_end(self) -> float:
        """Return the time the move ends (s)."""
        return self.t0 + self.duration

    def sample(self, t: float) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
        """
        Return q_d (rad), q_d' (rad/s) and q_d'' (rad/s^2) at time ``t`` (s).

        :param t: time (s)
        """
        T = self.duration
        s = min(max((t - self.t0) / T, 0.0), 1.0)
        d = self.q_goal - self.q_start
        p = 10 * s**3 - 15 * s**4 + 6 * s**5
        dp = (30 * s**2 - 60 * s**3 + 30 * s**4) / T
        ddp = (60 * s - 180 * s**2 + 120 * s**3) / T**2
        return self.q_start + d * p, d * dp, d * ddp
