"""The paper's reduced-order velocity observer, eq. (3)-(5), discretised."""

from typing import Optional

import numpy as np

from .base import (FRICTION_STEP, FrictionStep, implicit_friction_step, PAPER_GAINS,
                   VelocityEstimator)
from ..core.safety import check_rate


class ReducedOrderObserver(FrictionStep, VelocityEstimator):
    """
    The paper's reduced-order velocity observer, eq. (3)-(5), discretised.

        x(i) = x(i-1) + K [q(i) - q(i-1)] + Delta [psi(i-1) - K x(i-1)]
        psi(i-1) = H^-1(q(i-1)) [tau(i-1) - C(q(i-1), x(i-1)) x(i-1) - F x(i-1) - g(q(i-1))]

    with Delta = t(i) - t(i-1) measured from the stamps; x(0) = 0 (or the restart velocity).

    How the friction enters is the ``friction_step`` option (:class:`~.base.FrictionStep`):
    ``explicit`` is the law above as printed, ``implicit`` takes the friction at the step's end
    (:func:`~.base.implicit_friction_step`): the increment d = x(i) - x(i-1) solves

        H d + Delta [f(x(i)) - f(x(i-1))] = H (K [q(i) - q(i-1)] + Delta [psi(i-1) - K x(i-1)])

    where the explicit form leaves the friction's damping at 1 - Delta H^-1 f' per step:
    unstable past 2 on a light joint with stiff friction, a real arm's wrist. With a viscous
    friction F, d = (I + Delta H^-1 F)^-1 (...), and the error of an exact model decays by
    (1 - K Delta) / (1 + h Delta) per step, h of H^-1 F, for any h >= 0. ``auto`` (the
    default) is the law as printed where max Delta lambda(H^-1 f') <= 1 (the PUMA's 0.03 at
    150 Hz), the implicit step otherwise. Without friction the two are the same.
    """

    name = 'observer'
    needs_effort = True
    gain_doc = '1/s, K'
    GAINS = PAPER_GAINS
    OPTIONS = (FRICTION_STEP,)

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
        self._configure_friction_step()

    def _check_stability(self, k: np.ndarray, period: float) -> None:
        # K Delta <= 1: the error decays without alternating sign (the law diverges at 2); the
        # implicit friction damping needs no bound, the explicit one :meth:`_explicit_refusal`'s
        check_rate('observer gains (K)', self.model, k, period)

    def _explicit_refusal(self, k: np.ndarray, period: float) -> Optional[str]:
        # (K + H^-1 f') Delta <= 1 per joint with the worst damping over the joint range (the
        # error decays without alternating sign), and the coupled step stable at every
        # configuration: the spectral radius of I - Delta (K + H^-1(q) f') below 1
        reason = self._rate_refusal("observer gains (K + H^-1 f')", k + self._worst_damping,
                                    period)
        if reason is not None:
            return reason
        for hinv_f in self._hinv_slopes:
            a = np.eye(self.n) - period * (np.diag(k) + hinv_f)
            radius = float(np.max(np.abs(np.linalg.eigvals(a))))
            if radius >= 1.0:
                return (f'observer gains: the explicit step at Delta = {period:.4g} s has '
                        f'spectral radius {radius:.3g} >= 1 (unstable); lower the gains or the '
                        'sample period')
        return None

    def noise_gain(self, period: Optional[float] = None) -> np.ndarray:
        """
        Return sigma_v / sigma_q at rest (1/s per joint), from the linearised discrete law.

        At rest, x(i) = p x(i-1) + b [n(i) - n(i-1)], h the diagonal of H^-1 D at the neutral
        configuration (the noise through g(q) is neglected), Var x = b^2 sigma^2 2 / (1 + p).
        The explicit step has p = 1 - (K + h) Delta and b = K: K sqrt(2 / (2 - (K + h) Delta)).
        The implicit one has p = (1 - K Delta) / (1 + h Delta) and b = K / (1 + h Delta):
        K sqrt(2 / ((1 + h Delta) (2 + (h - K) Delta))). Both are the filter's
        K sqrt(2 / (2 - K Delta)) when h = 0.

        :param period: the sample interval (s); default the estimator's ``period``
        """
        period = self.period if period is None else float(period)
        h = self._friction_rate() * period
        k = self.gains * period
        if self.explicit_for(self.gains, period):
            return self.gains * np.sqrt(2.0 / (2.0 - k - h))
        return self.gains * np.sqrt(2.0 / ((1.0 + h) * (2.0 + h - k)))

    def _step(self, delta: float, q: np.ndarray, tau: Optional[np.ndarray]) -> None:
        x = self.estimate
        q_prev = self.q_prev
        if tau is None:
            tau = self.model.gravity(q_prev)
        psi = self.model.psi(q_prev, x, tau)
        if self._explicit_step():
            # eq. (5) as printed, in its order of operations
            self.estimate = x + self.gains * (q - q_prev) + delta * (psi - self.gains * x)
            return
        step = self.gains * (q - q_prev) + delta * (psi - self.gains * x)
        self.estimate = x + implicit_friction_step(self.model, self.model.inertia(q_prev), x,
                                                   step, delta)
