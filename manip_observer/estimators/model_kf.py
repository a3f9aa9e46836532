"""
A model-aided Kalman filter: position, velocity and a disturbance torque per joint.

State per joint x = [q, v, d] (rad, rad/s, N m). The disturbance d is what the model cannot
explain, a torque entering through H^-1:

    v' = psi(q, v, tau) + H^-1(q) d,   d' = -d / T + w

with T the disturbance's correlation time (``correlation_time``, s) and w white noise of
spectral density S (the gains, N^2 m^2 / s per joint): a first-order Gauss-Markov torque whose
stationary variance is S T / 2. The measurement is q with white noise of sigma
``position_noise_stddev_deg``.

Prediction over the measured Delta (from the stamps): one ``pin.aba`` call,
a = psi(q^, v^, tau + d^) = psi + H^-1 d, held over the interval:

    q <- q + v Delta + a Delta^2 / 2,   v <- v + a Delta,   d <- exp(-Delta / T) d

Covariance (linearised, per joint, couplings between joints neglected): with b = (H^-1)_jj at
q^ (``pin.computeMinverse``) and c = b f'_j (``friction_slope``; the Coriolis terms' Jacobian
neglected),

    A = [[1, Delta - c Delta^2 / 2, b Delta^2 / 2], [0, 1 - c Delta, b Delta],
         [0, 0, exp(-Delta / T)]]
    Q = S D Q1 D,  D = diag(b, b, 1)

Q1 the white-jerk process noise of :mod:`.kalman` at unit density (the random-walk value,
exact for T = inf and to first order in Delta / T otherwise).

With ``dynamics`` off the dynamics are switched off: psi = 0, b = 1, c = 0 and d is an
acceleration (rad/s^2) that does not decay (T = inf); A and Q are then those of the
constant-acceleration :class:`~.kalman.KalmanFilter` with S its jerk density (rad^2/s^5), and
the two filters are the same filter.
"""

import math
from typing import Optional

import numpy as np
import pinocchio as pin
from scipy.linalg import solve_discrete_are, solve_discrete_lyapunov

from .base import NOMINAL_NOISE_STDDEV_DEG, VelocityEstimator
from .kalman import (H_ROW, process_noise, START_ACCELERATION_VAR, start_state,
                     START_VELOCITY_VAR)
from ..model import ModelError
from ..safety import check_rate, worst_damping_rate

#: s, the disturbance's default correlation time: a model error that follows the motion (a
#: mass or friction error) changes on the trajectory's time scale, about a second here
CORRELATION_TIME = 1.0
#: rad/s, the velocity's standard deviation at the first start from rest: the arm is held when
#: the estimator starts (the observer's x^(0) = 0 of the paper, here with a spread). A restart
#: (after a gap, an outlier run, an overspeed) keeps the kinematic filter's 1 rad/s: the arm may
#: be moving then. With 1 rad/s at the first start too, the first second of a run carried the
#: differentiated noise of its first samples (0.064 rad/s RMS on the PUMA's shoulder against
#: 0.001 after)
START_VELOCITY_STDDEV = 0.05
#: N m, the disturbance's default stationary RMS when the model carries no
#: ``torque_residual_rms``: the size of the error of an unidentified model's torque
DISTURBANCE_RMS = 1.0


def disturbance_density(rms: np.ndarray, correlation_time: float) -> np.ndarray:
    """
    Return S = 2 rms^2 / T (N^2 m^2 / s): the density whose Gauss-Markov torque has RMS ``rms``.

    :param rms: N m per joint, the stationary RMS of the disturbance
    :param correlation_time: T (s); for T = inf (a random walk) 1 s is taken
    """
    t = correlation_time if math.isfinite(correlation_time) else 1.0
    return 2.0 * np.asarray(rms, dtype=float) ** 2 / t


