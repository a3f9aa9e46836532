"""
Joint-velocity estimators behind one interface.

Every estimator is fed, sample by sample, the measurement time t(i) (s), the measured joint
positions q(i) (rad) and the effort tau(i-1) applied over [t(i-1), t(i)] (N m; None when no
command has been applied yet, which the model-based ones read as "the arm is held": g(q)).
It returns its velocity estimate at t(i) (rad/s). The node, the bag replay and the offline
experiment all drive estimators through :meth:`VelocityEstimator.update` only.
"""

from abc import ABC, abstractmethod
from typing import Optional, Sequence

import numpy as np

from .model import ArmModel, ModelError, per_joint

#: discrete stability margin: (K + H^-1 F) * Delta must stay below this (2 is the bound)
STABILITY_BOUND = 2.0
#: the sample interval the gains are checked against by default (s), 150 Hz
NOMINAL_PERIOD = 1.0 / 150.0


class VelocityEstimator(ABC):
    """
    Estimate joint velocities from sampled joint positions (and, optionally, efforts).

    Subclasses set ``name`` and ``needs_effort`` and implement :meth:`_start` and :meth:`_step`.
    """

    name = ''
    needs_effort = False

    def __init__(self, model: ArmModel, gains: Optional[Sequence[float]] = None):
        """
        Create an estimator for ``model``'s joints.

        :param model: the arm (its ``joint_names`` fix the order of every vector)
        :param gains: one per joint or one for all (1/s); default the class's defaults
        """
        self.model = model.fork()
        self.n = model.nv
        self.gains = self.check_gains(gains)
        self.t_prev: Optional[float] = None
        self.q_prev = np.zeros(self.n)
        self.estimate = np.zeros(self.n)

    # -- gains ---------------------------------------------------------------------------------
    def default_gains(self) -> np.ndarray:
        """Return the gains used when none are given (1/s)."""
        return np.full(self.n, 20.0)

    def check_gains(self, gains: Optional[Sequence[float]],
                    period: float = NOMINAL_PERIOD) -> np.ndarray:
        """
        Validate gains and return them per joint; nothing is changed.

        :param gains: one per joint, one for all, or None for the defaults (1/s)
        :param period: the sample interval the discrete law must be stable at (s)
        :raises ModelError: on a wrong count, a non-positive value or an unstable discrete law
        """
        if gains is None or len(gains) == 0:
            return self.default_gains()
        k = per_joint(gains, self.model.joint_names, f'{self.name} gains')
        if np.any(k <= 0.0):
            raise ModelError(f'{self.name} gains: must be > 0, got {k.tolist()}')
        self._check_stability(k, period)
        return k

    @abstractmethod
    def _check_stability(self, k: np.ndarray, period: float) -> None:
        """Raise ModelError when gains ``k`` make the discrete law unstable at ``period``."""

    def set_gains(self, gains: Sequence[float], period: float = NOMINAL_PERIOD) -> None:
        """Replace the gains after :meth:`check_gains` accepted them (the state is kept)."""
        self.gains = self.check_gains(gains, period)

    # -- running -------------------------------------------------------------------------------
    @property
    def initialised(self) -> bool:
        """Return whether a first sample has been taken."""
        return self.t_prev is not None

    def reset(self) -> None:
        """Forget the state: the next sample starts the estimator again."""
        self.t_prev = None
        self.estimate = np.zeros(self.n)

    def update(self, t: float, q: np.ndarray, tau: Optional[np.ndarray] = None) -> np.ndarray:
        """
        Take one sample and return the velocity estimate at ``t``.

        The caller guarantees a finite ``q`` and ``t`` strictly after the previous sample (the
        validation in :mod:`manip_observer.validation` does that).

        :param t: sample time (s)
        :param q: measured joint positions (rad)
        :param tau: effort applied over [t_prev, t] (N m), None before any command
        :returns: the estimate (rad/s); a copy
        """
        q = np.asarray(q, dtype=float)
        if self.t_prev is None:
            self._start(q)
        else:
            delta = t - self.t_prev
            self._step(delta, q, tau)
        self.t_prev = t
        self.q_prev = q
        return self.estimate.copy()

    def _start(self, q: np.ndarray) -> None:
        self.estimate = np.zeros(self.n)

    @abstractmethod
    def _step(self, delta: float, q: np.ndarray, tau: Optional[np.ndarray]) -> None:
        """Advance the estimate over ``delta`` seconds to the sample ``q``."""


