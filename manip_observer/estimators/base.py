"""
The interface every joint-velocity estimator implements, and its shared constants.

Every estimator is fed, sample by sample, the measurement time t(i) (s), the measured joint
positions q(i) (rad) and the effort tau(i-1) applied over [t(i-1), t(i)] (N m; None when no
command has been applied yet, which the model-based ones read as "the arm is held": g(q)).
It returns its velocity estimate at t(i) (rad/s). The node, the bag replay and the offline
experiment all drive estimators through :meth:`VelocityEstimator.update` only.
"""

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any, Dict, Optional, Sequence, Tuple

import numpy as np

from ..core.model import ArmModel, ModelError, per_joint
from ..core.safety import check_rate, SafetyError, worst_damping_rate, worst_friction_rate
from ..core.sensor import NOMINAL_NOISE_STDDEV_DEG

#: the explicit laws diverge where a rate times Delta reaches this (the checks keep it at 1)
STABILITY_BOUND = 2.0
#: the sample interval the gains are checked against by default (s), 150 Hz
NOMINAL_PERIOD = 1.0 / 150.0


@dataclass(frozen=True)
class Setting:
    """
    A parameter an estimator reads: its gains, or one of its options.

    The fields are those of the nodes' parameter tables (``config.tables.Param``), which are
    generated from these. A setting two estimators share is the same object in both classes.
    """

    name: str   # the parameter, in the observer's section of the parameter file
    kind: str   # its type: bool | integer | double | string | double[]
    description: str
    default: Any = None
    keyword: str = ''   # the estimator's option it sets; '' = ``name`` (unused for the gains)
    read_only: bool = True
    low: Optional[float] = None    # inclusive range of a scalar
    high: Optional[float] = None
    default_doc: str = ''
    choices: Tuple[str, ...] = ()
    #: a parameter every node shares (the ``/**`` section, ``config.tables.SHARED``), read by
    #: the estimator but not its own
    shared: bool = False

    @property
    def option(self) -> str:
        """Return the estimator's keyword this setting sets."""
        return self.keyword or self.name


def gains_setting(name: str, description: str, default_doc: str) -> Setting:
    """Return the setting of an estimator's gains: a tunable list, one per joint or one."""
    return Setting(name, 'double[]', description, read_only=False, default_doc=default_doc)


#: the gains of the paper's two estimators (the observer and filtered_diff share them)
PAPER_GAINS = gains_setting(
    'gains', '1/s per joint (or one for all): K of the observer, a of filtered_diff; checked '
    f'for stability at the sample_period (default {NOMINAL_PERIOD * 1e3:.3f} ms)',
    '[20.0, 30.0] on a two-joint arm, 20 per joint otherwise')
#: the sensor's position noise, the Kalman filters' measurement noise (a shared parameter)
POSITION_NOISE = Setting(
    'position_noise_stddev_deg', 'double', "degrees, the sensor's position noise sigma",
    NOMINAL_NOISE_STDDEV_DEG, shared=True)


