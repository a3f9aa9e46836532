"""The simulated arm: eq. (1) integrated by RK4 under a zero-order-hold effort."""

from typing import Optional

import numpy as np
import pinocchio as pin

from .model import ArmModel


class Plant:
    """
    State (q, q') of the arm, advanced one fixed physics step at a time.

    The effort is held constant over each step (zero-order hold); the acceleration is
    ``ArmModel.forward_dynamics`` (one ``pin.aba`` call, friction F q' included).
    """

    def __init__(self, model: ArmModel, q0: np.ndarray, v0: Optional[np.ndarray] = None,
                 physics_rate: float = 1500.0):
        """
        Create the plant.

        :param model: the arm
        :param q0: initial positions (rad)
        :param v0: initial velocities (rad/s), default 0
        :param physics_rate: integration rate (Hz)
        """
        if not physics_rate > 0.0:
            raise ValueError(f'physics_rate: must be > 0 Hz, got {physics_rate}')
        self.model = model.fork()
        self.dt = 1.0 / physics_rate  # s
        self.q = np.array(q0, dtype=float)
        self.v = np.zeros(model.nv) if v0 is None else np.array(v0, dtype=float)
        self.t = 0.0
        self.steps = 0

    def _f(self, q: np.ndarray, v: np.ndarray, tau: np.ndarray):
        return v, self.model.forward_dynamics(q, v, tau)

    def step(self, tau: np.ndarray) -> None:
        """Advance one physics step under the effort ``tau`` (N m), held over the step."""
        h = self.dt
        q, v = self.q, self.v
        if self.model._identity:
            # the same arithmetic as forward_dynamics without its order conversions (the
            # offline experiment spends most of its time here)
            model, data, F = self.model.model, self.model.data, self.model.F
            aba = pin.aba
            k1q, k1v = v, aba(model, data, q, v, tau - F * v)
            k2q = v + 0.5 * h * k1v
            k2v = aba(model, data, q + 0.5 * h * k1q, k2q, tau - F * k2q)
            k3q = v + 0.5 * h * k2v
            k3v = aba(model, data, q + 0.5 * h * k2q, k3q, tau - F * k3q)
            k4q = v + h * k3v
            k4v = aba(model, data, q + h * k3q, k4q, tau - F * k4q)
        else:
            k1q, k1v = self._f(q, v, tau)
            k2q, k2v = self._f(q + 0.5 * h * k1q, v + 0.5 * h * k1v, tau)
            k3q, k3v = self._f(q + 0.5 * h * k2q, v + 0.5 * h * k2v, tau)
            k4q, k4v = self._f(q + h * k3q, v + h * k3v, tau)
        self.q = q + h / 6.0 * (k1q + 2 * k2q + 2 * k3q + k4q)
        self.v = v + h / 6.0 * (k1v + 2 * k2v + 2 * k3v + k4v)
        self.steps += 1
        self.t = self.steps * h

    def acceleration(self, tau: np.ndarray) -> np.ndarray:
        """Return q'' (rad/s^2) at the current state under ``tau``."""
        return self.model.forward_dynamics(self.q, self.v, tau)
