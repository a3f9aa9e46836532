"""
One estimation path: validation, the held effort and an estimator, sample by sample.

``observer_node``, ``replay_bag``, ``tune_estimator`` and ``run_experiment`` all build their
:class:`EstimationPipeline` from one :class:`PipelineSettings` (made from the parameter file's
observer section by :func:`manip_observer.config.params.pipeline_settings`) and feed it
measurements and effort commands, so the same settings and messages give the same estimates.

Beyond the format checks of :mod:`manip_observer.core.validation`, the pipeline guards against
values that are finite but absurd (:class:`Guards`): positions outside the URDF limits, samples
farther from the estimator's prediction than the arm can move in one sample (outliers, with
re-acquisition after a run of mutually consistent ones), efforts beyond the URDF limits
(clamped, as the arm clamps them), efforts that stopped arriving (the kinematic fallback takes
over), estimates beyond ``max_velocity`` or not finite (restart from a least-squares slope),
and a stuck sensor.
"""

from collections import Counter, deque
from dataclasses import dataclass, field
import math
from typing import Any, Dict, List, Optional, Sequence

import numpy as np

from ..core.controller import ABSURD_EFFORT_SHARE, beyond_limit
from ..core.effort import HeldEffort
from ..core.model import ArmModel, ModelError, per_joint
from ..core.monitors import slope, StuckDetector
from ..core.sensor import NOMINAL_NOISE_STDDEV_DEG
from ..core.validation import all_true, check_effort, DEFAULT_MAX_GAP, JointStateValidator
from ..estimators import FilteredDifferentiator, make_estimator, NOMINAL_PERIOD, VelocityEstimator


#: s, default of Guards.effort_timeout: 25 periods of the 250 Hz controller
EFFORT_TIMEOUT = 0.1


#: where the effort the model uses comes from: the command topic or joint_states' effort field
EFFORT_SOURCES = ('command', 'joint_states')


@dataclass
class Guards:
    """
    The pipeline's magnitude and consistency checks; a zero disables a time-out.

    The defaults suit a 150 Hz potentiometer arm; the nodes take them from parameters.
    """

    noise_stddev: float = math.radians(NOMINAL_NOISE_STDDEV_DEG)  # rad, the sensor's sigma
    position_margin: float = 0.05       # rad outside the URDF limits still accepted
    # rad past that still accepted, flagged, when it continues an accepted history
    limit_overshoot: float = 0.5
    outlier_sigmas: float = 6.0         # k: the gate is (velocity limit) Delta + k sigma
    reacquire_samples: int = 5          # consecutive consistent outliers that re-acquire
    effort_timeout: float = EFFORT_TIMEOUT  # s; an older effort is not taken as applied
    max_velocity: Optional[Sequence[float]] = None  # rad/s; None: the URDF velocity limits
    max_clock_skew: float = 1.0         # s between a stamp and its receipt time
    stuck_timeout: float = 0.5          # s
    slope_samples: int = 8              # samples of the least-squares restart velocity
    fallback_gains: Optional[Sequence[float]] = None  # 1/s, the kinematic fallback's a


@dataclass
class PipelineSettings:
    """
    Everything an :class:`EstimationPipeline` is built from, but the arm.

    One object from the parameter file's observer section, the same for the node, the replay,
    the tuner and the experiment: a setting the file gives reaches every one of them.
    """

    estimator: str = 'observer'
    gains: Optional[Sequence[float]] = None  # the estimator's unit; None: its default
    options: Dict[str, Any] = field(default_factory=dict)  # the estimator's own settings
    guards: Guards = field(default_factory=Guards)
    max_gap: float = DEFAULT_MAX_GAP         # s
    period: float = NOMINAL_PERIOD           # s, the sample interval gains are checked at
    effort_source: str = 'command'           # one of EFFORT_SOURCES
    unsafe: bool = False                     # skip the gains' stability check (studies)

    def build(self, model: ArmModel) -> 'EstimationPipeline':
        """
        Return a fresh pipeline of these settings on ``model``.

        :param model: the arm
        :raises ModelError: on an unknown estimator or effort source, or refused gains
        """
        return EstimationPipeline(model, self.estimator, self.gains, self.max_gap,
                                  unsafe=self.unsafe, period=self.period,
                                  options=dict(self.options), guards=self.guards,
                                  effort_source=self.effort_source)