class VelocityEstimator(ABC):
    """
    Estimate joint velocities from sampled joint positions (and, optionally, efforts).

    Subclasses set ``name``, ``needs_effort``, ``GAINS`` (the parameter of their gains) and
    ``OPTIONS`` (their own settings beyond the gains: name, type, default, description), and
    implement :meth:`_check_stability`, :meth:`_step` and, when they keep more state than the
    velocity, :meth:`_start`. ``gain_key`` and ``options`` follow from ``GAINS`` and
    ``OPTIONS``; the parameter tables, the parameter file's reading and the nodes take them from
    the class (``estimators.ESTIMATORS``), so a new estimator is its module and its line there.
    """

    name = ''
    needs_effort = False
    #: the parameter holding the gains (observer section)
    GAINS: Setting = PAPER_GAINS
    #: the estimator's own settings beyond the gains
    OPTIONS: Tuple[Setting, ...] = ()
    #: the name of the gains' parameter (``GAINS.name``)
    gain_key = PAPER_GAINS.name
    #: the options as keyword arguments and their defaults: {keyword: default} (from ``OPTIONS``)
    options: Dict[str, Any] = {}
    #: what the gains are, with their unit (for messages and ``-h``)
    gain_doc = '1/s'

    def __init_subclass__(cls, **kwargs: Any) -> None:
        """Derive ``gain_key`` and ``options`` from the class's ``GAINS`` and ``OPTIONS``."""
        super().__init_subclass__(**kwargs)
        cls.gain_key = cls.GAINS.name
        cls.options = {s.option: s.default for s in cls.OPTIONS}

    def __init__(self, model: ArmModel, gains: Optional[Sequence[float]] = None, *,
                 unsafe: bool = False, period: float = NOMINAL_PERIOD, **options: Any):
        """
        Create an estimator for ``model``'s joints.

        :param model: the arm (its ``joint_names`` fix the order of every vector)
        :param gains: one per joint or one for all (unit: ``gain_doc``); default the class's
        :param unsafe: skip the stability check of the gains (positivity and finiteness are
            still checked): for studies that run unstable settings on purpose
        :param period: the sample interval the gains are checked at (s)
        :param options: the estimator's own settings (see ``options``)
        :raises ModelError: on bad gains or an unknown or bad option
        """
        unknown = sorted(set(options) - set(self.options))
        if unknown:
            known = ', '.join(self.options) or 'none'
            raise ModelError(f'{self.name}: unknown option {", ".join(unknown)} (known: {known})')
        if not (np.isfinite(period) and period > 0.0):
            raise ModelError(f'{self.name}: sample period must be > 0 s, got {period}')
        self.model = model.fork()
        self.n = model.nv
        self.unsafe = bool(unsafe)
        self.period = float(period)
        self.settings: Dict[str, Any] = {**self.options, **options}
        self._configure()
        self.gains = self.check_gains(gains)
        self.t_prev: Optional[float] = None
        self.q_prev = np.zeros(self.n)
        self.estimate = np.zeros(self.n)
        self._start_velocity = np.zeros(self.n)

    def _configure(self) -> None:
        """Check and convert ``self.settings`` (called before the gains are checked)."""

    # -- gains ---------------------------------------------------------------------------------
    def default_gains(self) -> np.ndarray:
        """Return the gains used when none are given."""
        return np.full(self.n, 20.0)

    def check_gains(self, gains: Optional[Sequence[float]],
                    period: Optional[float] = None) -> np.ndarray:
        """
        Validate gains and return them per joint; nothing is changed.

        :param gains: one per joint, one for all, or None for the defaults
        :param period: the sample interval the discrete law must be stable at (s); default
            the estimator's ``period``
        :raises ModelError: on a wrong count, a non-finite or non-positive value, or (unless
            ``unsafe``) an unstable discrete law
        """
        if gains is None or len(gains) == 0:
            return self.default_gains()
        k = per_joint(gains, self.model.joint_names, f'{self.name} gains')
        if not np.all(np.isfinite(k)):
            raise ModelError(f'{self.name} gains: must be finite, got {k.tolist()}')
        if np.any(k <= 0.0):
            raise ModelError(f'{self.name} gains: must be > 0, got {k.tolist()}')
        if not self.unsafe:
            self._check_stability(k, self.period if period is None else period)
        return k

    @abstractmethod
    def _check_stability(self, k: np.ndarray, period: float) -> None:
        """Raise ModelError when gains ``k`` make the discrete law unstable at ``period``."""

    def set_gains(self, gains: Sequence[float], period: Optional[float] = None) -> None:
        """Replace the gains after :meth:`check_gains` accepted them (the state is kept)."""
        self.gains = self.check_gains(gains, period)
        self._gains_changed()

    def _gains_changed(self) -> None:
        """Recompute what depends on the gains (e.g. a steady-state filter gain)."""

    def describe(self) -> str:
        """Return what the start-up line says of the estimator beyond its name and gains."""
        return ''

    # -- noise ---------------------------------------------------------------------------------
    def noise_gain(self, period: Optional[float] = None) -> np.ndarray:
        """
        Return, per joint, sigma_v / sigma_q at rest: estimate noise over white position noise.

        The steady-state ratio of the estimate's standard deviation (rad/s) to that of white
        position noise (rad) sampled every ``period`` seconds, the arm at rest and held. This
        base version measures it on a simulated still arm; estimators with a closed form
        override it.

        :param period: the sample interval (s); default the estimator's ``period``
        :returns: 1/s per joint
        """
        period = self.period if period is None else float(period)
        return measured_noise_gain(self, period)

    # -- running -------------------------------------------------------------------------------
    @property
    def initialised(self) -> bool:
        """Return whether a first sample has been taken."""
        return self.t_prev is not None

    @property
    def disturbance_torque(self) -> Optional[np.ndarray]:
        """
        Return the estimated model error torque d^ (N m per joint), or None without one.

        Only an estimator with a disturbance state in N m has one (``model_kf`` with its
        dynamics on); the controller can cancel it (``disturbance_feedforward``).
        """
        return None

    def reset(self, velocity: Optional[Sequence[float]] = None) -> None:
        """
        Forget the state: the next sample starts the estimator again.

        :param velocity: the velocity it starts from (rad/s per joint); default zeros
        """
        start = np.zeros(self.n) if velocity is None else np.asarray(velocity, dtype=float)
        if start.shape != (self.n,) or not np.all(np.isfinite(start)):
            raise ModelError(f'{self.name} reset: need {self.n} finite velocities, got '
                             f'{np.asarray(velocity).tolist()}')
        self.t_prev = None
        self._start_velocity = start.copy()
        self.estimate = start.copy()

    def update(self, t: float, q: np.ndarray, tau: Optional[np.ndarray] = None) -> np.ndarray:
        """
        Take one sample and return the velocity estimate at ``t``.

        The caller guarantees a finite ``q`` and ``t`` strictly after the previous sample (the
        validation in :mod:`manip_observer.core.validation` does that).

        :param t: sample time (s)
        :param q: measured joint positions (rad)
        :param tau: effort applied over [t_prev, t] (N m), None before any command
        :returns: the estimate (rad/s); a copy
        """
        q = np.asarray(q, dtype=float)
        if self.t_prev is None:
            self.estimate = self._start_velocity.copy()
            self._start(q)
        else:
            delta = t - self.t_prev
            self._step(delta, q, tau)
        self.t_prev = t
        self.q_prev = q
        return self.estimate.copy()

    def _start(self, q: np.ndarray) -> None:
        """
        Start from the first sample ``q`` (rad); ``self.estimate`` holds the start velocity.

        Must not overwrite ``self.estimate``: a restart may give a non-zero start velocity.
        """

    @abstractmethod
    def _step(self, delta: float, q: np.ndarray, tau: Optional[np.ndarray]) -> None:
        """Advance the estimate over ``delta`` seconds to the sample ``q``."""


