"""
A per-joint constant-acceleration (white-jerk) Kalman filter on the measured position.

State per joint x = [q, q', q''] (rad, rad/s, rad/s^2), jerk white with spectral density S
(rad^2/s^5, the gain-like setting: larger S, higher bandwidth); the measurement is q with
white noise of sigma ``position_noise_stddev_deg``. Over a measured interval Delta:

    A = [[1, Delta, Delta^2/2], [0, 1, Delta], [0, 0, 1]]
    Q = S [[Delta^5/20, Delta^4/8, Delta^3/6], [Delta^4/8, Delta^3/3, Delta^2/2],
           [Delta^3/6, Delta^2/2, Delta]]

With ``steady_state`` the gain is fixed to the discrete Riccati solution at the nominal Delta
(``period``), the cheap path: no covariance is propagated.
"""

from typing import Optional

import numpy as np
from scipy.linalg import solve_discrete_are, solve_discrete_lyapunov

from .base import gains_setting, POSITION_NOISE, Setting, VelocityEstimator
from ..core.model import ModelError

#: state covariance at a (re)start: position from the sensor, then (1 rad/s)^2, (10 rad/s^2)^2
START_VELOCITY_VAR = 1.0        # (rad/s)^2
START_ACCELERATION_VAR = 100.0  # (rad/s^2)^2
#: the output matrix: the position is measured
H_ROW = np.array([[1.0, 0.0, 0.0]])
#: rad^2/s^5, the default S: for estimation. Replaying the PUMA sample bag (the paper's move)
#: the error is least at S = 0.03-0.1 and within 1.25x of that at S = 1, on the UR5 sample bag
#: within 1.1x; a faster motion wants more (the Panda's excitation, tuned per joint: 0.3-40).
#: In a closed loop a low S lags: at the package's live kp, kd the loop keeps the delay margin
#: the observer node asks (2 x max_loop_delay) from S = 50 on (at S = 1 it takes none), and the
#: paper's loop tracks best near S = 3000 (config/paper.yaml)
DEFAULT_JERK_DENSITY = 1.0


def transition(delta: float) -> np.ndarray:
    """Return the constant-acceleration transition matrix A over ``delta`` seconds."""
    return np.array([[1.0, delta, 0.5 * delta**2], [0.0, 1.0, delta], [0.0, 0.0, 1.0]])


def process_noise(delta: float, jerk_psd: float) -> np.ndarray:
    """
    Return the white-jerk process noise covariance Q over ``delta`` seconds.

    :param delta: the interval (s)
    :param jerk_psd: the jerk's spectral density S (rad^2/s^5)
    """
    d = delta
    return jerk_psd * np.array([[d**5 / 20.0, d**4 / 8.0, d**3 / 6.0],
                                [d**4 / 8.0, d**3 / 3.0, d**2 / 2.0],
                                [d**3 / 6.0, d**2 / 2.0, d]])


def steady_state_gain(delta: float, jerk_psd: float, sigma: float) -> np.ndarray:
    """
    Return the steady-state Kalman gain (3,) of one joint from the discrete Riccati equation.

    P solves P = A P A' - A P H' (H P H' + R)^-1 H P A' + Q (the predicted covariance) and
    the gain is P H' / (H P H' + R).

    :param delta: the sample interval (s)
    :param jerk_psd: S (rad^2/s^5)
    :param sigma: the measurement noise's standard deviation (rad)
    """
    a = transition(delta)
    r = np.array([[sigma**2]])
    p = solve_discrete_are(a.T, H_ROW.T, process_noise(delta, jerk_psd), r)
    return (p @ H_ROW.T / (H_ROW @ p @ H_ROW.T + r)).ravel()


def start_state(q: np.ndarray, v: np.ndarray, sigma: float, third_var,
                velocity_var: float = START_VELOCITY_VAR):
    """
    Return the state [q, v, 0] per joint and its diagonal covariance at a (re)start.

    :param q: rad, the first sample
    :param v: rad/s, the start (or restart) velocity
    :param sigma: rad, the sensor's noise: the position's standard deviation
    :param third_var: the third state's variance (one, or one per joint)
    :param velocity_var: (rad/s)^2, the start velocity's variance
    :returns: ``(x, P)``, shapes (n, 3) and (n, 3, 3)
    """
    n = len(q)
    x = np.zeros((n, 3))
    x[:, 0] = q
    x[:, 1] = v
    P = np.zeros((n, 3, 3))
    P[:, 0, 0] = sigma**2
    P[:, 1, 1] = velocity_var
    P[:, 2, 2] = third_var
    return x, P