class ReducedOrderObserver(VelocityEstimator):
    """
    The paper's reduced-order velocity observer, eq. (3)-(5), discretised.

        x(i) = x(i-1) + K [q(i) - q(i-1)] + Delta [psi(i-1) - K x(i-1)]
        psi(i-1) = H^-1(q(i-1)) [tau(i-1) - C(q(i-1), x(i-1)) x(i-1) - F x(i-1) - g(q(i-1))]

    with Delta = t(i) - t(i-1) measured from the stamps; x(0) = 0.
    """

    name = 'observer'
    needs_effort = True

    def default_gains(self) -> np.ndarray:
        """Return the paper's K = diag(20, 30) on a two-joint arm, 20 per joint otherwise."""
        if self.n == 2:
            return np.array([20.0, 30.0])
        return np.full(self.n, 20.0)

    def _check_stability(self, k: np.ndarray, period: float) -> None:
        # (K + H^-1 F) Delta < 2 at the neutral configuration: the error dynamics' rate per joint
        q0 = np.clip(np.zeros(self.n), self.model.lower_limit, self.model.upper_limit)
        hinv_f = np.linalg.solve(self.model.inertia(q0), np.diag(self.model.F))
        rate = k + np.abs(np.diag(hinv_f))
        worst = float(np.max(rate * period))
        if worst >= STABILITY_BOUND:
            j = int(np.argmax(rate))
            raise ModelError(
                f'observer gains: (K + H^-1 F) Delta = {worst:.3g} >= {STABILITY_BOUND} on joint '
                f'{self.model.joint_names[j]} at Delta = {period:.4g} s; the discrete law is '
                'unstable, lower the gain')

    def _step(self, delta: float, q: np.ndarray, tau: Optional[np.ndarray]) -> None:
        x = self.estimate
        q_prev = self.q_prev
        if tau is None:
            tau = self.model.gravity(q_prev)
        psi = self.model.psi(q_prev, x, tau)
        self.estimate = x + self.gains * (q - q_prev) + delta * (psi - self.gains * x)


class FilteredDifferentiator(VelocityEstimator):
    """
    The paper's baseline: a first-order low-pass filter, then a backward difference.

        q_f(i) = q_f(i-1) + a Delta [q_m(i) - q_f(i-1)],   v(i) = [q_f(i) - q_f(i-1)] / Delta

    with q_f(0) = q_m(0) and v(0) = 0. Its lag on a ramp is 1/a - Delta.
    """

    name = 'filtered_diff'

    def default_gains(self) -> np.ndarray:
        """Return the paper's a = (20, 30) on a two-joint arm, 20 per joint otherwise."""
        if self.n == 2:
            return np.array([20.0, 30.0])
        return np.full(self.n, 20.0)

    def _check_stability(self, k: np.ndarray, period: float) -> None:
        # the filter's pole is 1 - a Delta: stable for a Delta < 2
        worst = float(np.max(k) * period)
        if worst >= STABILITY_BOUND:
            raise ModelError(f'filtered_diff gains: a*Delta = {worst:.3g} >= {STABILITY_BOUND} at '
                             f'Delta = {period:.4g} s; the filter is unstable')

    def _start(self, q: np.ndarray) -> None:
        self.q_f = q.copy()
        self.estimate = np.zeros(self.n)

    def _step(self, delta: float, q: np.ndarray, tau: Optional[np.ndarray]) -> None:
        q_f_new = self.q_f + self.gains * delta * (q - self.q_f)
        self.estimate = (q_f_new - self.q_f) / delta
        self.q_f = q_f_new


ESTIMATORS = {cls.name: cls for cls in (ReducedOrderObserver, FilteredDifferentiator)}


def make_estimator(name: str, model: ArmModel,
                   gains: Optional[Sequence[float]] = None) -> VelocityEstimator:
    """
    Create an estimator by name.

    :param name: one of :data:`ESTIMATORS` (``observer``, ``filtered_diff``)
    :param model: the arm
    :param gains: one per joint or one for all; default the estimator's own
    :raises ModelError: on an unknown name or bad gains
    """
    try:
        cls = ESTIMATORS[name]
    except KeyError:
        raise ModelError(f'estimator: unknown name {name!r} (known: {", ".join(ESTIMATORS)})') \
            from None
    return cls(model, gains)