def measured_noise_gain(est: VelocityEstimator, period: float, samples: int = 20000,
                        seed: int = 12345) -> np.ndarray:
    """
    Measure sigma_v / sigma_q of a copy of ``est`` on a still, held arm with white noise.

    :param est: the estimator (its class, gains and settings are copied; it is not changed)
    :param period: the sample interval (s)
    :param samples: how many samples; the first tenth is dropped as the start transient
    :param seed: the noise seed
    :returns: 1/s per joint
    """
    clone = type(est)(est.model, est.gains, unsafe=True, period=period, **est.settings)
    arm = clone.model
    q0 = np.clip(np.zeros(clone.n), arm.lower_limit, arm.upper_limit)
    tau = arm.gravity(q0)
    sigma = np.deg2rad(NOMINAL_NOISE_STDDEV_DEG)  # rad
    rng = np.random.default_rng(seed)
    noise = sigma * rng.standard_normal((samples, clone.n))
    out = np.empty((samples, clone.n))
    for i in range(samples):
        out[i] = clone.update(i * period, q0 + noise[i], tau)
    return np.std(out[samples // 10:], axis=0) / sigma


#: the Newton iterations of :func:`implicit_friction_step` past its first, linearised step
FRICTION_NEWTON_STEPS = 3


def implicit_friction_step(model: ArmModel, h: np.ndarray, x: np.ndarray, step: np.ndarray,
                           delta: float) -> np.ndarray:
    """
    Return the increment d of a velocity x whose friction is taken implicitly.

    ``step`` is an explicit Euler increment of x holding -Delta H^-1 f(x); the returned d solves
    H d + Delta [f(x + d) - f(x)] = H step, i.e. the friction evaluated at the step's end
    (backward Euler on the friction, the rest of the step explicit). It is stable for any
    friction over inertia: the light wrist of a real arm has 10^2-10^3 1/s, where the explicit
    step diverges past 2 / Delta. The first try is the step linearised with the friction's
    slope at rest, D = F + F_c / v_s: (H + Delta D)^-1 H step, exact for a viscous friction and
    a contraction for any friction of slope at most D. With a Coulomb term, Newton iterations
    (H + Delta diag(f'(x + d))) then solve the equation, each kept only if it lowers the
    residual (a Newton step on tanh alone can overshoot).

    :param model: the arm (its friction f, f' and slope at rest)
    :param h: H at the step's configuration (kg m^2)
    :param x: the velocity at the step's start (rad/s)
    :param step: the explicit increment (rad/s)
    :param delta: the step (s)
    :returns: the increment (rad/s)
    """
    rhs = h @ step
    lhs = h.copy()
    lhs.flat[::h.shape[0] + 1] += delta * model.friction_slope()
    d = np.linalg.solve(lhs, rhs)
    if model.linear_friction:
        return d
    f0 = model.friction(x)
    residual = h @ d + delta * (model.friction(x + d) - f0) - rhs
    size = float(np.linalg.norm(residual))
    tol = 1e-12 * (float(np.linalg.norm(rhs)) + 1e-300)
    for _ in range(FRICTION_NEWTON_STEPS):
        if size <= tol:
            break
        trial = d - np.linalg.solve(h + np.diag(delta * model.friction_derivative(x + d)),
                                    residual)
        r_trial = h @ trial + delta * (model.friction(x + trial) - f0) - rhs
        s_trial = float(np.linalg.norm(r_trial))
        if not s_trial < size:
            break
        d, residual, size = trial, r_trial, s_trial
    return d


#: the ``friction_step`` option: eq. (5)'s explicit friction, the implicit step
#: (:func:`implicit_friction_step`), or the explicit one where it is stable by a margin
FRICTION_STEPS = ('explicit', 'implicit', 'auto')
#: ``auto`` takes the explicit step while Delta lambda_max(H^-1 f') stays at or below this over
#: the joint range (the explicit step's friction damping diverges at :data:`STABILITY_BOUND`)
EXPLICIT_FRICTION_BOUND = 1.0
#: the ``friction_step`` setting (the observer and full_order share it)
FRICTION_STEP = Setting(
    'friction_step', 'string',
    'observer, full_order: how the friction enters the discrete law: explicit (eq. (5) '
    'as printed; refused where unstable), implicit (backward Euler on the friction: '
    'stable for any friction over inertia, a light wrist) or auto (explicit where the '
    "largest Delta lambda_max(H^-1 f') over the joint range is at most 1 and the gains "
    'keep it stable, implicit otherwise); the start-up line says which', 'auto',
    choices=FRICTION_STEPS)


class FrictionStep:
    """
    The ``friction_step`` option of an estimator that can take its friction implicitly.

    ``explicit`` is the law as printed: its friction damping leaves 1 - Delta H^-1 f' per step,
    stable only while Delta lambda_max(H^-1 f') < 2 for the whole arm (H^-1 f' couples the
    joints). ``implicit`` takes it by :func:`implicit_friction_step`, stable for any friction
    over inertia (a real arm's light wrist). ``auto`` takes the explicit step where
    Delta lambda_max(H^-1 f'), the largest over ``ArmModel.configurations()``, is at most
    :data:`EXPLICIT_FRICTION_BOUND` and the gains pass the explicit step's check, the implicit
    one otherwise. Without friction the two steps are the same. A class using it calls
    :meth:`_configure_friction_step` from ``_configure`` and implements
    :meth:`_explicit_refusal`.
    """

    def _configure_friction_step(self) -> None:
        mode = self.settings['friction_step']
        if mode not in FRICTION_STEPS:
            raise ModelError(f'{self.name}: friction_step must be one of '
                             f'{", ".join(FRICTION_STEPS)}, got {mode!r}')
        self.friction_mode = mode
        # the model is fixed for the estimator's life: whether it has friction, how stiff
        self._frictional = bool(np.any(self.model.friction_slope() > 0.0))
        self.max_friction_rate = worst_friction_rate(self.model)   # 1/s, max lambda(H^-1 f')
        self._worst_damping = worst_damping_rate(self.model)       # 1/s, max (H^-1 f')_jj
        # H^-1(q) f' at the configurations the explicit step is checked at (1/s)
        slope = np.diag(self.model.friction_slope())
        self._hinv_slopes = [np.linalg.solve(self.model.inertia(q), slope)
                             for q in self.model.configurations()] if self._frictional else []
        self._explicit: Optional[bool] = None   # the step the gains take; None: not yet known

    def friction_figure(self, period: Optional[float] = None) -> float:
        """
        Return Delta lambda_max(H^-1 f'), the largest over the joint range (dimensionless).

        :param period: Delta (s); default the estimator's ``period``
        """
        return (self.period if period is None else float(period)) * self.max_friction_rate

    def _explicit_refusal(self, k: np.ndarray, period: float) -> Optional[str]:
        """Return why gains ``k`` at ``period`` make the explicit step unstable, or None."""
        raise NotImplementedError

    def _rate_refusal(self, what: str, rate: np.ndarray, period: float) -> Optional[str]:
        # check_rate's line, as a reason rather than a raise
        try:
            check_rate(what, self.model, rate, period)
        except SafetyError as exc:
            return str(exc)
        return None

    def explicit_for(self, k: np.ndarray, period: float) -> bool:
        """Return whether gains ``k`` at ``period`` take the explicit friction step."""
        if not self._frictional or self.friction_mode == 'explicit':
            return True
        if self.friction_mode == 'implicit':
            return False
        return (self.friction_figure(period) <= EXPLICIT_FRICTION_BOUND
                and self._explicit_refusal(k, period) is None)

    @property
    def friction_step(self) -> str:
        """Return the step taken with the current gains: ``explicit`` or ``implicit``."""
        return 'explicit' if self.explicit_for(self.gains, self.period) else 'implicit'

    def check_gains(self, gains: Optional[Sequence[float]],
                    period: Optional[float] = None) -> np.ndarray:
        """
        Validate gains as the estimator does; with ``friction_step: explicit``, for that step.

        The explicit step asked for is refused where it is unstable, the default gains
        included (``auto`` takes the implicit step there instead).

        :param gains: one per joint, one for all, or None for the defaults
        :param period: the sample interval (s); default the estimator's ``period``
        :raises ModelError: see :meth:`VelocityEstimator.check_gains`, and on an unstable
            explicit step asked for
        """
        k = super().check_gains(gains, period)
        if not self.unsafe and self._frictional and self.friction_mode == 'explicit':
            reason = self._explicit_refusal(k, self.period if period is None else period)
            if reason is not None:
                raise ModelError(f'{reason} (friction_step explicit; implicit or auto take the '
                                 'friction implicitly)')
        return k

    def _gains_changed(self) -> None:
        super()._gains_changed()
        self._explicit = None

    def _explicit_step(self) -> bool:
        # the step the gains take, worked out once per gain set (not on every sample)
        if self._explicit is None:
            self._explicit = self.explicit_for(self.gains, self.period)
        return self._explicit

    def describe(self) -> str:
        """Return the friction step taken and the figure it was chosen by."""
        return (f'friction step {self.friction_step} '
                f'(max Δ·λ(H⁻¹f′) = {self.friction_figure():.2f})')
