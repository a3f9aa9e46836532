"""Batch closed-loop runs over seeds (here, in processes or on a cluster) and their aggregation."""

from dataclasses import replace
import math
import os
import time
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from .closed_loop import ESTIMATOR_NAMES, METRIC_KEYS, Run, Setup, simulate
from .mismatch import plant_for
from .pool import Progress, resumable_map, TaskStore
from ..config.params import ConfigError, load_arm

#: the closed-loop runs' stage in a study's :class:`~.pool.TaskStore`
RUN_STAGE = 'closed_loop'

# per process, one model per setup for every task the process runs (one at a time:
# manip_observer.offline.pool); a task's result does not depend on what ran before it
_ARMS: Dict[tuple, object] = {}
_PLANTS: Dict[tuple, object] = {}


def cached_arm(setup):
    key = (setup.urdf_path, tuple(setup.joints or ()), tuple(setup.rotor_inertia or ()),
           setup.model_params, setup.model_water is True and setup.hydro())
    if key not in _ARMS:
        _ARMS[key] = setup.model_arm()
    return _ARMS[key]


def cached_plant(setup, case: str):
    """
    Return the plant of a :data:`manip_observer.offline.mismatch.CASES` case (cached per process).

    The plant is built from the URDF's model (the simulated truth), never from an identified
    one the setup's ``model_params`` gives the estimators and the controller.
    """
    key = (setup.urdf_path, tuple(setup.joints or ()), tuple(setup.rotor_inertia or ()), case)
    if key not in _PLANTS:
        _PLANTS[key] = plant_for(case, cached_arm(replace(setup, model_params='')))
    return _PLANTS[key]


def run_one(task: tuple) -> Tuple[tuple, dict, object]:
    """
    Run one closed loop: ``task`` = (key, Setup, estimator, seed, keep_run[, mismatch case]).

    :returns: (key, the run's metrics with ``seed`` and ``run_seconds``, the Run or None)
    """
    key, setup, estimator, seed, keep = task[:5]
    case = task[5] if len(task) > 5 else None
    t0 = time.perf_counter()
    if case is None:
        run = simulate(setup, estimator, seed, cached_arm(setup))
    else:
        plant = cached_plant(setup, case)
        run = simulate(setup, estimator, seed, cached_arm(setup), plant.arm, plant.hydro,
                       plant.extra_torque)
    m = run.metrics()
    m['seed'] = seed
    m['run_seconds'] = time.perf_counter() - t0
    return key, m, (run if keep else None)


def run_many(tasks: Sequence[tuple], jobs: int = 2, quiet: bool = False,
             label: str = 'run', cluster=None,
             store: Optional[TaskStore] = None) -> List[Tuple[tuple, dict, object]]:
    """
    Run the tasks of :func:`run_one` (see :func:`~.pool.map_tasks`), with a progress bar.

    :param tasks: (key, Setup, estimator, seed, keep_run[, mismatch case]) each
    :param jobs: processes (1: in this process)
    :param quiet: no progress output
    :param label: what the progress lines call a task
    :param cluster: None, or a :class:`~.pool.Cluster` (or its address) to run them on
    :param store: the study's finished tasks: each run's metrics are written as it finishes,
        and those already there are not run again (a task that keeps its Run always runs)
    :returns: the results in the order of ``tasks``
    """
    progress = Progress(len(tasks), quiet)

    def finished(i: int, result) -> None:
        progress.step(f'{label} {_key_text(result[0])} seed {tasks[i][3]}')

    def stored(count: int) -> None:
        progress.skip(count, f'{label}: {count} runs from {store.path}')

    try:
        return resumable_map(run_one, tasks, RUN_STAGE, jobs, cluster, store, finished, stored,
                             encode=lambda task, result: result[1],
                             decode=lambda task, m: (task[0], dict(m), None),
                             identity=lambda task: None if task[4] else task[:4] + task[5:])
    finally:
        progress.close()


def _key_text(key) -> str:
    parts = key if isinstance(key, tuple) else (key,)
    return ' '.join(f'{p:.3g}' if isinstance(p, float) else str(p) for p in parts)


def default_jobs() -> int:
    """Return the default process count: 2, or fewer on a smaller machine."""
    return max(1, min(2, os.cpu_count() or 1))


def _aggregate(per_seed: List[dict]) -> dict:
    out: Dict[str, object] = {}
    for key in METRIC_KEYS + ('pos_err_max_deg', 'tau_rms'):
        arr = np.array([m[key] for m in per_seed], dtype=float)
        out[key] = arr.mean(axis=0).tolist()
        spread = arr.std(axis=0, ddof=1) if len(arr) > 1 else np.zeros(arr.shape[1])
        out[key + '_std'] = spread.tolist()
        out[key + '_min'] = arr.min(axis=0).tolist()
        out[key + '_max'] = arr.max(axis=0).tolist()
    out['diverged_runs'] = int(sum(m['diverged'] for m in per_seed))
    joints: Dict[str, int] = {}
    for m in per_seed:
        if m.get('diverged_joint'):
            joints[m['diverged_joint']] = joints.get(m['diverged_joint'], 0) + 1
    out['diverged_joints'] = joints   # runs per joint that was the fastest when it diverged
    out['saturated_fraction'] = float(np.mean([m['saturated_fraction'] for m in per_seed]))
    out['per_seed'] = per_seed
    return out


