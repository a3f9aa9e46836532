"""
One estimation path: validation, the held effort and an estimator, sample by sample.

``observer_node``, ``replay_bag`` and ``run_experiment`` all feed measurements and effort
commands through :class:`EstimationPipeline`, so the same messages give the same estimates.
"""

from collections import Counter
from dataclasses import dataclass
from typing import Any, Dict, Optional, Sequence

import numpy as np

from .effort import HeldEffort
from .estimators import make_estimator, NOMINAL_PERIOD, VelocityEstimator
from .model import ArmModel
from .validation import check_effort, JointStateValidator


@dataclass
class Estimate:
    """One accepted sample and its velocity estimate."""

    t: float            # s, the measurement's stamp
    q: np.ndarray       # rad, the measured position used (model order)
    v: np.ndarray       # rad/s, the estimate
    restart: str = ''   # why the estimator started again at this sample, if it did


class EstimationPipeline:
    """Validate joint states and effort commands, hold the effort, run the estimator."""

    def __init__(self, model: ArmModel, estimator: str = 'observer',
                 gains: Optional[Sequence[float]] = None, max_gap: float = 0.05, *,
                 unsafe: bool = False, period: float = NOMINAL_PERIOD,
                 options: Optional[Dict[str, Any]] = None):
        """
        Create the pipeline.

        :param model: the arm; its ``joint_names`` give the order of q, v and effort commands
        :param estimator: an estimator name (see :data:`manip_observer.estimators.ESTIMATORS`)
        :param gains: the estimator's gains, one per joint or one for all
        :param max_gap: seconds; a longer gap or backward jump restarts the estimator
        :param unsafe: skip the gains' stability check (studies of unstable settings only)
        :param period: the sample interval the gains are checked at (s)
        :param options: the estimator's own settings (see ``options`` of its class)
        """
        self.model = model
        self.estimator: VelocityEstimator = make_estimator(
            estimator, model, gains, unsafe=unsafe, period=period, **(options or {}))
        self.validator = JointStateValidator(model.joint_names, max_gap)
        self.effort = HeldEffort(model.nv)
        self.effort_rejected: Counter = Counter()
        self.estimate_rejected: Counter = Counter()
        self.effort_accepted = 0
        self.last_rejection = ''

    @property
    def rejected(self) -> Counter:
        """Return rejections by reason: joint states, effort commands and estimates together."""
        return self.validator.rejected + self.effort_rejected + self.estimate_rejected

    def add_effort(self, t: float, values: Sequence[float]) -> bool:
        """
        Take an effort command that holds from ``t`` (s) on.

        :param t: when the command takes effect (s)
        :param values: N m per joint, in model order
        :returns: whether it was accepted (rejections counted as ``effort_length`` or
            ``effort_non_finite``)
        """
        verdict = check_effort(values, self.model.nv)
        if not verdict.ok:
            self.effort_rejected[verdict.reason] += 1
            self.last_rejection = verdict.detail
            return False
        self.effort.add(t, verdict.q)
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

    def add_joint_state(self, stamp: float, names: Sequence[str],
                        positions: Sequence[float]) -> Optional[Estimate]:
        """
        Take one joint-state sample.

        :param stamp: sample time (s)
        :param names: the message's joint names (any order; extra joints ignored)
        :param positions: the message's positions (rad)
        :returns: the estimate, or None when the sample was rejected or its estimate was not
            finite (``last_rejection`` says why; the counter by reason is :attr:`rejected`)
        """
        verdict = self.validator.check(stamp, names, positions)
        if not verdict.ok:
            self.last_rejection = f'{verdict.reason} ({verdict.detail})'
            return None
        est = self.estimator
        if verdict.restart:
            est.reset()
        tau = None
        if est.initialised and est.needs_effort:
            tau = self._applied_effort(est.t_prev, stamp)
        v = est.update(stamp, verdict.q, tau)
        if not np.all(np.isfinite(v)):
            # a finite but absurd effort can still overflow the model: never hand out a NaN;
            # the estimator starts again from the next sample
            est.reset()
            self.estimate_rejected['non_finite_estimate'] += 1
            self.last_rejection = 'non_finite_estimate (estimator restarted)'
            return None
        return Estimate(stamp, verdict.q, v, verdict.restart)
