"""
Joint-velocity estimators behind one interface, and their registry.

Each estimator is a :class:`~manip_observer.estimators.base.VelocityEstimator` in its own
module; :data:`ESTIMATORS` maps the contract's names to the classes and :func:`make_estimator`
builds one by name. The node, the bag replay and the offline experiment use these only. Each
class declares its parameters (``GAINS``, ``OPTIONS``); :func:`estimator_settings` collects
them for the parameter tables and the parameter file's reading.
"""

from typing import Any, Dict, Optional, Sequence, Tuple, Type

from .base import (FRICTION_STEPS, NOMINAL_NOISE_STDDEV_DEG, NOMINAL_PERIOD, Setting,
                   STABILITY_BOUND, VelocityEstimator)
from .filtered_diff import FilteredDifferentiator
from .full_order import FullOrderObserver
from .kalman import KalmanFilter
from .levant import LevantDifferentiator
from .model_kf import ModelKalmanFilter
from .observer import ReducedOrderObserver
from ..core.model import ArmModel, ModelError

#: the estimators by name (the names the nodes' ``estimator`` parameter takes)
ESTIMATORS: Dict[str, Type[VelocityEstimator]] = {
    cls.name: cls for cls in (ReducedOrderObserver, FilteredDifferentiator, KalmanFilter,
                              LevantDifferentiator, FullOrderObserver,
                              ModelKalmanFilter)}


def estimator_settings() -> Tuple[Setting, ...]:
    """
    Return every registered estimator's gains and options, each parameter once.

    In the order of :data:`ESTIMATORS`, each class's gains then its options; a parameter two
    estimators share (the same :class:`~.base.Setting`) comes at its first.

    :raises ModelError: when two estimators declare different parameters of one name
    """
    out: Dict[str, Setting] = {}
    for name, cls in ESTIMATORS.items():
        for setting in (cls.GAINS, *cls.OPTIONS):
            if out.setdefault(setting.name, setting) != setting:
                raise ModelError(f'estimator {name}: parameter {setting.name} differs from '
                                 'the one of the same name of another estimator')
    return tuple(out.values())


def make_estimator(name: str, model: ArmModel, gains: Optional[Sequence[float]] = None, *,
                   unsafe: bool = False, period: float = NOMINAL_PERIOD,
                   **options: Any) -> VelocityEstimator:
    """
    Create an estimator by name.

    :param name: one of :data:`ESTIMATORS`
    :param model: the arm
    :param gains: one per joint or one for all; default the estimator's own
    :param unsafe: skip the stability check (positivity and finiteness are still checked)
    :param period: the sample interval the gains are checked at (s)
    :param options: the estimator's own settings (its class's ``options``)
    :raises ModelError: on an unknown name, bad gains or a bad option
    """
    try:
        cls = ESTIMATORS[name]
    except KeyError:
        raise ModelError(f'estimator: unknown name {name!r} (known: {", ".join(ESTIMATORS)})') \
            from None
    return cls(model, gains, unsafe=unsafe, period=period, **options)


__all__ = ['ESTIMATORS', 'estimator_settings', 'FilteredDifferentiator', 'FRICTION_STEPS',
           'FullOrderObserver', 'KalmanFilter',
           'LevantDifferentiator', 'make_estimator', 'ModelKalmanFilter',
           'NOMINAL_NOISE_STDDEV_DEG', 'NOMINAL_PERIOD', 'ReducedOrderObserver', 'Setting',
           'STABILITY_BOUND', 'VelocityEstimator']
