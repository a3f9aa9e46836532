"""
Gain sweeps and noise studies on the paper's closed loop, in parallel processes.

Every point is :func:`manip_observer.offline.closed_loop.simulate` over the same seeds (the same
noise for every estimator at a seed). ``run_experiment --study sweep`` sweeps each estimator's
bandwidth-like gain over :data:`SWEEPS` (at least a decade of bandwidth each) and draws the Pareto
figures; ``--study noise`` runs each estimator at its best setting under the noise models of
:mod:`manip_observer.core.sensor` and 12-bit quantization. Both write ``metrics.json``.
"""

from dataclasses import replace
from pathlib import Path
from typing import Dict, List, Optional, Sequence

import numpy as np

from ..config.params import ConfigError, gains_key
from ..core.model import ModelError, per_joint
from ..estimators import ESTIMATORS, make_estimator
from ..offline.closed_loop import check_setup, controller_for
from ..offline.mismatch import CASES, DEFAULT_CASES
from ..offline.pool import TaskStore
from ..offline.report import pyplot, save_figure
from ..offline.runs import cached_arm, run_many


#: the swept gain per estimator: (values, unit); one value for all joints
SWEEPS = {
    'observer': (np.geomspace(3.0, 320.0, 10), '1/s, K'),
    'filtered_diff': (np.geomspace(3.0, 320.0, 10), '1/s, a'),
    'kalman': (np.geomspace(0.1, 1.0e7, 10), 'rad^2/s^5, S (bandwidth ~ S^(1/6))'),
    'levant': (np.geomspace(10.0, 1.0e5, 10), 'rad/s^3, L (bandwidth ~ L^(1/3))'),
    'full_order': (np.geomspace(2.0, 320.0, 10), '1/s, w'),
    'model_kf': (np.geomspace(1.0e-3, 1.0e6, 10), 'N^2 m^2/s, S of the disturbance torque'),
}


#: the noise conditions of the noise study: (label, Setup overrides)
NOISE_CASES = (
    ('gaussian', {'noise_model': 'gaussian'}),
    ('student_t', {'noise_model': 'student_t'}),
    ('spikes', {'noise_model': 'spikes'}),
    ('quantized_12bit', {'noise_model': 'gaussian', 'quantization_bits': 12}),
    ('coloured', {'noise_model': 'coloured'}),
)


#: a run with more of its commands at an effort limit than this is marked saturating
SATURATION_MARK = 0.01


#: default number of seeds of a study
STUDY_SEEDS = 5


def mean_over_seeds(per_seed: List[dict]) -> dict:
    keys = ('pos_err_rms_deg', 'vel_err_rms', 'est_err_rms', 'dtau_rms', 'tau_rms')
    out: Dict[str, object] = {}
    for key in keys:
        arr = np.array([m[key] for m in per_seed], dtype=float)
        out[key] = arr.mean(axis=0).tolist()
        out[key + '_std'] = (arr.std(axis=0, ddof=1) if len(arr) > 1
                             else np.zeros(arr.shape[1])).tolist()
    out['diverged_runs'] = int(sum(m['diverged'] for m in per_seed))
    out['saturated_fraction'] = float(np.mean([m['saturated_fraction'] for m in per_seed]))
    out['spikes'] = np.sum([m['spikes'] for m in per_seed], axis=0).tolist()
    out['spikes_reaching_estimator'] = np.sum(
        [m['spikes_reaching_estimator'] for m in per_seed], axis=0).tolist()
    rejected: Dict[str, int] = {}
    for m in per_seed:
        for reason, count in m['rejected'].items():
            rejected[reason] = rejected.get(reason, 0) + int(count)
    out['rejected'] = rejected
    events: Dict[str, int] = {}
    for m in per_seed:
        for what, count in m.get('events', {}).items():
            events[what] = events.get(what, 0) + int(count)
    out['events'] = events
    out['run_seconds_mean'] = float(np.mean([m['run_seconds'] for m in per_seed]))
    out['run_seconds_max'] = float(np.max([m['run_seconds'] for m in per_seed]))
    out['per_seed'] = per_seed
    return out