class KalmanFilter(VelocityEstimator):
    """
    Per-joint constant-acceleration Kalman filter; velocity is the filtered state's q'.

    Gains: the jerk spectral density S per joint (rad^2/s^5). Options:
    ``position_noise_stddev_deg`` (degrees, R = sigma^2) and ``steady_state`` (fixed gain).
    """

    name = 'kalman'
    gain_doc = 'rad^2/s^5, jerk spectral density S'
    GAINS = gains_setting(
        'kalman_gains', 'rad^2/s^5 per joint (or one for all): kalman, spectral density S of '
        'the white jerk (process noise); larger is a higher bandwidth (and less lag in a loop: '
        'the live loop needs S >= 50 at the live kp, kd)', '[1.0]')
    OPTIONS = (POSITION_NOISE,
               Setting('kalman_steady_state', 'bool',
                       'kalman: use the fixed steady-state gain (discrete Riccati solution at '
                       'sample_period) instead of propagating the covariance', False,
                       keyword='steady_state'))

    def _configure(self) -> None:
        sigma_deg = self.settings['position_noise_stddev_deg']
        try:
            sigma_deg = float(sigma_deg)
        except (TypeError, ValueError):
            raise ModelError(f'kalman: position_noise_stddev_deg must be a number, got '
                             f'{sigma_deg!r}') from None
        if not (np.isfinite(sigma_deg) and sigma_deg > 0.0):
            raise ModelError('kalman: position_noise_stddev_deg must be > 0 (a Kalman filter '
                             f'needs a measurement noise), got {sigma_deg}')
        self.sigma = float(np.deg2rad(sigma_deg))  # rad
        self.steady_state = bool(self.settings['steady_state'])

    def default_gains(self) -> np.ndarray:
        """Return :data:`DEFAULT_JERK_DENSITY` per joint (an estimation default)."""
        return np.full(self.n, DEFAULT_JERK_DENSITY)

    def _check_stability(self, k: np.ndarray, period: float) -> None:
        # a Kalman filter of an observable model with R > 0 and S > 0 is stable for any Delta
        pass

    def steady_state_gains(self, period: Optional[float] = None) -> np.ndarray:
        """
        Return the steady-state gain per joint, shape (n, 3), at ``period`` (s).

        :param period: the sample interval (s); default the estimator's ``period``
        """
        period = self.period if period is None else float(period)
        return np.array([steady_state_gain(period, s, self.sigma) for s in self.gains])

    def noise_gain(self, period: Optional[float] = None) -> np.ndarray:
        """
        Return sigma_v / sigma_q at rest (1/s per joint), from the steady-state gain.

        The steady-state filter is x(i) = (I - k H) A x(i-1) + k z(i): the state's covariance
        under unit white z solves the discrete Lyapunov equation; sigma_v is its q' entry.

        :param period: the sample interval (s); default the estimator's ``period``
        """
        period = self.period if period is None else float(period)
        a = transition(period)
        out = np.empty(self.n)
        for j, k in enumerate(self.steady_state_gains(period)):
            k = k.reshape(3, 1)
            closed = (np.eye(3) - k @ H_ROW) @ a
            cov = solve_discrete_lyapunov(closed, k @ k.T)
            out[j] = np.sqrt(cov[1, 1])
        return out

    def _start(self, q: np.ndarray) -> None:
        self.x, self.P = start_state(q, self.estimate, self.sigma, START_ACCELERATION_VAR)
        if self.steady_state and getattr(self, '_k_ss', None) is None:
            self._k_ss = self.steady_state_gains()

    def _matrices(self, delta: float):
        # A and Q (per joint) over ``delta``; the stamps repeat the same Delta: keep the last
        cached = getattr(self, '_cache', None)
        if cached is None or cached[0] != delta:
            unit = process_noise(delta, 1.0)
            cached = (delta, transition(delta), self.gains[:, None, None] * unit)
            self._cache = cached
        return cached[1], cached[2]

    def _gains_changed(self) -> None:
        self._k_ss = None
        self._cache = None

    def _step(self, delta: float, q: np.ndarray, tau: Optional[np.ndarray]) -> None:
        a, q_noise = self._matrices(delta)
        x = self.x @ a.T                       # predicted state, per joint
        innovation = q - x[:, 0]
        if self.steady_state:
            if getattr(self, '_k_ss', None) is None:
                self._k_ss = self.steady_state_gains()
            k = self._k_ss
        else:
            r = self.sigma**2
            p = a @ self.P @ a.T + q_noise
            k = p[:, :, 0] / (p[:, 0, 0] + r)[:, None]
            # Joseph-free form is fine here: (I - k h) p keeps symmetry to rounding
            p = p - k[:, :, None] * p[:, None, 0, :]
            self.P = 0.5 * (p + np.transpose(p, (0, 2, 1)))
        self.last_gain = k                     # (n, 3), the gain this step used
        self.x = x + k * innovation[:, None]
        self.estimate = self.x[:, 1].copy()