@dataclass
class Estimate:
    """One accepted sample and its velocity estimate."""

    t: float            # s, the measurement's stamp
    q: np.ndarray       # rad, the measured position used (model order)
    v: np.ndarray       # rad/s, the estimate
    restart: str = ''   # why the estimator started again at this sample, if it did
    flag: str = ''      # 'stale_effort' when the kinematic fallback gave it
    # N m, the estimator's model error torque (model_kf); None without one, after a restart
    # and from the kinematic fallback
    d: Optional[np.ndarray] = None


class EstimationPipeline:
    """Validate joint states and effort commands, hold the effort, run the estimator."""

    def __init__(self, model: ArmModel, estimator: str = 'observer',
                 gains: Optional[Sequence[float]] = None, max_gap: float = DEFAULT_MAX_GAP, *,
                 unsafe: bool = False, period: float = NOMINAL_PERIOD,
                 options: Optional[Dict[str, Any]] = None, guards: Optional[Guards] = None,
                 effort_source: str = 'command'):
        """
        Create the pipeline.

        :param model: the arm; its ``joint_names`` give the order of q, v and effort commands
        :param estimator: an estimator name (see :data:`manip_observer.estimators.ESTIMATORS`)
        :param gains: the estimator's gains, one per joint or one for all
        :param max_gap: seconds; a longer gap or backward jump restarts the estimator
        :param unsafe: skip the gains' stability check (studies of unstable settings only)
        :param period: the sample interval the gains are checked at (s)
        :param options: the estimator's own settings (see ``options`` of its class)
        :param guards: the magnitude checks; default :class:`Guards` ()
        :param effort_source: ``command``: efforts come from :meth:`add_effort`;
            ``joint_states``: from the ``effort`` argument of :meth:`add_joint_state` (the
            measured effort of each sample, held from its stamp until the next sample)
        :raises ModelError: on an unknown effort source (and see ``make_estimator``)
        """
        if effort_source not in EFFORT_SOURCES:
            raise ModelError(f'effort_source: {effort_source!r} is not one of '
                             f'{", ".join(EFFORT_SOURCES)}')
        self.effort_source = effort_source
        self.model = model
        self.guards = g = guards or Guards()
        self.estimator: VelocityEstimator = make_estimator(
            estimator, model, gains, unsafe=unsafe, period=period, **(options or {}))
        self.validator = JointStateValidator(
            model.joint_names, max_gap, lower=model.lower_limit, upper=model.upper_limit,
            margin=g.position_margin, max_clock_skew=g.max_clock_skew,
            overshoot=g.limit_overshoot)
        self.effort = HeldEffort(model.nv)
        self.effort_limit = np.where(model.effort_limit > 0, model.effort_limit, np.inf)
        vmax = model.velocity_limit if g.max_velocity is None else \
            per_joint(g.max_velocity, model.joint_names, 'max_velocity')
        self.max_velocity = np.where(np.isfinite(vmax) & (vmax > 0), vmax, np.inf)
        # the per-sample checks fused: |x| <= bound with every bound finite (an infinite limit
        # as the largest float) is one test of "finite and within the limit"; only a failed
        # test looks for which it was
        big = np.finfo(float).max
        self._effort_bound = np.minimum(self.effort_limit, big)
        self._speed_bound = np.minimum(self.max_velocity, big)
        self._gated = bool(np.isfinite(self.max_velocity).any())
        # the kinematic estimate a model-based estimator falls back to without a fresh effort
        self.kinematic: Optional[VelocityEstimator] = None
        if self.estimator.needs_effort:
            self.kinematic = FilteredDifferentiator(model, g.fallback_gains, period=period)
        self.stuck = StuckDetector(model, g.stuck_timeout,
                                   still_band=max(6.0 * g.noise_stddev, 2e-3))
        self._history: deque = deque(maxlen=max(2, g.slope_samples))
        self._pending: List[tuple] = []   # consecutive outliers consistent with each other
        self._last_effort: Optional[float] = None
        self.effort_stale = False
        self.effort_rejected: Counter = Counter()
        self.estimate_rejected: Counter = Counter()
        self.events: Counter = Counter()  # what the guards did, apart from rejections
        self.past_limit = ''   # the joints the last accepted sample has past their limits
        self.effort_accepted = 0
        self.last_rejection = ''

    @property
    def rejected(self) -> Counter:
        """Return rejections by reason: joint states, effort commands and estimates together."""
        return self.validator.rejected + self.effort_rejected + self.estimate_rejected

    def checked_effort(self, values: Sequence[float]) -> Optional[np.ndarray]:
        """
        Return an effort command clamped to the effort limits, or None when it is refused.

        :param values: N m per joint, in model order
        :returns: a copy, clamped (counted as ``effort_clamped``); None for a refused one
            (counted as ``effort_length``, ``effort_non_finite``, or ``effort_beyond_limit``
            beyond the limit by more than ``ABSURD_EFFORT_SHARE``; :attr:`last_rejection` says
            why)
        """
        tau = np.array(values, dtype=float).ravel()  # a copy: the signal keeps it
        if tau.size != self.model.nv or not all_true(np.abs(tau) <= self._effort_bound):
            verdict = check_effort(tau, self.model.nv)
            if not verdict.ok:
                self.effort_rejected[verdict.reason] += 1
                self.last_rejection = verdict.detail
                return None
            if beyond_limit(tau, self.effort_limit).any():
                # absurd (core.controller.ABSURD_EFFORT_SHARE): the arm refuses it and holds
                # the previous command, and so is it taken here
                self.effort_rejected['effort_beyond_limit'] += 1
                self.last_rejection = 'an effort beyond the URDF limit by more than ' \
                    f'{ABSURD_EFFORT_SHARE:.0%}'
                return None
            self.events['effort_clamped'] += 1  # the arm applies no more than its limit
            tau = np.clip(tau, -self.effort_limit, self.effort_limit)
        return tau

    def add_effort(self, t: float, values: Sequence[float]) -> bool:
        """
        Take an effort command that holds from ``t`` (s) on, through :meth:`checked_effort`.

        :param t: when the command takes effect (s)
        :param values: N m per joint, in model order
        :returns: whether it was accepted (clamped or not)
        """
        tau = self.checked_effort(values)
        if tau is None:
            return False
        if self.estimator.needs_effort:
            # only a model-based estimator reads the held signal (and prunes it): for the
            # others a command is checked and counted, not kept
            self.effort.add(t, tau, copy=False)
        self._last_effort = t if self._last_effort is None else max(self._last_effort, t)
        self.effort_accepted += 1
        return True

    def _applied_effort(self, t0: float, t1: float) -> Optional[np.ndarray]:
        first = self.effort.first_time
        if first is None or first >= t1:
            return None  # no command yet: the estimator takes the arm as held, g(q)
        before = None
        if first > t0:
            before = self.model.gravity(self.estimator.q_prev)
        return self.effort.mean(t0, t1, before=before)

    def reject(self, reason: str, detail: str) -> None:
        """Count a rejection of ``reason`` and say why in :attr:`last_rejection`."""
        self.validator.rejected[reason] += 1
        self.last_rejection = f'{reason} ({detail})'

    def _restart_velocity(self, fallback: Optional[np.ndarray]) -> np.ndarray:
        v = slope(list(self._history))
        if v is None or not np.all(np.isfinite(v)):
            v = fallback if fallback is not None else np.zeros(self.model.nv)
        return v

    def _within(self, dq: np.ndarray, dt: float, noise: float) -> bool:
        """Return whether every |dq| (rad) <= max_velocity dt + noise (dt in s, noise rad)."""
        return all_true(np.abs(dq) <= self.max_velocity * dt + noise)

    def _gate(self, stamp: float, q: np.ndarray) -> str:
        """Return '' to accept ``q``, 'outlier' to reject it, 'reacquired' to restart on it."""
        est, g = self.estimator, self.guards
        if not est.initialised or g.outlier_sigmas <= 0:
            return ''
        if not self._gated:
            # no finite velocity limit: every finite sample is within the gate
            self._pending.clear()
            return ''
        noise = g.outlier_sigmas * g.noise_stddev
        dt = stamp - est.t_prev
        predicted = est.q_prev + est.estimate * dt
        if self._within(q - predicted, dt, noise):
            self._pending.clear()
            return ''
        if len(self._history) >= 2 and not self._pending:
            # the sample before may have been the outlier (a spike inside the gate): a sample
            # that agrees with the one before that is good, and is taken
            t_2, q_2 = self._history[-2]
            if self._within(q - q_2, stamp - t_2, noise):
                self.events['accepted_after_spike'] += 1
                return ''
        if self._pending:
            t_p, q_p = self._pending[-1]
            if not self._within(q - q_p, stamp - t_p, noise):
                self._pending.clear()
        self._pending.append((stamp, q))
        if len(self._pending) < max(1, g.reacquire_samples):
            return 'outlier'
        return 'reacquired'

    def _joint_state_effort(self, names: Sequence[str],
                            effort: Optional[Sequence[float]]) -> 'Optional[np.ndarray] | str':
        """Return the sample's effort in model order, None to leave it to the validator, or ''."""
        idx, _ = self.validator._indices(names)
        if idx is None:
            return None
        effort = () if effort is None else effort
        tau = self.validator.in_model_order(names, effort)
        if tau is None:   # not one value per name
            self.reject('effort_missing', f'{len(effort)} effort values for {len(names)} '
                        'joints (effort_source joint_states)')
            return ''
        if not np.isfinite(tau).all():
            self.reject('effort_non_finite', 'joint_states effort with non-finite values')
            return ''
        return tau

    def add_joint_state(self, stamp: float, names: Sequence[str], positions: Sequence[float],
                        received: Optional[float] = None,
                        effort: Optional[Sequence[float]] = None) -> Optional[Estimate]:
        """
        Take one joint-state sample.

        :param stamp: sample time (s)
        :param names: the message's joint names (any order; extra joints ignored)
        :param positions: the message's positions (rad)
        :param received: when the message was received (s, the clock efforts are held on);
            given, a zero stamp or one farther than ``max_clock_skew`` from it is rejected
        :param effort: the message's effort (N m, in the order of ``names``); with
            ``effort_source`` ``joint_states`` a sample without one per name, or with a
            non-finite one, is rejected (``effort_missing``, ``effort_non_finite``)
        :returns: the estimate, or None when the sample was rejected (``last_rejection`` says
            why; the counter by reason is :attr:`rejected`)
        """
        tau_js = None
        if self.effort_source == 'joint_states':
            tau_js = self._joint_state_effort(names, effort)
            if isinstance(tau_js, str):
                return None
        verdict = self.validator.check(stamp, names, positions, received)
        if not verdict.ok:
            self.last_rejection = f'{verdict.reason} ({verdict.detail})'
            return None
        if tau_js is not None:
            # the measured effort holds from this sample on: it is the one applied over the
            # interval to the next sample
            self.add_effort(stamp, tau_js)
        q = verdict.q
        if verdict.past_limit:
            self.events['past_limit'] += 1   # seen, and reported: the arm is past its limits
        self.past_limit = verdict.past_limit
        est, kin = self.estimator, self.kinematic
        restart = verdict.restart
        if restart:
            self._restart_all(None)
        gate = self._gate(stamp, q)
        if gate == 'outlier':
            dev = np.abs(q - est.q_prev)
            self.reject('outlier', f'{float(np.max(dev)):.4g} rad from the prediction')
            return None
        if gate == 'reacquired':
            # a run of consistent samples: the arm did move; start again on them
            self._history = deque(self._pending, maxlen=self._history.maxlen)
            self._pending = []
            self._restart_all(self._restart_velocity(None))
            self.events['reacquired'] += 1
            restart = 'reacquired'
        v_kin = kin.update(stamp, q) if kin is not None else None
        tau = None
        stale = False
        if est.initialised and est.needs_effort:
            g = self.guards
            stale = (self._last_effort is not None and g.effort_timeout > 0
                     and stamp - self._last_effort > g.effort_timeout)
            if not stale:
                tau = self._applied_effort(est.t_prev, stamp)
        if stale:
            # no effort known to be applied: the kinematic estimate, the model-based one kept
            # in step with it so that it resumes from there
            if not self.effort_stale:
                self.events['effort_stale'] += 1
            self.effort_stale = True
            est.reset(v_kin)
            v = est.update(stamp, q)
        else:
            if self.effort_stale:
                self.events['effort_resumed'] += 1
            self.effort_stale = False
            v = est.update(stamp, q, tau)
        if not all_true(np.abs(v) <= self._speed_bound):
            # an absurd estimate (not finite, or beyond max_velocity) is never handed out:
            # start again from the measurements
            why = 'non_finite_estimate' if not np.isfinite(v).all() else 'overspeed'
            self.events[f'restart_{why}'] += 1
            self._history.append((stamp, q))
            v = self._restart_velocity(v_kin)
            est.reset(v)
            v = est.update(stamp, q)
            restart = restart or why
        else:
            self._history.append((stamp, q))
        if self.stuck.timeout > 0.0:  # off in the controller's pipeline
            self.stuck.update(stamp, q, v, tau)  # tau None: g(q), computed if it is needed
        d = None if (restart or stale) else est.disturbance_torque
        return Estimate(stamp, q, v, restart, 'stale_effort' if stale else '', d)

    def _restart_all(self, velocity: Optional[np.ndarray]) -> None:
        self.estimator.reset(velocity)
        if self.kinematic is not None:
            self.kinematic.reset(velocity)
        self.stuck.reset()
        if velocity is None:
            self._history.clear()
            self._pending.clear()
