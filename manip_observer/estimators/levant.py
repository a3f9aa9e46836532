"""
Levant's second-order robust exact differentiator, per joint, discretised with Taylor terms.

For a signal f whose acceleration is Lipschitz with constant L (|f'''| <= L, rad/s^3), the
non-recursive form (Levant 2003/2005) is, with s = z0 - f:

    z0' = -l2 L^(1/3) |s|^(2/3) sign(s) + z1
    z1' = -l1 L^(2/3) |s|^(1/3) sign(s) + z2
    z2' = -l0 L sign(s)

with (l0, l1, l2) = (1.1, 2.12, 2) (the recursive form's 1.1, 1.5, 2). Sampled every Delta,
each step first predicts z by its Taylor polynomial over the measured Delta, then corrects it
with the new sample's s (explicit Euler of the injection terms). The discrete system is
homogeneous: scaling time by Delta and values by L Delta^3 maps it onto L = Delta = 1, so it
converges at every sampling rate and, without noise, settles in finite time to
|z0 - f| <= m0 L Delta^3, |z1 - f'| <= m1 L Delta^2, |z2 - f''| <= m2 L Delta (the chattering
of an explicit discretisation, at that order). The gain is L per joint.
"""

from typing import Optional

import numpy as np

from .base import gains_setting, VelocityEstimator

#: the non-recursive form's coefficients (l0, l1, l2)
LAMBDA = (1.1, 2.12, 2.0)


class LevantDifferentiator(VelocityEstimator):
    """Levant's second-order differentiator; velocity is z1. Gains: L (rad/s^3) per joint."""

    name = 'levant'
    gain_doc = 'rad/s^3, Lipschitz constant L of the acceleration'
    GAINS = gains_setting('levant_gains', 'rad/s^3 per joint (or one for all): levant, '
                          'Lipschitz constant L of the acceleration', '[20.0]')

    def default_gains(self) -> np.ndarray:
        """
        Return L = 20 rad/s^3 per joint: for estimation and the live loop's gains.

        Replaying the sample bags it is within 1.5x of the best L (benchmarks/levant_default.py:
        the PUMA's 0.028 rad/s against 0.019 at L = 3), and in the offline closed loop at the
        live K_p, K_d it tracks closer than L = 600. Lower, the loop's elbow loses the sliding
        mode (L = 15 fails on some seeds); the paper's stiffer loop needs L of about 600
        (config/paper.yaml).
        """
        return np.full(self.n, 20.0)

    def _check_stability(self, k: np.ndarray, period: float) -> None:
        # homogeneous: the discrete differentiator converges for every L > 0 and Delta > 0
        pass

    def _start(self, q: np.ndarray) -> None:
        self.z = np.zeros((3, self.n))
        self.z[0] = q
        self.z[1] = self.estimate                # the start (or restart) velocity

    def _step(self, delta: float, q: np.ndarray, tau: Optional[np.ndarray]) -> None:
        z0, z1, z2 = self.z
        lip = self.gains
        l0, l1, l2 = LAMBDA
        # predict over Delta by the Taylor polynomial of the current estimate
        p0 = z0 + delta * z1 + 0.5 * delta**2 * z2
        p1 = z1 + delta * z2
        s = p0 - q
        a = np.abs(s)
        sign = np.sign(s)
        self.z = np.array([
            p0 - delta * l2 * np.cbrt(lip) * a ** (2.0 / 3.0) * sign,
            p1 - delta * l1 * np.cbrt(lip) ** 2 * np.cbrt(a) * sign,
            z2 - delta * l0 * lip * sign,
        ])
        self.estimate = self.z[1].copy()
