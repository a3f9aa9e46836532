"""The paper's reduced-order velocity observer, eq. (3)-(5), discretised."""

from typing import Optional

import numpy as np

from .base import implicit_friction_step, VelocityEstimator
from ..core.safety import check_rate


class ReducedOrderObserver(VelocityEstimator):
    """
    The paper's reduced-order velocity observer, eq. (3)-(5), discretised.

        x(i) = x(i-1) + K [q(i) - q(i-1)] + Delta [psi(i-1) - K x(i-1)]
        psi(i-1) = H^-1(q(i-1)) [tau(i-1) - C(q(i-1), x(i-1)) x(i-1) - F x(i-1) - g(q(i-1))]

    with Delta = t(i) - t(i-1) measured from the stamps; x(0) = 0 (or the restart velocity).

    The friction is taken implicitly (:func:`~.base.implicit_friction_step`): the increment
    d = x(i) - x(i-1) solves

        H d + Delta [f(x(i)) - f(x(i-1))] = H (K [q(i) - q(i-1)] + Delta [psi(i-1) - K x(i-1)])

    where the law's explicit form leaves the friction's damping at 1 - Delta H^-1 f' per step:
    unstable past 2 on a light joint with stiff friction, a real arm's wrist. With a viscous
    friction F, d = (I + Delta H^-1 F)^-1 (...), and the error of an exact model decays by
    (1 - K Delta) / (1 + h Delta) per step, h of H^-1 F, for any h >= 0. Without friction the
    step is the law's explicit one.
    """

    name = 'observer'
    needs_effort = True
    gain_doc = '1/s, K'

    def default_gains(self) -> np.ndarray:
        """Return the paper's K = diag(20, 30) on a two-joint arm, 20 per joint otherwise."""
        if self.n == 2:
            return np.array([20.0, 30.0])
        return np.full(self.n, 20.0)

    def _friction_rate(self) -> np.ndarray:
        """Return |diag(H^-1 F)| at the neutral configuration (1/s), the model's own damping."""
        q0 = np.clip(np.zeros(self.n), self.model.lower_limit, self.model.upper_limit)
        hinv_f = np.linalg.solve(self.model.inertia(q0), np.diag(self.model.friction_slope()))
        return np.abs(np.diag(hinv_f))

    def _configure(self) -> None:
        # the model is fixed for the estimator's life: whether its step has friction to solve
        self._frictional = bool(np.any(self.model.friction_slope() > 0.0))

    def _check_stability(self, k: np.ndarray, period: float) -> None:
        # K Delta <= 1: the error decays without alternating sign (the law diverges at 2); the
        # friction's damping is implicit and needs no bound
        check_rate('observer gains (K)', self.model, k, period)

    def noise_gain(self, period: Optional[float] = None) -> np.ndarray:
        """
        Return sigma_v / sigma_q at rest (1/s per joint), from the linearised discrete law.

        At rest, x(i) = p x(i-1) + b [n(i) - n(i-1)] with p = (1 - K Delta) / (1 + h Delta) and
        b = K / (1 + h Delta), h the diagonal of H^-1 D at the neutral configuration (the noise
        through g(q) is neglected): Var x = b^2 sigma^2 2 / (1 + p), i.e.
        K sqrt(2 / ((1 + h Delta) (2 + (h - K) Delta))) -- the filter's K sqrt(2 / (2 - K Delta))
        when h = 0.

        :param period: the sample interval (s); default the estimator's ``period``
        """
        period = self.period if period is None else float(period)
        h = self._friction_rate() * period
        return self.gains * np.sqrt(2.0 / ((1.0 + h) * (2.0 + h - self.gains * period)))

    def _step(self, delta: float, q: np.ndarray, tau: Optional[np.ndarray]) -> None:
        x = self.estimate
        q_prev = self.q_prev
        if tau is None:
            tau = self.model.gravity(q_prev)
        psi = self.model.psi(q_prev, x, tau)
        if not self._frictional:
            self.estimate = x + self.gains * (q - q_prev) + delta * (psi - self.gains * x)
            return
        step = self.gains * (q - q_prev) + delta * (psi - self.gains * x)
        self.estimate = x + implicit_friction_step(self.model, self.model.inertia(q_prev), x,
                                                   step, delta)
