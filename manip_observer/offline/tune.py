"""
Per-joint estimator gains from a bag without ground truth, by decimation cross-validation.

Each estimator is run at a log grid of gains (one value for every joint at a time) through
:func:`~manip_observer.offline.compare.cross_validate`, the criterion of ``replay_bag
--compare``; each joint keeps the grid point with its lowest ``cv_err_rms``, the grid is then
refined around every joint's best (:data:`REFINE` points between its two neighbours, all joints
at once), and the chosen per-joint gains are scored once more together (the model-based
estimators couple the joints). The estimator with the lowest mean criterion wins.

The rule from the half rate to the full rate: the criterion runs each estimator on every other
sample (2 Delta), and its gains are carried to the full rate unchanged. Every gain here is a
continuous-time quantity (a bandwidth K, a, w in 1/s; a spectral density S; a Lipschitz
constant L), and the noise the estimate passes, K sigma sqrt(2 / (2 - K Delta)) for the
first-order laws, depends on Delta only through K Delta, small at the gains that win. A bag
with ground truth confirms it (``test_tune.py``). The half rate bounds the grid: K, a and w
stay below 0.95 / (2 Delta), where the half-rate law is still monotone.
"""

from typing import Callable, Dict, List, Optional, Sequence

import numpy as np

from . import compare
from ..core.model import ModelError

#: per estimator, the grid's ends (the gain's unit) before the half-rate bound
GRID = {'observer': (2.0, 300.0), 'filtered_diff': (2.0, 300.0), 'full_order': (0.5, 300.0),
        'kalman': (1.0e-3, 1.0e7), 'levant': (10.0, 1.0e5), 'model_kf': (1.0e-4, 1.0e4)}
#: the estimators whose gain times Delta must stay below 1 (first-order laws)
RATE_GAINS = ('observer', 'filtered_diff', 'full_order')
#: points of the log grid, and of each joint's refinement
POINTS = 9
REFINE = 5


def gain_grid(name: str, period: float, points: int = POINTS) -> np.ndarray:
    """
    Return the log grid of ``name``'s gains for a bag sampled every ``period`` s.

    :param name: an estimator with an entry in :data:`GRID`
    :param period: the bag's sample interval (s); the criterion runs at twice it
    :param points: how many grid points
    """
    lo, hi = GRID[name]
    if name in RATE_GAINS:
        hi = min(hi, 0.95 / (2.0 * period))
    return np.geomspace(lo, hi, points)


def _score(events, make: Callable, joints, sigma, window, gains) -> Optional[np.ndarray]:
    """Return the per-joint criterion at ``gains``; None when the estimator refuses them."""
    try:
        make(gains)
    except ModelError:
        return None
    res = compare.cross_validate(events, lambda: make(gains), joints, sigma, window)
    cv = np.array([np.inf if v is None else v for v in res['cv_err_rms']], dtype=float)
    return np.where(np.isfinite(cv), cv, np.inf)


def tune_one(events: Sequence[tuple], make: Callable[[List[float]], object],
             joints: Sequence[str], sigma: float, window: float, period: float,
             name: str, points: int = POINTS) -> dict:
    """
    Return the per-joint gains of one estimator with the lowest criterion on the bag.

    :param events: the bag in log-time order (:func:`compare.cross_validate`'s)
    :param make: gains (one per joint) -> a fresh EstimationPipeline of this estimator
    :param joints: the model's joint order
    :param sigma: rad, the sensor's noise standard deviation
    :param window: s, the reference fit's half-width
    :param period: s, the bag's sample interval
    :param name: the estimator
    :param points: the grid's points
    :returns: ``{'gains', 'cv_err_rms', 'score', 'evaluated', 'at_end'}`` (score: the mean
        over joints, None with gains None when every grid point was refused; at_end per joint:
        the gain is an end of the grid, the criterion may fall further beyond it)
    """
    n = len(joints)
    tried: List[tuple] = []                       # (gain vector, per-joint criterion)
    for g in gain_grid(name, period, points):
        cv = _score(events, make, joints, sigma, window, [float(g)] * n)
        if cv is not None:
            tried.append((np.full(n, float(g)), cv))
    if not tried:
        return {'gains': None, 'cv_err_rms': None, 'score': None, 'evaluated': 0,
                'at_end': None}
    grid = np.array([t[0][0] for t in tried])
    table = np.array([t[1] for t in tried])       # (grid points, joints)
    best = np.argmin(table, axis=0)
    # refine between each joint's neighbours on the grid, every joint at its k-th point
    lo = grid[np.maximum(best - 1, 0)]
    hi = grid[np.minimum(best + 1, len(grid) - 1)]
    for k in range(REFINE):
        frac = (k + 1) / (REFINE + 1)
        gains = lo * (hi / lo) ** frac
        cv = _score(events, make, joints, sigma, window, gains.tolist())
        if cv is not None:
            tried.append((gains, cv))
    values = np.array([t[0] for t in tried])      # (tries, joints)
    scores = np.array([t[1] for t in tried])
    pick = np.argmin(scores, axis=0)
    chosen = values[pick, np.arange(n)]
    final = _score(events, make, joints, sigma, window, chosen.tolist())
    if final is None or not np.all(np.isfinite(final)):
        # the chosen mix is refused or fails together: keep the best common grid point
        common = int(np.argmin(np.mean(table, axis=1)))
        chosen, final = np.full(n, grid[common]), table[common]
    at_end = (np.isclose(chosen, grid[0]) | np.isclose(chosen, grid[-1])).tolist()
    return {'gains': chosen.tolist(), 'cv_err_rms': final.tolist(),
            'score': float(np.mean(final)), 'evaluated': len(tried) + 1, 'at_end': at_end}


def tune(events: Sequence[tuple], makers: Dict[str, Callable], joints: Sequence[str],
         sigma: float, window: float, period: float, points: int = POINTS) -> dict:
    """
    Tune every estimator of ``makers`` and rank them by their mean criterion.

    :param makers: estimator name -> (gains -> a fresh pipeline)
    :returns: ``{'estimators': {name: tune_one's result}, 'ranking': [names], 'best': name}``
        (``best`` None when every estimator refused every gain)
    """
    results = {name: tune_one(events, make, joints, sigma, window, period, name, points)
               for name, make in makers.items()}
    scored = [n for n, r in results.items() if r['score'] is not None]
    ranking = sorted(scored, key=lambda n: results[n]['score'])
    return {'estimators': results, 'ranking': ranking,
            'best': ranking[0] if ranking else None}
