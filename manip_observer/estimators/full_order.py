"""
The Nicosia-Tomei full-order (position and velocity) observer, on the same ArmModel.

Nicosia and Tomei (IEEE TAC 1990), the smooth full-order observer the paper cites as prior
work ([9], [6]): with z1 the position estimate, z2 an auxiliary velocity state and the
position error e = q - z1,

    v = z2 + L_D e                                          (the velocity estimate)
    z1' = v
    z2' = H^-1(q) [tau - C(q, v) v - F v - g(q) + k_P e]

Its error dynamics are second order. The gain here is a bandwidth w (1/s) per joint, placed
as L_D = 2 w and k_P = H(q) w^2, so that the linearised error of an exact model at rest has
both poles at -w (critically damped); then H^-1 k_P e = w^2 e and one ``psi`` (``pin.aba``)
call per step does the model part. Discretised by Euler over the measured Delta from the
previous sample, the friction taken as the reduced-order observer's ``friction_step`` says
(:class:`~.base.FrictionStep`): ``implicit`` by :func:`~.base.implicit_friction_step` on z2's
increment Delta [psi + w^2 e], stable for any friction over inertia; ``explicit`` inside psi;
``auto`` (the default) explicit where max Delta lambda(H^-1 f') <= 1. The estimate at t(i)
is v(i) = z2(i) + L_D [q(i) - z1(i)].
"""

from typing import Optional

import numpy as np

from .base import (FRICTION_STEP, FrictionStep, gains_setting, implicit_friction_step,
                   VelocityEstimator)
from ..core.model import ModelError
from ..core.safety import check_rate


class FullOrderObserver(FrictionStep, VelocityEstimator):
    """Nicosia-Tomei full-order observer; gains: bandwidth w (1/s) per joint."""

    name = 'full_order'
    needs_effort = True
    gain_doc = '1/s, bandwidth w (L_D = 2 w, k_P = H w^2)'
    GAINS = gains_setting(
        'full_order_gains', '1/s per joint (or one for all): full_order (Nicosia-Tomei), '
        'bandwidth w; L_D = 2 w, k_P = H w^2; checked for stability at the sample_period',
        '[5.0]')
    OPTIONS = (FRICTION_STEP,)

    def default_gains(self) -> np.ndarray:
        """Return w = 5 1/s per joint: good in the sweeps with and without a model error."""
        return np.full(self.n, 5.0)

    def error_matrix(self, k: np.ndarray, period: float, explicit: bool = False) -> np.ndarray:
        """
        Return the one-step matrix of the linearised error [e1, e2] at rest, neutral q.

        e1' = e2 - L_D e1 and e2' = -H^-1 D (e2 - L_D e1) - w^2 e1 (exact model), by the
        estimator's step over ``period``: e1 by explicit Euler, e2 explicitly too or, with the
        implicit friction step, its increment through M = (I + period H^-1 D)^-1.

        :param k: the bandwidth w per joint (1/s)
        :param period: the sample interval (s)
        :param explicit: the explicit friction step's matrix (default the implicit one's)
        """
        n = self.n
        q0 = np.clip(np.zeros(n), self.model.lower_limit, self.model.upper_limit)
        hinv_f = np.linalg.solve(self.model.inertia(q0), np.diag(self.model.friction_slope()))
        ld, lp = np.diag(2.0 * k), np.diag(k**2)
        if explicit:
            a = np.block([[-ld, np.eye(n)], [hinv_f @ ld - lp, -hinv_f]])
            return np.eye(2 * n) + period * a
        m = np.linalg.inv(np.eye(n) + period * hinv_f)
        return np.block([[np.eye(n) - period * ld, period * np.eye(n)],
                         [period * m @ (hinv_f @ ld - lp), m]])

    def _configure(self) -> None:
        self._configure_friction_step()

    def _check_stability(self, k: np.ndarray, period: float) -> None:
        # as the observer's: w Delta <= 1 (the implicit friction damping needs no bound); then
        # the implicit step's spectral radius at rest must be below 1 (the explicit step, when
        # asked for, is checked by _explicit_refusal)
        check_rate('full_order gains (w)', self.model, k, period)
        reason = self._radius_refusal(k, period, explicit=False)
        if reason is not None:
            raise ModelError(reason)

    def _radius_refusal(self, k: np.ndarray, period: float, explicit: bool) -> Optional[str]:
        radius = float(np.max(np.abs(np.linalg.eigvals(self.error_matrix(k, period,
                                                                         explicit)))))
        if radius < 1.0:
            return None
        return (f'full_order gains: the discrete error dynamics at Delta = {period:.4g} s have '
                f'spectral radius {radius:.3g} >= 1 (unstable); lower the bandwidth')

    def _explicit_refusal(self, k: np.ndarray, period: float) -> Optional[str]:
        # (w + worst H^-1 f') Delta <= 1 per joint over the joint range, and the explicit
        # step's spectral radius at rest below 1
        reason = self._rate_refusal("full_order gains (w + H^-1 f')", k + self._worst_damping,
                                    period)
        return reason or self._radius_refusal(k, period, explicit=True)

    def _start(self, q: np.ndarray) -> None:
        self.z1 = q.copy()
        self.z2 = self.estimate.copy()           # e = 0 at start: v = z2

    def _step(self, delta: float, q: np.ndarray, tau: Optional[np.ndarray]) -> None:
        q_prev = self.q_prev
        w = self.gains
        e = q_prev - self.z1
        v = self.estimate                         # z2 + 2 w e at the previous sample
        if tau is None:
            tau = self.model.gravity(q_prev)
        psi = self.model.psi(q_prev, v, tau)
        self.z1 = self.z1 + delta * v
        step = delta * (psi + w**2 * e)
        if not self._explicit_step():
            # the friction at the step's end: z2 moves the velocity estimate one for one
            step = implicit_friction_step(self.model, self.model.inertia(q_prev), v, step,
                                          delta)
        self.z2 = self.z2 + step
        self.estimate = self.z2 + 2.0 * w * (q - self.z1)