def refused_reason(setup, estimator: str, gain) -> str:
    """
    Return why the nodes' checks refuse ``gain`` for ``estimator`` ('' if they do not).

    :param gain: one for all joints, or a list (one per joint)
    """
    arm = cached_arm(setup)
    gains = [float(g) for g in gain] if isinstance(gain, (list, tuple)) else [gain]
    try:
        est = make_estimator(estimator, arm, gains, period=setup.sample_period,
                             **setup.options_for(estimator))
        check_setup(setup, arm, est, controller_for(setup, arm),
                    per_joint(setup.goal_position, arm.joint_names, 'goal_position'))
    except ModelError as exc:  # SafetyError is a ModelError
        return str(exc)
    return ''


def set_gain(setup, estimator: str, gain: float):
    return replace(setup, **{gains_key(estimator): [float(gain)]})


def run_timing(results) -> dict:
    seconds = np.array([m['run_seconds'] for _, m, _ in results])
    if seconds.size == 0:
        return {}
    return {'runs': int(seconds.size), 'mean': float(seconds.mean()),
            'max': float(seconds.max()), 'over_one_second': int(np.sum(seconds > 1.0))}


def sweep(setup, estimators: Sequence[str], seed: int = 0, seeds: int = STUDY_SEEDS,
          points: int = 10, jobs: int = 2, quiet: bool = False, cluster=None,
          store: Optional[TaskStore] = None) -> dict:
    """
    Sweep each estimator's gain over :data:`SWEEPS` and return the metrics per point.

    Settings the stability check refuses run only with ``setup.allow_unsafe_gains``; they are
    marked ``refused`` (and skipped without the flag). A point is ``unstable`` when a run
    diverged or the check refuses it, ``saturating`` when more than :data:`SATURATION_MARK`
    of its commands hit an effort limit.

    :param setup: the experiment (its gains of the swept estimator are replaced)
    :param estimators: the estimators to sweep
    :param seed: the first seed
    :param seeds: seeds per point
    :param points: gains per estimator, spread log-evenly over the sweep's range
    :param jobs: processes
    :param quiet: no progress output
    :param cluster: None, or a :class:`~manip_observer.offline.pool.Cluster` to run on
    :param store: the study's finished runs (:func:`~manip_observer.offline.runs.run_many`)
    """
    tasks = []
    plan: Dict[str, List[dict]] = {}
    for name in estimators:
        values, unit = SWEEPS[name]
        grid = np.geomspace(values[0], values[-1], points) if points != len(values) else values
        plan[name] = []
        for gain in grid:
            reason = refused_reason(setup, name, float(gain))
            point = {'gain': float(gain), 'refused': reason, 'ran': False}
            plan[name].append(point)
            if reason and not setup.allow_unsafe_gains:
                continue
            point['ran'] = True
            s = set_gain(replace(setup, allow_unsafe_gains=bool(reason)), name, gain)
            for k in range(seed, seed + seeds):
                tasks.append(((name, float(gain)), s, name, k, False))
    results = run_many(tasks, jobs, quiet, 'sweep', cluster, store)
    per: Dict[tuple, List[dict]] = {}
    for key, m, _ in results:
        per.setdefault(key, []).append(m)
    out: Dict[str, object] = {'study': 'sweep', 'seeds': list(range(seed, seed + seeds)),
                              'allow_unsafe_gains': bool(setup.allow_unsafe_gains),
                              'joints': cached_arm(setup).joint_names, 'estimators': {}}
    for name in estimators:
        pts = []
        for point in plan[name]:
            if point['ran']:
                point.update(mean_over_seeds(per[(name, point['gain'])]))
                point['unstable'] = bool(point['refused']) or point['diverged_runs'] > 0
                point['saturating'] = point['saturated_fraction'] > SATURATION_MARK
            pts.append(point)
        out['estimators'][name] = {'gain_unit': SWEEPS[name][1], 'points': pts,
                                   'best': best_point(pts)}
    out['run_seconds'] = run_timing(results)
    out['setup'] = {k: getattr(setup, k) for k in setup.__dataclass_fields__}
    return out


def best_point(points: List[dict]) -> Optional[dict]:
    """
    Return the point of least tracking error among the stable, non-saturating ones.

    Tracking error: the mean over joints of ``pos_err_rms_deg``.
    """
    ok = [p for p in points if p['ran'] and not p['unstable'] and not p['saturating']]
    if not ok:
        return None
    best = min(ok, key=lambda p: float(np.mean(p['pos_err_rms_deg'])))
    return {'gain': best['gain'], 'pos_err_rms_deg': best['pos_err_rms_deg'],
            'est_err_rms': best['est_err_rms'], 'dtau_rms': best['dtau_rms']}