def run_experiment(setup: Setup, seed: int = 0, seeds: Optional[int] = None,
                   quiet: bool = False, estimators: Sequence[str] = ESTIMATOR_NAMES,
                   jobs: int = 1, cluster=None, store: Optional[TaskStore] = None) -> dict:
    """
    Run the estimators over seeds ``seed .. seed + seeds - 1`` and return the metrics.

    :param setup: the experiment's parameters
    :param seed: the first noise seed
    :param seeds: how many seeds (default ``setup.seeds``)
    :param quiet: no progress output
    :param estimators: which estimators (default the paper's two)
    :param jobs: parallel processes
    :param cluster: None, or a :class:`~.pool.Cluster` (or its address) to run on
    :param store: the study's finished tasks (:func:`run_many`)
    :returns: ``{estimator: aggregated metrics, 'claims': ..., 'setup': ...}`` and the runs of the
        first seed under ``'_runs'`` (not serialised); ``claims`` needs both paper estimators
    """
    seeds = setup.seeds if seeds is None else seeds
    if seeds < 1:
        raise ConfigError(f'seeds: must be >= 1, got {seeds}')
    arm = load_arm(setup.urdf_path, setup.joints, setup.rotor_inertia, setup.model_params)
    return run_seeds({name: setup for name in estimators}, arm.joint_names, seed, seeds,
                     jobs, quiet, cluster, store)


def run_seeds(setups: Dict[str, Setup], joints: Sequence[str], seed: int, seeds: int,
              jobs: int = 1, quiet: bool = False, cluster=None,
              store: Optional[TaskStore] = None) -> dict:
    """
    Run each estimator on its setup over seeds ``seed .. seed + seeds - 1``; aggregate them.

    :param setups: the setup per estimator (the same one, or one each, as on another arm)
    :param joints: the joint names
    :param seed: the first noise seed
    :param seeds: how many seeds
    :param jobs: parallel processes
    :param quiet: no progress output
    :param cluster: None, or a :class:`~.pool.Cluster` (or its address) to run on
    :param store: the study's finished tasks (:func:`run_many`)
    :returns: the form of :func:`run_experiment`; ``setup`` is the first estimator's
    """
    names = list(setups)
    tasks = [(name, setups[name], name, s, s == seed) for s in range(seed, seed + seeds)
             for name in names]
    per: Dict[str, List[dict]] = {name: [] for name in names}
    first_runs: Dict[str, Run] = {}
    seconds = []
    for name, m, run in run_many(tasks, jobs, quiet, 'seed', cluster, store):
        seconds.append(m.pop('run_seconds'))   # timing is not a result: kept apart
        per[name].append(m)
        if run is not None:
            first_runs[name] = run
    result: Dict[str, object] = {name: _aggregate(per[name]) for name in names}
    result['joints'] = list(joints)
    result['seeds'] = list(range(seed, seed + seeds))
    if 'observer' in per and 'filtered_diff' in per:
        result['claims'] = claims(per['observer'], per['filtered_diff'], list(joints))
    result['run_seconds'] = {'runs': len(seconds), 'mean': float(np.mean(seconds)),
                             'max': float(np.max(seconds)),
                             'over_one_second': int(np.sum(np.array(seconds) > 1.0))}
    first = setups[names[0]]
    result['setup'] = {k: getattr(first, k) for k in first.__dataclass_fields__}
    result['_runs'] = first_runs
    return result


def claims(obs: List[dict], fd: List[dict], joints: Sequence[str]) -> dict:
    """
    Check the paper's claims seed by seed: lower tracking error and less torque chatter.

    :returns: per claim and joint, the number of seeds where the observer is better, and
        whether the claim holds on the mean over seeds
    """
    out = {}
    for key, label in (('pos_err_rms_deg', 'lower position tracking error'),
                       ('vel_err_rms', 'lower velocity tracking error'),
                       ('est_err_rms', 'lower velocity estimation error'),
                       ('dtau_rms', 'less torque chatter')):
        o = np.array([m[key] for m in obs])
        f = np.array([m[key] for m in fd])
        out[key] = {
            'claim': label,
            'seeds_observer_better': (o < f).sum(axis=0).tolist(),
            'seeds': len(obs),
            'holds_on_mean': (o.mean(axis=0) < f.mean(axis=0)).tolist(),
            'ratio_of_means': ratios(o.mean(axis=0), f.mean(axis=0)),
            'joints': list(joints),
        }
    return out


def ratios(num: Sequence[float], den: Sequence[float]) -> List[Optional[float]]:
    """Return num / den per element, None where it has no finite value (a zero or a NaN)."""
    out: List[Optional[float]] = []
    for a, b in zip(num, den):
        r = a / b if b != 0.0 and math.isfinite(a) and math.isfinite(b) else math.nan
        out.append(float(r) if math.isfinite(r) else None)
    return out