class ModelKalmanFilter(VelocityEstimator):
    """
    Model-aided Kalman filter; velocity is the filtered state's v.

    Gains: the disturbance's spectral density S per joint (N^2 m^2 / s; rad^2/s^5 with the
    model off). Options: ``position_noise_stddev_deg`` (degrees, R = sigma^2),
    ``correlation_time`` (s, T of the disturbance; ``inf`` for a random walk) and ``dynamics``
    (False: the dynamics switched off, a kinematic constant-acceleration filter).
    """

    name = 'model_kf'
    needs_effort = True
    gain_doc = 'N^2 m^2/s, spectral density S of the disturbance torque'
    options = {'position_noise_stddev_deg': NOMINAL_NOISE_STDDEV_DEG,
               'correlation_time': CORRELATION_TIME, 'dynamics': True}

    def __init__(self, model, gains=None, **kwargs):
        """
        Create the filter (see :class:`~.base.VelocityEstimator`; options: the class's).

        :param model: the arm; its ``torque_residual_rms`` (N m per joint, when an
            identification gave it) sets the default disturbance density
        :param gains: S per joint or one for all (N^2 m^2 / s); default from the residual
        :param kwargs: ``unsafe``, ``period`` and the options
        """
        # the model's fork inside the base class need not carry the identification's residual
        self._residual = getattr(model, 'torque_residual_rms', None)
        super().__init__(model, gains, **kwargs)

    def _configure(self) -> None:
        s = self.settings
        try:
            sigma_deg = float(s['position_noise_stddev_deg'])
            tau_c = float(s['correlation_time'])
        except (TypeError, ValueError):
            raise ModelError('model_kf: position_noise_stddev_deg and correlation_time must be '
                             f'numbers, got {s["position_noise_stddev_deg"]!r}, '
                             f'{s["correlation_time"]!r}') from None
        if not (math.isfinite(sigma_deg) and sigma_deg > 0.0):
            raise ModelError('model_kf: position_noise_stddev_deg must be > 0 (a Kalman filter '
                             f'needs a measurement noise), got {sigma_deg}')
        if not tau_c > 0.0:
            raise ModelError(f'model_kf: correlation_time must be > 0 s (inf: a random walk), '
                             f'got {tau_c}')
        if not isinstance(s['dynamics'], (bool, np.bool_)):
            raise ModelError(f'model_kf: dynamics must be true or false, got {s["dynamics"]!r}')
        self.sigma = math.radians(sigma_deg)  # rad
        self.use_model = bool(s['dynamics'])
        # without the model d is an acceleration that does not decay: the kinematic filter
        self.correlation_time = tau_c if self.use_model else math.inf  # s
        self.needs_effort = self.use_model
        self._slope = self.model.friction_slope() if self.use_model else np.zeros(self.n)
        if not self.unsafe:
            self._check_stability(None, self.period)   # the default gains are not checked

    def default_gains(self) -> np.ndarray:
        """
        Return S per joint: 2 rms^2 / T from the model's ``torque_residual_rms``, if it has one.

        Otherwise the RMS is :data:`DISTURBANCE_RMS` (N m) on every joint, which on a joint of
        small inertia is a large acceleration (the filter leans on the measurements there).
        With the model off: the kinematic filter's S = 3000 rad^2/s^5.
        """
        if not self.use_model:
            return np.full(self.n, 3000.0)
        rms = self._residual
        if rms is None:
            rms = np.full(self.n, DISTURBANCE_RMS)
        rms = np.maximum(np.broadcast_to(np.asarray(rms, dtype=float), (self.n,)), 1e-6)
        return disturbance_density(rms, self.correlation_time)

    def _check_stability(self, k: np.ndarray, period: float) -> None:
        # the filter is stable for any S > 0; the prediction's explicit friction step is
        # checked like the observer's: (H^-1 F) Delta <= 1 at the worst configuration
        if not self.use_model:
            return
        if getattr(self, '_worst_damping', None) is None:
            self._worst_damping = worst_damping_rate(self.model)
        check_rate('model_kf friction damping (H^-1 F)', self.model, self._worst_damping,
                   period)

    # -- linearisation ------------------------------------------------------------------------
    def _input_gains(self, q: np.ndarray) -> tuple:
        """Return b = diag(H^-1(q)) (1/(kg m^2)) and c = b f' (1/s) per joint."""
        if not self.use_model:
            return np.ones(self.n), np.zeros(self.n)
        arm = self.model
        # diag(H^-1) by Pinocchio's O(n^2) recursion (only its upper triangle is filled)
        minv = pin.computeMinverse(arm.model, arm.data, arm._to_pin(q))
        b = minv.diagonal()[arm._perm]
        return b, b * self._slope

    def _decay(self, delta: float) -> float:
        return math.exp(-delta / self.correlation_time)

    def _matrices(self, delta: float, b: np.ndarray, c: np.ndarray) -> tuple:
        """Return A (n, 3, 3) and Q (n, 3, 3) over ``delta`` for input gains ``b``, ``c``."""
        cached = getattr(self, '_cache', None)
        # the stamps repeat the same Delta up to rounding (1e-12 relative): keep the last
        if cached is None or abs(cached[0] - delta) > 1e-12 * delta:
            # what depends on Delta only: A's constant entries, S Q1 and the decay
            a = np.zeros((self.n, 3, 3))
            a[:, 0, 0] = 1.0
            a[:, 2, 2] = self._decay(delta)
            s_q1 = self.gains[:, None, None] * process_noise(delta, 1.0)[None]
            cached = (delta, a, s_q1, s_q1.copy())
            self._cache = cached
        _, a, s_q1, q = cached
        delta = cached[0]
        cd = c * delta
        a[:, 0, 1] = delta - 0.5 * cd * delta
        a[:, 1, 1] = 1.0 - cd
        a[:, 1, 2] = b * delta
        a[:, 0, 2] = a[:, 1, 2] * (0.5 * delta)
        if self.use_model:
            # Q = S D Q1 D, D = diag(b, b, 1)
            q[:, :2, :2] = s_q1[:, :2, :2] * (b * b)[:, None, None]
            q[:, :2, 2] = s_q1[:, :2, 2] * b[:, None]
            q[:, 2, :2] = q[:, :2, 2]
        return a, q

    def _gains_changed(self) -> None:
        self._cache = None

    def steady_state_gains(self, period: Optional[float] = None) -> np.ndarray:
        """
        Return the steady-state gain per joint at rest at the neutral pose, shape (n, 3).

        :param period: the sample interval (s); default the estimator's ``period``
        """
        return self._steady(period)[1]

    def _steady(self, period: Optional[float]) -> tuple:
        period = self.period if period is None else float(period)
        q0 = np.clip(np.zeros(self.n), self.model.lower_limit, self.model.upper_limit)
        b, c = self._input_gains(q0)
        self._cache = None   # the cache holds the running Delta's matrices
        a, q = self._matrices(period, b, c)
        a, q = a.copy(), q.copy()
        self._cache = None
        self._b0 = b
        r = np.array([[self.sigma**2]])
        gains = np.empty((self.n, 3))
        for j in range(self.n):
            p = solve_discrete_are(a[j].T, H_ROW.T, q[j], r)
            gains[j] = (p @ H_ROW.T / (H_ROW @ p @ H_ROW.T + r)).ravel()
        return a, gains

    def noise_gain(self, period: Optional[float] = None) -> np.ndarray:
        """
        Return sigma_v / sigma_q at rest (1/s per joint), from the steady-state gain.

        As the kinematic filter's: the steady-state filter x(i) = (I - k H) A x(i-1) + k z(i)
        at rest at the neutral pose (the noise through g(q) neglected); the discrete Lyapunov
        equation gives the state's covariance under unit white z, sigma_v is its v entry.

        :param period: the sample interval (s); default the estimator's ``period``
        """
        a, gains = self._steady(period)
        out = np.empty(self.n)
        for j in range(self.n):
            k = gains[j].reshape(3, 1)
            closed = (np.eye(3) - k @ H_ROW) @ a[j]
            # in the state [q, v, b d] (all kinematic units) the Lyapunov equation is well
            # conditioned; the similarity leaves the v entry as it is
            scale = np.array([1.0, 1.0, self._b0[j]])
            closed = closed * scale[:, None] / scale[None, :]
            k = k * scale[:, None]
            out[j] = math.sqrt(solve_discrete_lyapunov(closed, k @ k.T, method='bilinear')[1, 1])
        return out

    # -- running -------------------------------------------------------------------------------
    def _start(self, q: np.ndarray) -> None:
        # the first start of this estimator from a zero velocity: the arm is held at rest
        # (with the dynamics off the start is the kinematic filter's too: the same filter)
        first = self.use_model and not getattr(self, '_started', False) \
            and not np.any(self.estimate)
        self._started = True
        v_var = START_VELOCITY_STDDEV**2 if first else START_VELOCITY_VAR
        if self.use_model:
            # the disturbance starts at 0 with its stationary variance S T / 2 (N m)^2
            t = self.correlation_time if math.isfinite(self.correlation_time) else 1.0
            third_var = 0.5 * self.gains * t
        else:
            third_var = START_ACCELERATION_VAR
        self.x, self.P = start_state(q, self.estimate, self.sigma, third_var, v_var)

    def _step(self, delta: float, q: np.ndarray, tau: Optional[np.ndarray]) -> None:
        x = self.x
        q_hat, v_hat, d_hat = x[:, 0], x[:, 1], x[:, 2]
        b, c = self._input_gains(q_hat)
        if self.use_model:
            if tau is None:
                tau = self.model.gravity(q_hat)  # no command yet: the arm is held
            acc = self.model.psi(q_hat, v_hat, tau + d_hat)   # psi + H^-1 d, one aba
        else:
            acc = d_hat
        pred = np.empty_like(x)
        pred[:, 0] = q_hat + v_hat * delta + 0.5 * acc * delta**2
        pred[:, 1] = v_hat + acc * delta
        pred[:, 2] = d_hat * self._decay(delta)
        a, q_noise = self._matrices(delta, b, c)
        p = a @ self.P @ a.transpose(0, 2, 1) + q_noise
        k = p[:, :, 0] / (p[:, 0, 0] + self.sigma**2)[:, None]
        p = p - k[:, :, None] * p[:, None, 0, :]
        self.P = 0.5 * (p + p.transpose(0, 2, 1))
        self.last_gain = k                     # (n, 3), the gain this step used
        self.x = pred + k * (q - pred[:, 0])[:, None]
        self.estimate = self.x[:, 1].copy()

    @property
    def disturbance(self) -> np.ndarray:
        """Return the disturbance estimate d^ (N m; rad/s^2 with the model off)."""
        return self.x[:, 2].copy() if self.initialised else np.zeros(self.n)
