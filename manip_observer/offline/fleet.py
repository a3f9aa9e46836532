"""
A fleet of bags, one task per bag: ``replay_bag --compare`` over a folder of bags or a list.

:func:`find_bags` expands the command line's paths into bags; :func:`over_bags` runs one
module-level function per bag through :func:`~manip_observer.offline.pool.map_tasks` (here, in
a process pool or on a Dask cluster) and returns the results in the bags' order; a tool that
scores something per bag (``replay_bag --compare``: :func:`compare_one`) gives its per-bag
results to a combining step (:func:`overall_ranking`) for the table over all of them.

Each task carries the bag's path and the replay settings, never the bag's content: a worker
reads the bag, the parameter file, the URDF and the model file at the paths given (hence
:func:`fleet_paths`, what :meth:`~manip_observer.offline.pool.Cluster.check_paths` checks
before any task is sent).
"""

from dataclasses import replace
import math
from pathlib import Path
import sys
from typing import Callable, Dict, List, Optional, Sequence

import numpy as np

from .pool import map_tasks, Progress
from .replay import compare_bag, PROG, ReplaySettings
from .. import exits


#: the storage files of a rosbag2 bag
STORAGE_SUFFIXES = ('.db3', '.mcap')


def is_bag(path: Path) -> bool:
    """Return whether ``path`` is a bag: a folder with metadata.yaml or storage, or such a file."""
    if path.is_file():
        return path.suffix in STORAGE_SUFFIXES
    if not path.is_dir():
        return False
    if (path / 'metadata.yaml').is_file():
        return True
    return any(e.suffix in STORAGE_SUFFIXES and e.is_file() for e in path.iterdir())


def find_bags(paths: Sequence[str]) -> List[Path]:
    """
    Return the bags ``paths`` name, in their order: each a bag, or a folder of bags.

    A folder that is no bag stands for the bags directly in it (sorted by name).

    :raises exits.BadInput: on a path that does not exist, a folder without a bag, or a bag
        named twice
    """
    out: List[Path] = []
    for p in paths:
        path = Path(p)
        if is_bag(path):
            out.append(path)
        elif path.is_dir():
            inner = sorted(e for e in path.iterdir() if is_bag(e))
            if not inner:
                raise exits.BadInput(f'{path}: neither a bag nor a folder of bags (no '
                                     'metadata.yaml, .db3 or .mcap in it or in its folders)')
            out += inner
        else:
            raise exits.BadInput(f'{path}: no such bag (the path does not exist)')
    seen = set()
    for bag in out:
        key = bag.resolve()
        if key in seen:
            raise exits.BadInput(f'{bag}: named twice')
        seen.add(key)
    return out


def fleet_paths(bags: Sequence[Path], settings: ReplaySettings) -> List[str]:
    """Return every path a fleet's tasks read: the bags and the settings' files."""
    files = [settings.params, settings.urdf, settings.model_params]
    return [str(b) for b in bags] + [str(f) for f in files if f]


def over_bags(func: Callable, bags: Sequence[Path], shared, jobs: int = 1, cluster=None,
              quiet: bool = False) -> list:
    """
    Run ``func((bag, shared))`` once per bag; return the results in the bags' order.

    :param func: a module-level function (sent by reference to a cluster's workers)
    :param bags: the bags (their paths are what the tasks carry)
    :param shared: what every task gets beside its bag (picklable; e.g. the replay settings)
    :param jobs: processes (1: in this process); a LocalCluster's workers with ``local``
    :param cluster: None, or a :class:`~manip_observer.offline.pool.Cluster` (or its address)
    :param quiet: no progress bar (it is shown on a terminal only: stdout holds the tables)
    """
    progress = Progress(len(bags), quiet or not sys.stderr.isatty(), prog=PROG, unit='bag')

    def finished(i: int, result) -> None:
        progress.step(str(bags[i]))

    try:
        return map_tasks(func, [(str(b), shared) for b in bags], jobs, cluster, finished)
    finally:
        progress.close()


def compare_one(task: tuple) -> dict:
    """
    Rank the estimators on one bag: ``task`` = (bag, :class:`ReplaySettings` of the fleet).

    :returns: :func:`~manip_observer.offline.replay.compare_bag`'s ranking of that bag
    """
    bag, settings = task
    return compare_bag(replace(settings, input=bag))


def overall_ranking(rankings: Sequence[dict]) -> dict:
    """
    Combine per-bag rankings into one over the fleet.

    Per estimator: ``score``, the mean over the bags that scored it of its per-bag score (the
    mean ``cv_err_rms`` over the joints); ``cv_err_rms`` per joint, the mean over those bags
    when every bag has the same joints (else None); ``mean_rank`` over those bags; ``first``
    (bags where it ranked first with a score); ``bags`` (bags that scored it). The ranking is
    by ``score``, unscored last.

    :param rankings: :func:`compare_one`'s results, one per bag
    """
    names = list(dict.fromkeys(n for r in rankings for n in r['ranking']))
    joints = [list(r['joints']) for r in rankings]
    same = all(j == joints[0] for j in joints)
    scores: Dict[str, dict] = {}
    for name in names:
        mine = [r['estimators'][name] for r in rankings if name in r['estimators']]
        scored = [s for s in mine if s['score'] is not None]
        per_joint: Optional[List[Optional[float]]] = None
        if same and scored:
            cols = np.array([[math.nan if v is None else v for v in s['cv_err_rms']]
                             for s in scored], dtype=float)
            per_joint = [None if np.all(np.isnan(c)) else float(np.nanmean(c))
                         for c in cols.T]
        scores[name] = {
            'score': float(np.mean([s['score'] for s in scored])) if scored else None,
            'cv_err_rms': per_joint,
            'mean_rank': float(np.mean([s['rank'] for s in scored])) if scored else None,
            'first': int(sum(r['ranking'][0] == name
                             and r['estimators'][name]['score'] is not None for r in rankings)),
            'bags': len(scored)}
    ranking = sorted(names, key=lambda n: (scores[n]['score'] is None, scores[n]['score'] or 0.0))
    for place, name in enumerate(ranking, 1):
        scores[name]['rank'] = place
    return {'bags': [r['input'] for r in rankings], 'joints': joints[0] if same else None,
            'ranking': ranking, 'estimators': scores}


def format_overall(overall: dict) -> str:
    """Return the table of :func:`overall_ranking`."""
    joints = overall['joints'] or []
    head = ' '.join(f'{j[:12]:>12}' for j in joints)
    lines = [f'{len(overall["bags"])} bags: estimators ranked by the mean of their per-bag '
             'scores (cv_err_rms, rad/s' + ('' if joints else '; the bags have other joints')
             + ')',
             f'  {"rank":>4} {"estimator":<14} {head} {"mean":>9} {"1st":>5} {"mean rank":>9}']
    for name in overall['ranking']:
        s = overall['estimators'][name]
        cells = ' '.join(f'{v:12.4f}' if v is not None else f'{"n/a":>12}'
                         for v in (s['cv_err_rms'] or [])[:len(joints)])
        mean = f'{s["score"]:9.4f}' if s['score'] is not None else f'{"n/a":>9}'
        rank = f'{s["mean_rank"]:9.2f}' if s['mean_rank'] is not None else f'{"n/a":>9}'
        lines.append(f'  {s["rank"]:>4} {name:<14} {cells}{" " if cells else ""}{mean} '
                     f'{s["first"]:>5} {rank}')
    return '\n'.join(lines) + '\n'