def noise_study(setup, estimators: Sequence[str], best: Dict[str, Optional[float]],
                seed: int = 0, seeds: int = STUDY_SEEDS, jobs: int = 2,
                quiet: bool = False, cluster=None, store: Optional[TaskStore] = None) -> dict:
    """
    Run each estimator at its ``best`` gain under every noise case of :data:`NOISE_CASES`.

    :param setup: the experiment
    :param estimators: the estimators
    :param best: gain per estimator (one for all joints); None: the setup's own gains
    :param seed: the first seed
    :param seeds: seeds per case
    :param jobs: processes
    :param quiet: no progress output
    :param cluster: None, or a :class:`~manip_observer.offline.pool.Cluster` to run on
    :param store: the study's finished runs (:func:`~manip_observer.offline.runs.run_many`)
    """
    tasks = []
    for name in estimators:
        base = setup if best.get(name) is None else set_gain(setup, name, best[name])
        for label, overrides in NOISE_CASES:
            s = replace(base, **overrides)
            for k in range(seed, seed + seeds):
                tasks.append(((name, label), s, name, k, False))
    results = run_many(tasks, jobs, quiet, 'noise', cluster, store)
    per: Dict[tuple, List[dict]] = {}
    for key, m, _ in results:
        per.setdefault(key, []).append(m)
    out: Dict[str, object] = {'study': 'noise', 'seeds': list(range(seed, seed + seeds)),
                              'joints': cached_arm(setup).joint_names,
                              'cases': dict(NOISE_CASES),
                              'estimators': {}}
    for name in estimators:
        cases = {label: mean_over_seeds(per[(name, label)]) for label, _ in NOISE_CASES}
        gains = per[(name, NOISE_CASES[0][0])][0]['gains']
        out['estimators'][name] = {'gains': gains, 'cases': cases}
    out['run_seconds'] = run_timing(results)
    out['setup'] = {k: getattr(setup, k) for k in setup.__dataclass_fields__}
    return out


def check_estimators(names: Sequence[str]) -> List[str]:
    """Return ``names`` after checking each is a known estimator with a sweep."""
    for name in names:
        if name not in ESTIMATORS or name not in SWEEPS:
            raise ConfigError(f'--estimators: unknown {name!r} (known: {", ".join(SWEEPS)})')
    return list(names)


def _finite(point: dict, metric: str) -> bool:
    values = list(point.get(metric) or []) + list(point.get('dtau_rms') or [])
    return bool(values) and all(v is not None and np.isfinite(v) for v in values)


def sweep_figures(result: dict, out: Path) -> List[Path]:
    """
    Draw the Pareto figures of a sweep: tracking error and estimation error against chatter.

    Each estimator is a line through its gains (mean over joints and seeds); a cross marks an
    unstable point (refused by the check or diverged), a hollow marker a saturating one.
    """
    plt = pyplot()
    paths = []
    mass = result.get('setup', {}).get('plant_mass_scale', 1.0)
    scale = f', simulated forearm x{mass:g} (model error)' if mass != 1.0 else ''
    for metric, ylabel, fname in (
            ('pos_err_rms_deg', 'RMS position tracking error, mean of joints (deg)',
             'pareto_tracking.png'),
            ('est_err_rms', 'RMS velocity estimation error, mean of joints (rad/s)',
             'pareto_estimation.png')):
        fig, ax = plt.subplots(figsize=(8, 6))
        for k, (name, data) in enumerate(result['estimators'].items()):
            pts = [p for p in data['points'] if p['ran'] and _finite(p, metric)]
            if not pts:
                continue
            color = f'C{k}'
            x = np.array([np.mean(p['dtau_rms']) for p in pts])
            y = np.array([np.mean(p[metric]) for p in pts])
            ax.plot(x, y, '-', color=color, lw=1, alpha=0.7, label=f'{name} ({data["gain_unit"]})')
            for p, xi, yi in zip(pts, x, y):
                if p['diverged_runs']:
                    ax.plot(xi, yi, 's', color=color, ms=9, mec='k')
                elif p['refused']:
                    ax.plot(xi, yi, 'x', color=color, ms=9, mew=2)
                elif p['saturating']:
                    ax.plot(xi, yi, 'o', mfc='none', color=color, ms=7)
                else:
                    ax.plot(xi, yi, 'o', color=color, ms=5)
            for p, xi, yi in zip(pts[::3], x[::3], y[::3]):
                ax.annotate(f'{p["gain"]:.3g}', (xi, yi), fontsize=7, color=color,
                            xytext=(3, 3), textcoords='offset points')
            best = data.get('best')
            if best:
                ax.plot(np.mean(best['dtau_rms']), np.mean(best[metric]), '*', color=color,
                        ms=14, mec='k')
        ax.set_xscale('log')
        ax.set_yscale('log')
        ax.set_xlabel('torque chatter dtau_rms, mean of joints (N m)')
        ax.set_ylabel(ylabel)
        ax.set_title(f'Gain sweeps, mean over {len(result["seeds"])} seeds{scale}\n'
                     'x: refused by the stability check, square: diverged, hollow: saturating '
                     '(> 1 % at an effort limit), star: best', fontsize=9)
        ax.grid(True, which='both', lw=0.3)
        ax.legend(fontsize=7)
        p = save_figure(fig, out / fname)
        paths.append(p)
    return paths


