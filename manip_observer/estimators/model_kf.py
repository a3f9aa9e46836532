"""
A model-aided Kalman filter: position, velocity and a disturbance torque per joint.

State per joint x = [q, v, d] (rad, rad/s, N m). The disturbance d is what the model cannot
explain, a torque entering through H^-1:

    v' = psi(q, v, tau) + H^-1(q) d,   d' = -d / T + w

with T the disturbance's correlation time (``correlation_time``, s) and w white noise of
spectral density S (the gains, N^2 m^2 / s per joint): a first-order Gauss-Markov torque whose
stationary variance is S T / 2. The measurement is q with white noise of sigma
``position_noise_stddev_deg``.

Prediction over the measured Delta (from the stamps): one ``pin.aba`` call at the interval's
middle, the state carried there on the last prediction's acceleration a_-,
a = psi(q^ + Delta/2 (v^ + a_- Delta/4), v^ + a_- Delta/2, tau + d^) = psi + H^-1 d, held over
the interval (at the start instead, g(q) and C(q, v) lag half a period, and d^ takes the lag
up as a model error: 0.28 N m on the moving PUMA with an exact model):

    q <- q + v Delta + a Delta^2 / 2,   v <- v + a Delta,   d <- exp(-Delta / T) d

The friction's damping is integrated exactly: with C = H^-1 diag(f'(v_m)), f' the friction's
slope (``friction_derivative``) at the middle's v_m = v^ + a_- Delta/2, the velocity over the
interval follows v' = a - C (v - v_m), the friction linearised about v_m, whose solution from
v^ is

    v <- v^ + Delta phi1(-Delta C) (a + C a_- Delta/2),
    q <- q^ + v^ Delta + Delta^2 phi2(-Delta C) (a + C a_- Delta/2)

phi1(z) = (e^z - 1) / z and phi2(z) = (e^z - 1 - z) / z^2 (an exponential integrator, computed
from the eigenvalues of C, which are real and >= 0). It is stable for any friction over inertia
(a real arm's wrist has 10^2-10^3 1/s, past 1 / Delta at 150 Hz, where the explicit step
diverges), second order like the midpoint step, and without friction (C = 0) it is that step.

Covariance (linearised, over all joints: the state's 3n entries in blocks q, v, d): with
B = H^-1(q^) (``pin.computeMinverse``, the joints coupled through its off-diagonal terms) and
C = B diag(f') (f' at v_m, at rest for the steady state; the Coriolis terms' and g's Jacobians
neglected),

    A = [[I, Delta I - Delta^2 phi2 C, Delta^2 phi2 B], [0, exp(-Delta C), Delta phi1 B],
         [0, 0, exp(-Delta / T) I]]
    with phi1 = phi1(-Delta C), phi2 = phi2(-Delta C) (I and I / 2 without friction); B' =
    phi1 B below
    Q = Q1 (x) [[B' S B'^T, B' S], [S B'^T, S]]  (block (i, j) of the 3 x 3 pattern: Q1_ij
        times B' S B'^T for q and v pairs, B' S with d, S = diag(gains) for d with d)

Q1 the white-jerk process noise of :mod:`.kalman` at unit density (the random-walk value,
exact for T = inf and to first order in Delta / T otherwise). The measurement is q of every
joint, H = [I 0 0], R = sigma^2 I. (A per-joint covariance, B's diagonal only, falls short:
on the Panda's 0.005 kg m^2 wrist joint its replayed estimate errs by 0.0126 rad/s against the
observer's 0.0090; coupled, 0.0059.)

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

from .base import gains_setting, POSITION_NOISE, Setting, VelocityEstimator
from .kalman import (DEFAULT_JERK_DENSITY, process_noise, START_ACCELERATION_VAR, start_state,
                     START_VELOCITY_VAR)
from ..core.model import ModelError

#: s, the disturbance's default correlation time: a model error that follows the motion (a
#: mass or friction error) changes on the trajectory's time scale, about a second here
CORRELATION_TIME = 1.0
#: rad/s, the velocity's standard deviation at the first start from rest: the arm is held when
#: the estimator starts (the observer's x^(0) = 0 of the paper, here with a spread). A restart
#: (after a gap, an outlier run, an overspeed) keeps the kinematic filter's 1 rad/s: the arm may
#: be moving then. With 1 rad/s at the first start too, the first second of a run would carry the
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
    GAINS = gains_setting(
        'model_kf_gains', 'N^2 m^2/s per joint (or one for all): model_kf, spectral density S '
        'of the disturbance torque (stationary RMS sqrt(S T / 2)); a light wrist joint wants '
        'its own', "2 rms^2 / T from the model's torque_residual_rms, else rms = 1 N m")
    OPTIONS = (POSITION_NOISE,
               Setting('model_kf_correlation_time', 'double',
                       's: model_kf, correlation time T of the Gauss-Markov disturbance torque',
                       CORRELATION_TIME, keyword='correlation_time', low=1e-3, high=1e6),
               Setting('model_kf_dynamics', 'bool',
                       'model_kf: predict through the model (false: the constant-acceleration '
                       'kalman filter)', True, keyword='dynamics'))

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
        # f' at rest (the steady state's), and whether the prediction has friction to integrate
        self._slope = (self.model.friction_derivative(np.zeros(self.n)) if self.use_model
                       else np.zeros(self.n))
        self._stiff = self.use_model and bool(np.any(self.model.friction_slope() > 0.0))
        # for H^-1 from computeMinverse's upper triangle, in the model's joint order
        self._upper = np.triu(np.ones((self.n, self.n), dtype=bool))
        perm = np.asarray(self.model.pin_index)
        self._order = None if np.array_equal(perm, np.arange(self.n)) else perm
        if not self.unsafe:
            self._check_stability(None, self.period)   # the default gains are not checked

    def default_gains(self) -> np.ndarray:
        """
        Return S per joint: 2 rms^2 / T from the model's ``torque_residual_rms``, if it has one.

        Otherwise the RMS is :data:`DISTURBANCE_RMS` (N m) on every joint, which on a joint of
        small inertia is a large acceleration (the filter leans on the measurements there).
        With the model off: the kinematic filter's default S (rad^2/s^5).
        """
        if not self.use_model:
            return np.full(self.n, DEFAULT_JERK_DENSITY)
        rms = self._residual
        if rms is None:
            rms = np.full(self.n, DISTURBANCE_RMS)
        rms = np.maximum(np.broadcast_to(np.asarray(rms, dtype=float), (self.n,)), 1e-6)
        return disturbance_density(rms, self.correlation_time)

    def _check_stability(self, k: np.ndarray, period: float) -> None:
        # the filter is stable for any S > 0, and its prediction for any friction (implicit)
        return

    # -- linearisation ------------------------------------------------------------------------
    def _input_gains(self, q: np.ndarray, slope: Optional[np.ndarray] = None) -> tuple:
        """
        Return B = H^-1(q) (n, n; 1/(kg m^2)) and C = B diag(f') (n, n; 1/s).

        :param q: the configuration (rad)
        :param slope: f' per joint (N m s/rad); default the friction's slope at rest
        """
        if not self.use_model:
            return np.eye(self.n), np.zeros((self.n, self.n))
        arm = self.model
        # H^-1 by Pinocchio's O(n^2) recursion (only its upper triangle is filled)
        minv = pin.computeMinverse(arm.model, arm.data, arm.to_pin(q))
        bm = np.where(self._upper, minv, minv.T)
        if self._order is not None:
            bm = bm[self._order][:, self._order]
        return bm, bm * (self._slope if slope is None else slope)

    def _phi(self, delta: float, bm: np.ndarray, slope: np.ndarray) -> Optional[tuple]:
        """
        Return phi1(-Delta C) and phi2(-Delta C) for C = B diag(slope); None without friction.

        B = R R' (Cholesky) makes C = R (R' diag(f') R) R^-1 similar to a symmetric matrix
        with eigenvalues >= 0: f(C) = U f(lambda) U^-1 with U = R W, W its eigenvectors.
        """
        if not self._stiff:
            return None
        r = np.linalg.cholesky(bm)
        lam, w = np.linalg.eigh(r.T @ (slope[:, None] * r))
        x = delta * np.maximum(lam, 0.0)
        small = x < 1e-4
        safe = np.where(small, 1.0, x)
        phi1 = np.where(small, 1.0 - x / 2.0 + x * x / 6.0, -np.expm1(-safe) / safe)
        phi2 = np.where(small, 0.5 - x / 6.0 + x * x / 24.0,
                        (np.expm1(-safe) + safe) / (safe * safe))
        u = r @ w
        u_inv = w.T @ np.linalg.inv(r)
        return (u * phi1) @ u_inv, (u * phi2) @ u_inv

    @staticmethod
    def _rows(bm: np.ndarray, cm: np.ndarray, phi: Optional[tuple]) -> tuple:
        """Return the transition's B and C of the v row, then of the q row (see the module)."""
        if phi is None:
            return bm, cm, bm, cm
        p1, p2 = phi
        return p1 @ bm, p1 @ cm, 2.0 * p2 @ bm, 2.0 * p2 @ cm

    def _decay(self, delta: float) -> float:
        return math.exp(-delta / self.correlation_time)

    def _matrices(self, delta: float, bm: np.ndarray, cm: np.ndarray,
                  bq: Optional[np.ndarray] = None, cq: Optional[np.ndarray] = None) -> tuple:
        """
        Return A and Q (3n, 3n; blocks q, v, d) over ``delta``.

        :param bm: the v row's B (and Q's)
        :param cm: the v row's C
        :param bq: the q row's B (default ``bm``)
        :param cq: the q row's C (default ``cm``)
        """
        bq = bm if bq is None else bq
        cq = cm if cq is None else cq
        n = self.n
        cached = getattr(self, '_cache', None)
        # the stamps repeat the same Delta up to rounding (1e-12 relative): keep the last
        if cached is None or abs(cached[0] - delta) > 1e-12 * delta:
            # what depends on Delta only: A's constant blocks, Q1 and Q's d-d block
            a = np.eye(3 * n)
            a[2 * n:, 2 * n:] *= self._decay(delta)
            q1 = process_noise(delta, 1.0)
            q = np.zeros((3 * n, 3 * n))
            q[2 * n:, 2 * n:] = q1[2, 2] * np.diag(self.gains)
            cached = (delta, a, q1[:2, :2, None, None], q1[:2, 2, None, None], q,
                      delta * np.eye(n), np.eye(n))
            self._cache = cached
        delta, a, q1_top, q1_side, q, delta_eye, eye = cached
        a[:n, n:2 * n] = delta_eye - (0.5 * delta * delta) * cq
        a[n:2 * n, n:2 * n] = eye - delta * cm
        a[n:2 * n, 2 * n:] = delta * bm
        a[:n, 2 * n:] = (0.5 * delta * delta) * bq
        # the white noise w of d through B: block (i, j) of the 3 x 3 pattern is Q1_ij times
        # B S B' (i, j in q, v), B S (i in q, v; j = d) or S (both d)
        bs = bm * self.gains
        q[:2 * n, :2 * n] = (q1_top * (bs @ bm.T)[None, None]).transpose(0, 2, 1, 3) \
            .reshape(2 * n, 2 * n)
        q[:2 * n, 2 * n:] = (q1_side * bs[None]).reshape(2 * n, n)
        q[2 * n:, :2 * n] = q[:2 * n, 2 * n:].T
        return a, q

    def _gains_changed(self) -> None:
        self._cache = None

    def steady_state_gains(self, period: Optional[float] = None) -> np.ndarray:
        """
        Return the steady-state gain at rest at the neutral pose, per joint, shape (n, 3).

        Row j: the gains of q_j, v_j and d_j on joint j's innovation (the full gain couples
        the joints; :meth:`_steady` returns it).

        :param period: the sample interval (s); default the estimator's ``period``
        """
        k = self._steady(period)[1]
        n = self.n
        return np.stack([k[[j, n + j, 2 * n + j], j] for j in range(n)])

    def _steady(self, period: Optional[float]) -> tuple:
        period = self.period if period is None else float(period)
        n = self.n
        q0 = np.clip(np.zeros(n), self.model.lower_limit, self.model.upper_limit)
        bm, cm = self._input_gains(q0)
        rows = self._rows(bm, cm, self._phi(period, bm, self._slope))
        self._cache = None   # the cache holds the running Delta's matrices
        a, q = self._matrices(period, *rows)
        a, q = a.copy(), q.copy()
        self._cache = None
        # in the state [q, v, B d] (all kinematic units) the Riccati and Lyapunov equations are
        # well conditioned; the similarity leaves the q and v blocks as they are
        t = np.eye(3 * n)
        t[2 * n:, 2 * n:] = bm
        t_inv = np.linalg.inv(t)
        a_s, q_s = t @ a @ t_inv, t @ q @ t.T
        h = np.hstack([np.eye(n), np.zeros((n, 2 * n))])
        r = self.sigma**2 * np.eye(n)
        p = solve_discrete_are(a_s.T, h.T, q_s, r)
        k_s = p @ h.T @ np.linalg.inv(h @ p @ h.T + r)
        self._steady_scaled = (a_s, k_s, h)
        return a, t_inv @ k_s

    def noise_gain(self, period: Optional[float] = None) -> np.ndarray:
        """
        Return sigma_v / sigma_q at rest (1/s per joint), from the steady-state gain.

        As the kinematic filter's: the steady-state filter x(i) = (I - K H) A x(i-1) + K z(i)
        at rest at the neutral pose (the noise through g(q) neglected); the discrete Lyapunov
        equation gives the state's covariance under white z of unit variance on every joint,
        sigma_v is the square root of its v entries.

        :param period: the sample interval (s); default the estimator's ``period``
        """
        self._steady(period)
        a_s, k_s, h = self._steady_scaled
        n = self.n
        closed = (np.eye(3 * n) - k_s @ h) @ a_s
        cov = solve_discrete_lyapunov(closed, k_s @ k_s.T, method='bilinear')
        return np.sqrt(np.diag(cov)[n:2 * n])

    # -- running -------------------------------------------------------------------------------
    @property
    def P(self) -> np.ndarray:
        """Return each joint's own block of the covariance, (n, 3, 3) ([q, v, d])."""
        n = self.n
        return np.stack([self._pf[np.ix_(i, i)] for i in
                         (np.array([j, n + j, 2 * n + j]) for j in range(n))])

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
        self.x, p = start_state(q, self.estimate, self.sigma, third_var, v_var)
        self._acc_last = np.zeros(self.n)   # rad/s^2, the last prediction's acceleration
        # the full covariance, blocks q, v, d: diagonal at a start
        self._pf = np.diag(np.concatenate([p[:, 0, 0], p[:, 1, 1], p[:, 2, 2]]))

    def _step(self, delta: float, q: np.ndarray, tau: Optional[np.ndarray]) -> None:
        n = self.n
        x = self.x
        q_hat, v_hat, d_hat = x[:, 0], x[:, 1], x[:, 2]
        a_last = self._acc_last
        half = 0.5 * delta
        v_mid = v_hat + half * a_last
        # the friction's slope at the middle's velocity: its Coulomb part varies steeply
        slope = self.model.friction_derivative(v_mid) if self._stiff else None
        bm, cm = self._input_gains(q_hat, slope)
        phi = self._phi(delta, bm, slope) if slope is not None else None
        q_acc = None
        if self.use_model:
            if tau is None:
                tau = self.model.gravity(q_hat)  # no command yet: the arm is held
            # psi + H^-1 d at the interval's middle, the state carried there on the last
            # interval's acceleration (one aba)
            acc = self.model.psi(q_hat + half * (v_hat + 0.5 * half * a_last), v_mid,
                                 tau + d_hat)
            if phi is not None:
                # the friction linearised about the middle's velocity, integrated exactly
                acc_m = acc + half * (cm @ a_last)
                acc, q_acc = phi[0] @ acc_m, 2.0 * phi[1] @ acc_m
            self._acc_last = acc
        else:
            acc = d_hat
        q_acc = acc if q_acc is None else q_acc
        pred = np.empty_like(x)
        pred[:, 0] = q_hat + v_hat * delta + 0.5 * q_acc * delta**2
        pred[:, 1] = v_hat + acc * delta
        pred[:, 2] = d_hat * self._decay(delta)
        a, q_noise = self._matrices(delta, *self._rows(bm, cm, phi))
        p = a @ self._pf @ a.T + q_noise
        # the positions are measured, H = [I 0 0], R = sigma^2 I: R diagonal, so the joints'
        # measurements are taken one after the other (the same update as all at once)
        xf = pred.T.ravel()                     # [q, v, d] blocks
        gain = np.empty((n, 3))
        r = self.sigma**2
        for j in range(n):
            pj = p[:, j].copy()
            kj = pj / (pj[j] + r)
            xf += kj * (q[j] - xf[j])
            p -= np.multiply.outer(kj, pj)
            gain[j] = kj[j::n]
        self._pf = 0.5 * (p + p.T)
        self.last_gain = gain                   # (n, 3): each joint's q, v, d gains on its own
        self.x = xf.reshape(3, n).T
        self.estimate = self.x[:, 1].copy()

    @property
    def disturbance(self) -> np.ndarray:
        """Return the disturbance estimate d^ (N m; rad/s^2 with the model off)."""
        return self.x[:, 2].copy() if self.initialised else np.zeros(self.n)

    @property
    def disturbance_torque(self) -> Optional[np.ndarray]:
        """Return d^ (N m) with the dynamics on; None with them off (d is then rad/s^2)."""
        return self.disturbance if self.use_model else None
