"""The paper's baseline: a first-order low-pass filter, then a backward difference."""

from typing import Optional

import numpy as np

from .base import PAPER_GAINS, VelocityEstimator
from ..core.safety import check_rate


class FilteredDifferentiator(VelocityEstimator):
    """
    The paper's baseline: a first-order low-pass filter, then a backward difference.

        q_f(i) = q_f(i-1) + a Delta [q_m(i) - q_f(i-1)],   v(i) = [q_f(i) - q_f(i-1)] / Delta

    with q_f(0) = q_m(0) and v(0) = 0. Its lag on a ramp is 1/a - Delta.
    """

    name = 'filtered_diff'
    gain_doc = '1/s, a'
    GAINS = PAPER_GAINS

    def default_gains(self) -> np.ndarray:
        """Return the paper's a = (20, 30) on a two-joint arm, 20 per joint otherwise."""
        if self.n == 2:
            return np.array([20.0, 30.0])
        return np.full(self.n, 20.0)

    def _check_stability(self, k: np.ndarray, period: float) -> None:
        # the filter's pole is 1 - a Delta: refused below 0 (it would alternate; unstable at -1)
        check_rate('filtered_diff gains (a)', self.model, k, period)

    def noise_gain(self, period: Optional[float] = None) -> np.ndarray:
        """
        Return sigma_v / sigma_q at rest (1/s per joint): a sqrt(2 / (2 - a Delta)).

        v(i) = a [n(i) - q_f(i-1)] with q_f(i-1) independent of n(i) and
        Var q_f = (a Delta)^2 sigma^2 / (1 - (1 - a Delta)^2).

        :param period: the sample interval (s); default the estimator's ``period``
        """
        period = self.period if period is None else float(period)
        return self.gains * np.sqrt(2.0 / (2.0 - self.gains * period))

    def _start(self, q: np.ndarray) -> None:
        # a restart velocity v0 is kept by starting the filter v0 / a behind the sample
        self.q_f = q - self.estimate / self.gains

    def _step(self, delta: float, q: np.ndarray, tau: Optional[np.ndarray]) -> None:
        q_f_new = self.q_f + self.gains * delta * (q - self.q_f)
        self.estimate = (q_f_new - self.q_f) / delta
        self.q_f = q_f_new