def noise_figures(result: dict, out: Path) -> List[Path]:
    """Draw the noise study: tracking and estimation error per estimator and noise case."""
    plt = pyplot()
    names = list(result['estimators'])
    labels = list(result['cases'])
    fig, axes = plt.subplots(1, 2, figsize=(12, 5))
    width = 0.8 / len(labels)
    for ax, metric, ylabel in ((axes[0], 'pos_err_rms_deg', 'RMS tracking error (deg)'),
                               (axes[1], 'est_err_rms', 'RMS estimation error (rad/s)')):
        for k, label in enumerate(labels):
            vals = [np.mean(result['estimators'][n]['cases'][label][metric]) for n in names]
            ax.bar(np.arange(len(names)) + (k - (len(labels) - 1) / 2) * width, vals, width,
                   label=label)
        ax.set_xticks(np.arange(len(names)))
        ax.set_xticklabels(names, fontsize=8)
        ax.set_yscale('log')
        ax.set_ylabel(ylabel + ', mean of joints')
        ax.grid(True, axis='y', which='both', lw=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle(f'Noise beyond Gaussian, each estimator at its best gain '
                 f'({len(result["seeds"])} seeds)')
    p = save_figure(fig, out / 'noise_study.png')
    return [p]


def sweep_markdown(result: dict) -> str:
    """Return the sweep as Markdown tables, one per estimator."""
    lines = []
    joints = result['joints']
    for name, data in result['estimators'].items():
        lines += [f'### {name} ({data["gain_unit"]})', '',
                  f'| gain | pos err (deg) {"/".join(joints)} | est err (rad/s) | '
                  'dtau_rms (N m) | marks |', '|---|---|---|---|---|']
        for p in data['points']:
            if not p['ran']:
                lines.append(f'| {p["gain"]:.3g} | — | — | — | refused, not run |')
                continue
            marks = ', '.join(m for m, on in (('refused by the check', bool(p['refused'])),
                                              (f'{p["diverged_runs"]} diverged',
                                               p['diverged_runs'] > 0),
                                              ('saturating', p['saturating'])) if on)
            fmt = '{:.3g} / {:.3g}'.format
            lines.append(f'| {p["gain"]:.3g} | {fmt(*p["pos_err_rms_deg"])} | '
                         f'{fmt(*p["est_err_rms"])} | {fmt(*p["dtau_rms"])} | {marks} |')
        best = data['best']
        lines += ['', f'Best (least tracking error, stable, not saturating): '
                  f'{best["gain"]:.3g}' if best else 'Best: none stable', '']
    t = result.get('run_seconds', {})
    if t:
        lines.append(f'{t["runs"]} runs, {t["mean"]:.2f} s each on average, {t["max"]:.2f} s at '
                     f'most, {t["over_one_second"]} over one second.')
    return '\n'.join(lines) + '\n'


def noise_markdown(result: dict) -> str:
    """Return the noise study as a Markdown table."""
    joints = result['joints']
    lines = [f'| estimator (gains) | noise | pos err (deg) {"/".join(joints)} | est err (rad/s) | '
             'dtau_rms (N m) | spikes drawn / reaching the estimator | diverged |',
             '|---|---|---|---|---|---|---|']
    fmt = '{:.3g} / {:.3g}'.format
    for name, data in result['estimators'].items():
        g = ', '.join(f'{x:.3g}' for x in data['gains'])
        for label, m in data['cases'].items():
            spikes = ''
            if label == 'spikes':
                spikes = ', '.join(f'{j} {a} / {b}' for j, a, b in zip(
                    joints, m['spikes'], m['spikes_reaching_estimator']))
            lines.append(f'| {name} ({g}) | {label} | {fmt(*m["pos_err_rms_deg"])} | '
                         f'{fmt(*m["est_err_rms"])} | {fmt(*m["dtau_rms"])} | {spikes} | '
                         f'{m["diverged_runs"]} |')
    t = result.get('run_seconds', {})
    if t:
        lines += ['', f'{t["runs"]} runs, {t["mean"]:.2f} s each on average, {t["max"]:.2f} s '
                  f'at most, {t["over_one_second"]} over one second.']
    return '\n'.join(lines) + '\n'


# -- model mismatch ----------------------------------------------------------------------------
#: each estimator's best gain of the package's sweep (docs/results/sweep.md, from
#: ``run_experiment --study all --allow-unsafe-gains --seed 0``: the least tracking error among
#: the stable, non-saturating points), as an index into its grid of :data:`SWEEPS`
SWEEP_BEST_INDEX = {'observer': 2, 'filtered_diff': 6, 'kalman': 5, 'levant': 4,
                    'full_order': 1}


#: the estimator every other one is compared with (the paper's baseline)
BASELINE = 'filtered_diff'


def documented_best() -> Dict[str, float]:
    """Return the sweep's best gain per estimator (:data:`SWEEP_BEST_INDEX`), one for all."""
    return {name: float(SWEEPS[name][0][k]) for name, k in SWEEP_BEST_INDEX.items()}


def mismatch_cases(setup, cases: Optional[Sequence[str]], study: str) -> List[str]:
    """
    Return the mismatch cases a study runs, checked, and check that its setup is dry.

    :param setup: the experiment (its hydrodynamic keys must be unset: the water is a case)
    :param cases: case names (default :data:`~.mismatch.DEFAULT_CASES`)
    :param study: the study's name, for the error
    :raises ConfigError: on an unknown case or a setup already in water
    """
    cases = list(cases or DEFAULT_CASES)
    unknown = [c for c in cases if c not in CASES]
    if unknown:
        raise ConfigError(f'--cases: unknown {", ".join(unknown)} (known: {", ".join(CASES)})')
    if setup.hydro().enabled():
        raise ConfigError(f'parameters: the {study} study needs a dry plant (its water case '
                          'adds the water); drop the hydrodynamic keys')
    return cases


def mismatch_study(setup, estimators: Sequence[str], best: Dict[str, Optional[float]],
                   cases: Optional[Sequence[str]] = None, seed: int = 0,
                   seeds: int = STUDY_SEEDS, jobs: int = 2, quiet: bool = False,
                   cluster=None, store: Optional[TaskStore] = None) -> dict:
    """
    Run each estimator at its ``best`` gain on every plant of :data:`~.mismatch.CASES`.

    The estimators and the controller keep ``setup``'s nominal model; only the plant changes.
    Per estimator and case, ``beats_baseline`` tells whether its tracking error (mean over
    joints and seeds) is below :data:`BASELINE`'s on the same plant and noise.

    :param setup: the experiment (dry: its hydrodynamic keys unset)
    :param estimators: the estimators
    :param best: gain per estimator (one for all joints); None or missing: the setup's own
    :param cases: case names (default :data:`~.mismatch.DEFAULT_CASES`)
    :param seed: the first seed
    :param seeds: seeds per case
    :param jobs: processes
    :param quiet: no progress output
    :param cluster: None, or a :class:`~manip_observer.offline.pool.Cluster` to run on
    :param store: the study's finished runs (:func:`~manip_observer.offline.runs.run_many`)
    :raises ConfigError: on an unknown case or a setup already in water
    """
    cases = mismatch_cases(setup, cases, 'mismatch')
    tasks = []
    for name in estimators:
        base = setup if best.get(name) is None else set_gain(setup, name, best[name])
        for case in cases:
            for k in range(seed, seed + seeds):
                tasks.append(((name, case), base, name, k, False, case))
    results = run_many(tasks, jobs, quiet, 'mismatch', cluster, store)
    per: Dict[tuple, List[dict]] = {}
    for key, m, _ in results:
        per.setdefault(key, []).append(m)
    out: Dict[str, object] = {'study': 'mismatch', 'seeds': list(range(seed, seed + seeds)),
                              'joints': cached_arm(setup).joint_names, 'baseline': BASELINE,
                              'cases': {c: CASES[c].description for c in cases},
                              'estimators': {}}
    for name in estimators:
        data = {c: mean_over_seeds(per[(name, c)]) for c in cases}
        out['estimators'][name] = {'gains': per[(name, cases[0])][0]['gains'], 'cases': data}
    if BASELINE in estimators:
        mismatch_verdicts(out)
    out['run_seconds'] = run_timing(results)
    out['setup'] = {k: getattr(setup, k) for k in setup.__dataclass_fields__}
    return out


def _tracking(m: dict) -> float:
    values = m['pos_err_rms_deg']
    if any(v is None for v in values):   # a diverged run, stored as null
        return float('inf')
    return float(np.mean(values))


def mismatch_verdicts(result: dict) -> None:
    """
    Compare every estimator with :data:`BASELINE` on each plant, seed by seed, in ``result``.

    Per estimator and case: ``tracking_ratio_to_baseline`` (mean over joints and seeds),
    ``seeds_better`` (seeds, paired by the same noise, where its tracking error, mean over
    joints, is below the baseline's), ``verdict``: ``wins`` when better on every seed and on
    the mean, ``loses`` when worse on every seed, ``tie`` otherwise; ``beats_baseline`` =
    ``wins``. ``survives`` per estimator: :func:`mass_margin`.
    """
    base = result['estimators'][BASELINE]['cases']
    for name, data in result['estimators'].items():
        for c, m in data['cases'].items():
            b = base[c]
            ratio = _tracking(m) / _tracking(b)
            ref = {p['seed']: _tracking(p) for p in b['per_seed']}
            mine = [(_tracking(p), ref[p['seed']]) for p in m['per_seed']]
            better = sum(x < y for x, y in mine)
            worse = sum(x > y for x, y in mine)
            m['tracking_ratio_to_baseline'] = ratio
            m['seeds_better'] = int(better)
            if better == len(mine) and ratio < 1.0 and m['diverged_runs'] == 0:
                m['verdict'] = 'wins'
            elif worse == len(mine):
                m['verdict'] = 'loses'
            else:
                m['verdict'] = 'tie'
            m['beats_baseline'] = m['verdict'] == 'wins'
    result['survives'] = {name: mass_margin(data['cases'])
                          for name, data in result['estimators'].items() if name != BASELINE}


def mass_margin(cases: Dict[str, dict]) -> dict:
    """
    Return the largest link-mass errors, lighter and heavier, up to which an estimator still wins.

    :param cases: one estimator's cases of :func:`mismatch_study` (with ``beats_baseline``)
    :returns: ``{'lighter': f, 'heavier': f}``, the fractional error (0.2: 20 %) of the
        ``mass_x`` cases beaten in a row from the nominal outward (0: not even the first; None
        when the nominal case itself is lost or absent)
    """
    if not cases.get('nominal', {}).get('beats_baseline'):
        return {'lighter': None, 'heavier': None}
    scales = sorted(float(c[len('mass_x'):]) for c in cases if c.startswith('mass_x'))
    out = {}
    for side, ordered in (('lighter', sorted((s for s in scales if s < 1.0), reverse=True)),
                          ('heavier', [s for s in scales if s > 1.0])):
        margin = 0.0
        for s in ordered:
            if not cases[f'mass_x{s:g}']['beats_baseline']:
                break
            margin = abs(s - 1.0)
        out[side] = round(margin, 6)
    return out


def mismatch_markdown(result: dict) -> str:
    """Return the mismatch study as Markdown: tracking and estimation error per case."""
    joints = result['joints']
    names = list(result['estimators'])
    base = result.get('baseline') if result.get('baseline') in names else None
    gains = ', '.join(f'{n} {", ".join(f"{g:.3g}" for g in sorted(set(d["gains"])))}'
                      for n, d in result['estimators'].items())
    lines = [f'Each estimator at its gain ({gains}); mean over seeds {result["seeds"][0]}..'
             f'{result["seeds"][-1]}; each cell {" / ".join(joints)}.', '']
    fmt = ' / '.join(['{:.3g}'] * len(joints)).format
    for metric, title in (('pos_err_rms_deg', 'RMS position tracking error (deg)'),
                          ('est_err_rms', 'RMS velocity estimation error (rad/s)')):
        lines += [f'### {title}', '']
        if base:
            lines += [f'In brackets: the mean over joints relative to {base} on the same plant; '
                      '**bold**: below it. †n: n runs diverged; ‡: more than '
                      f'{100 * SATURATION_MARK:g} % of the commands at an effort limit.', '']
        lines += ['| case | ' + ' | '.join(names) + ' |', '|---|' + '---|' * len(names)]
        for case in result['cases']:
            cells = []
            for n in names:
                m = result['estimators'][n]['cases'][case]
                cell = fmt(*m[metric])
                if base:
                    ratio = np.mean(m[metric]) / np.mean(
                        result['estimators'][base]['cases'][case][metric])
                    cell += f' ({ratio:.2f})'
                    if n != base and ratio < 1.0:
                        cell = f'**{cell}**'
                if m['diverged_runs']:
                    cell += f' †{m["diverged_runs"]}'
                if m['saturated_fraction'] > SATURATION_MARK:
                    cell += ' ‡'
                cells.append(cell)
            lines.append(f'| {case} | ' + ' | '.join(cells) + ' |')
        lines.append('')
    lines += ['| case | what the plant has that the model lacks |', '|---|---|']
    lines += [f'| {c} | {d} |' for c, d in result['cases'].items()]
    if result.get('survives'):
        def pct(x):
            return '—' if x is None else f'{100 * x:.0f} %'
        n_seeds = len(result['seeds'])
        lines += ['', f'### Tracking better than {base}: in which cases', '',
                  f'Won: better on all {n_seeds} seeds (same noise) and on the mean; lost: '
                  f'worse on all {n_seeds}; tie: otherwise. The link-mass error survived: the '
                  'largest error of the mass_x cases won in a row from the exact model '
                  'outward.', '',
                  '| estimator | link mass error it survives (lighter / heavier) | cases won | '
                  'ties | cases lost |', '|---|---|---|---|---|']
        for n, margin in result['survives'].items():
            cases = result['estimators'][n]['cases']
            sets = {v: [c for c, m in cases.items() if m['verdict'] == v]
                    for v in ('wins', 'tie', 'loses')}
            lines.append(f'| {n} | {pct(margin["lighter"])} / {pct(margin["heavier"])} | '
                         + ' | '.join(', '.join(sets[v]) or 'none'
                                      for v in ('wins', 'tie', 'loses')) + ' |')
    t = result.get('run_seconds', {})
    if t:
        lines += ['', f'{t["runs"]} runs, {t["mean"]:.2f} s each on average, {t["max"]:.2f} s '
                  f'at most, {t["over_one_second"]} over one second.']
    return '\n'.join(lines) + '\n'


def mismatch_figures(result: dict, out: Path) -> List[Path]:
    """Draw the mismatch study: tracking and estimation error per estimator and case."""
    plt = pyplot()
    names = list(result['estimators'])
    cases = list(result['cases'])
    fig, axes = plt.subplots(2, 1, figsize=(13, 8), sharex=True)
    width = 0.8 / len(names)
    x = np.arange(len(cases))
    for ax, metric, ylabel in ((axes[0], 'pos_err_rms_deg', 'RMS tracking error (deg)'),
                               (axes[1], 'est_err_rms', 'RMS estimation error (rad/s)')):
        for k, name in enumerate(names):
            data = result['estimators'][name]['cases']
            vals = [np.mean(data[c][metric]) if _finite(data[c], metric) else np.nan
                    for c in cases]
            bars = ax.bar(x + (k - (len(names) - 1) / 2) * width, vals, width, label=name,
                          color=f'C{k}')
            for bar, c in zip(bars, cases):
                if data[c]['diverged_runs']:
                    bar.set_hatch('xx')
        ax.set_yscale('log')
        ax.set_ylabel(ylabel + ',\nmean of joints and seeds')
        ax.grid(True, axis='y', which='both', lw=0.3)
    axes[1].set_xticks(x)
    axes[1].set_xticklabels(cases, rotation=30, ha='right', fontsize=8)
    axes[0].legend(fontsize=8, ncol=len(names))
    fig.suptitle('Model mismatch: the plant differs from the model of the estimators and the '
                 f'controller ({len(result["seeds"])} seeds; hatched: a run diverged)')
    p = save_figure(fig, out / 'mismatch_study.png')
    return [p]
