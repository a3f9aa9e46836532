"""
The mismatch cases after identification: every estimator with the identified model (no ROS).

For each plant of :data:`manip_observer.offline.mismatch.CASES` (the estimators' and the
controller's model is the URDF's; the plant differs from it):

1. an identification run: the mismatched plant tracking the excitation trajectory
   (``trajectory: excitation``, :data:`IDENT_DURATION` s, seed :data:`IDENT_SEED`, the paper's
   potentiometer noise, :data:`LOOP_ESTIMATOR` in the loop, which needs no model), written as a
   bag (``joint_states``, ``joint_states_true``, ``effort_controller/commands``) as a user
   records one;
2. ``identify_model``'s path on that bag (:func:`manip_observer.ident.dataset.read_recording`,
   :func:`manip_observer.ident.identification.identify`, held out :data:`HOLDOUT`; the per-link net
   weight on for the arm in water), written as the case's MODEL.yaml;
3. the closed loop on the standard quintic task with the identified model, :data:`SEEDS`
   seeds, every estimator of :data:`ESTIMATORS` at each gain of :func:`tuning_grid` (a small
   per-case sweep around the documented best; ``model_kf``: S from the identified residual, and
   factors of it); each estimator's closed-loop figure is at its gain of least tracking error
   (mean over joints and seeds, stable and not saturating). For contrast the same with the
   URDF's model at the documented best (``model_kf``: its default, 1 N m of disturbance);
4. replay: :data:`SEEDS` held-out bags of the mismatched plant on the quintic task (seeds from
   :data:`REPLAY_SEED`, :data:`LOOP_ESTIMATOR` in the loop), each estimator replayed over them
   with the identified model at its gain of least estimation error in step 3 (tuned on the
   closed-loop runs, scored on the held-out bags), and with the URDF's for contrast.

Verdict per case and joint (:func:`judge`): ``model_kf`` is as good as the best other estimator
on that joint when its mean is not above the other's by more than max(:data:`SHARE` of the
other's mean, 2 standard errors of the paired per-seed difference); judged on tracking error
(closed loop) and estimation error (replay). And whether the observer beats
``filtered_diff`` (tracking error, mean over joints, on every seed) before and after.
"""

from dataclasses import replace
import math
from pathlib import Path
import shutil
import time
from typing import Dict, List, Optional, Sequence

import numpy as np

from .arms import rule_markdown
from .sweeps import (documented_best, mean_over_seeds, mismatch_cases, refused_reason, run_timing,
                     SATURATION_MARK, SWEEP_BEST_INDEX, SWEEPS)
from ..bag.bagfile import BagWriter, float64_multi_array, joint_state
from ..config.params import ConfigError, gains_key
from ..core.model_file import model_document, write_model_file
from ..estimators.model_kf import disturbance_density
from ..ident.dataset import read_recording
from ..ident.identification import identify
from ..offline.closed_loop import simulate
from ..offline.mismatch import CASES
from ..offline.pool import resumable_map, TaskStore
from ..offline.replay import read_events, ReplaySettings, truth_rms
from ..offline.report import pyplot, save_figure
from ..offline.runs import cached_arm, cached_plant, run_many
from ..runtime.pipeline import EstimationPipeline


#: the compared estimators; ``model_kf`` is judged against the best of the others
ESTIMATORS = ('observer', 'filtered_diff', 'kalman', 'model_kf')


#: the estimator in the loop while the identification and held-out bags are recorded: it needs
#: no model, so the recording does not depend on the model being identified
LOOP_ESTIMATOR = 'filtered_diff'


#: s, the identification run (the excitation's blend-in included)
IDENT_DURATION = 20.0


#: where the identification run excites the arm: ``task`` (default) centres the excitation on
#: the midpoint of the task's start and goal with a peak of :data:`TASK_EXCITATION_AMPLITUDE`
#: per joint (scaled into the URDF limits), so that the model is fitted over the range the task
#: uses; ``start``: the parameter file's excitation around the start position (0.5 rad: the
#: task's goal, 1.0 / 1.5 rad, lies outside it)
IDENT_EXCITATIONS = ('task', 'start')


#: rad, the peak of the ``task`` excitation before scaling into the limits
TASK_EXCITATION_AMPLITUDE = 1.0


#: the identification run's noise seed (the closed-loop seeds start at the study's seed)
IDENT_SEED = 100


#: the held-out bags' first noise seed
REPLAY_SEED = 200


#: the last part of the identification bag held out of the fit
HOLDOUT = 0.3


#: seeds per closed-loop point and held-out bags per case
SEEDS = 5


#: the per-case sweep: steps in the estimator's :data:`~.study.SWEEPS` grid around the
#: documented best (a factor 1.7 per step for K and a, 7.7 for the kalman's S); with one step
#: each way the observer's best lies at an end of it in 16 of the 18 cases
GRID_STEPS = (-2, -1, 0, 1, 2)


#: model_kf's per-case sweep: (its disturbance's correlation time T in s, a factor of S from the
#: identified residual, 2 rms^2 / T); (1, 1) is the default rule. Below 1: the residual of an
#: identification includes the noise of the smoothed acceleration (the exact model's own
#: residual is about 1.1 / 0.2 N m on the PUMA's bag), so it overstates the model error; above
#: 1 and T = 10 s: factors 10-100 track the mass_x1.3 elbow best, at T 1-10 s (T = 0.1 s and
#: a factor 0.1 are worse there); up to 1e5: on the coulomb case (hold-compensated loop) the
#: shoulder's tracking error falls with the factor up to there (0.098 deg at 100, 0.064 at
#: 1e5), the elbow's rises (0.025 to 0.043): the per-joint points (:func:`per_joint_points`)
#: take each joint's own. T = inf, a random walk (S from 2 rms^2 x 1 s): a static model error
#: is absorbed whole, where the Gauss-Markov d's pull to 0 leaves a velocity bias at rest (PUMA
#: mass_x0.7, hold compensation: per-joint factors (1, 0.01) track to 0.072 / 0.020 deg at
#: T = inf, 0.080 / 0.020 at T = 1 s, where the shoulder needs a factor of 1e3 and the elbow
#: pays for it through the coupled covariance)
MODEL_KF_POINTS = ((1.0, 0.001), (1.0, 0.01), (1.0, 0.1), (1.0, 1.0), (1.0, 10.0),
                   (1.0, 100.0), (1.0, 1e3), (1.0, 1e4), (1.0, 1e5), (10.0, 10.0), (10.0, 100.0),
                   (math.inf, 0.001), (math.inf, 0.01), (math.inf, 0.1), (math.inf, 1.0),
                   (math.inf, 10.0))


#: the relative margin of "as good as"
SHARE = 0.05


#: the closed loop of ``model_kf`` with the disturbance feed-forward (the controller cancels its
#: d^; ``disturbance_feedforward``), run with ``feedforward``: its own sweep over model_kf's
#: grid, judged against the same others; in replay it is model_kf (no loop to close)
FEEDFORWARD = 'model_kf_ff'
BAG_TOPICS = (('/joint_states', 'sensor_msgs/msg/JointState'),
              ('/joint_states_true', 'sensor_msgs/msg/JointState'),
              ('/effort_controller/commands', 'std_msgs/msg/Float64MultiArray'))


def _ns(t: float) -> int:
    return int(round(t * 1e9))


def write_bag(run, arm, path: Path, t0: float = -math.inf, t1: float = math.inf) -> None:
    """
    Write a closed-loop run as the nodes record it (log time = stamp = simulation time).

    :param run: :class:`~manip_observer.offline.closed_loop.Run`
    :param arm: its model (joint names; the holding torque before the first command)
    :param path: the bag folder to create (sqlite3)
    :param t0: s, the first time written (default: the run's start)
    :param t1: s, the messages before this time are written (default: to the run's end)
    """
    names = arm.joint_names
    with BagWriter(path, storage='sqlite3') as bag:
        for topic, typ in BAG_TOPICS:
            bag.add_topic(topic, typ)
        events = [(t, 0, i) for i, t in enumerate(run.t_sample) if t0 <= t < t1]
        events += [(t, 1, i) for i, t in enumerate(run.t_ctrl) if t0 <= t < t1]
        for t, kind, i in sorted(events):  # a sample before a command at a tie
            ns = _ns(t)
            if kind == 1:
                bag.write_message('/effort_controller/commands', ns,
                                  float64_multi_array(run.tau[i]))
                continue
            bag.write_message('/joint_states', ns, joint_state(ns, names, run.q_meas[i]))
            c = int(np.searchsorted(run.t_ctrl, t, side='right')) - 1
            tau = run.tau[c] if c >= 0 else arm.gravity(run.q_true_s[i])
            bag.write_message('/joint_states_true', ns,
                              joint_state(ns, names, run.q_true_s[i], run.v_true_s[i], tau))


def _record(setup, case: str, seed: int, path: Path):
    """Simulate the mismatched plant of ``case`` under ``setup`` and write it as a bag."""
    nominal = cached_arm(replace(setup, model_params=''))
    plant = cached_plant(setup, case)
    run = simulate(replace(setup, model_params=''), LOOP_ESTIMATOR, seed, nominal, plant.arm,
                   plant.hydro, plant.extra_torque)
    if run.diverged:
        raise ConfigError(f'{case}: the recording at seed {seed} diverged')
    write_bag(run, nominal, path)
    return run


def identification_setup(setup, duration: float = IDENT_DURATION, where: str = 'task'):
    """
    Return the closed loop of a case's identification run: ``setup`` on the excitation.

    :param setup: the study's experiment
    :param duration: s, the run
    :param where: one of :data:`IDENT_EXCITATIONS` (``task``: centred on the task's midpoint,
        peak :data:`TASK_EXCITATION_AMPLITUDE`; ``start``: the setup's own excitation)
    """
    exc = replace(setup, trajectory='excitation', duration=duration, model_params='')
    if where == 'task':
        start = np.asarray(setup.initial_position, dtype=float)
        goal = np.asarray(setup.goal_position, dtype=float)
        exc = replace(exc, initial_position=((start + goal) / 2.0).tolist(),
                      initial_velocity=[0.0] * start.size,
                      excitation_amplitude=[TASK_EXCITATION_AMPLITUDE])
    return exc


def prepare_case(task: tuple) -> dict:
    """
    Record and identify one case, and record its held-out bags.

    :param task: (setup, case, folder, identification run's duration in s, excitation: one of
        :data:`IDENT_EXCITATIONS`)

    :returns: the identification's figures and the paths of MODEL.yaml and the bags
    """
    setup, case, folder, duration, where = task
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    exc = identification_setup(setup, duration, where)
    ident_bag = folder / 'identification_bag'
    _record(exc, case, IDENT_SEED, ident_bag)
    prior = cached_arm(replace(setup, model_params=''))
    water = case == 'water'
    t, q, tau = read_recording(ident_bag, prior.joint_names)
    # no offset: the simulated arm applies the command exactly, and over the excitation's
    # range an offset trades against the gravity moments (mass x1.3: a 2.9 N m shoulder offset
    # fitted, the shoulder's first moment 5.8 % low, tracking 0.58 deg against 0.18)
    res = identify(prior, t, q, tau, holdout=HOLDOUT, net_weight=water, offset=False)
    model = folder / 'MODEL.yaml'
    report = {'source_bag': str(ident_bag), 'holdout': HOLDOUT,
              'condition_number': float(res.condition_number),
              'regularisation': float(res.regularisation),
              'torque_residual_rms_urdf': [float(x) for x in res.residual_rms_prior]}
    write_model_file(model, model_document(res.arm, report))
    bags = []
    for k in range(SEEDS):
        path = folder / f'heldout_bag_{k}'
        _record(replace(setup, model_params=''), case, REPLAY_SEED + k, path)
        bags.append(str(path))
    return {'case': case, 'model': str(model), 'bags': bags, 'net_weight': water,
            'condition_number': float(res.condition_number),
            'poor_excitation': bool(res.poor_excitation),
            'regularisation': float(res.regularisation),
            'residual_rms_urdf': [float(x) for x in res.residual_rms_prior],
            'residual_rms_identified': [float(x) for x in res.residual_rms],
            'samples': int(t.size), 'seconds': time.perf_counter() - t0}


def tuning_grid(name: str, arm, best: Optional[Dict[str, float]] = None) -> List[dict]:
    """
    Return the per-case sweep of ``name``: per point its gains and, for model_kf, its T.

    :param name: an estimator of :data:`ESTIMATORS`
    :param arm: the identified model (model_kf: its ``torque_residual_rms``)
    :param best: the centre gain per estimator (default the documented best on the PUMA);
        the grid keeps :data:`~.study.SWEEPS`' ratios around its documented best
    :returns: ``[{'gains': [...], 'correlation_time': s or None}, ...]``
    """
    if name == 'model_kf':
        rms = np.maximum(np.asarray(arm.torque_residual_rms, dtype=float), 1e-6)
        return [{'gains': (f * disturbance_density(rms, t)).tolist(), 'correlation_time': t}
                for t, f in MODEL_KF_POINTS]
    grid = SWEEPS[name][0]
    k = SWEEP_BEST_INDEX[name]
    scale = 1.0 if best is None else float(best[name]) / float(grid[k])
    return [{'gains': [float(grid[k + d]) * scale], 'correlation_time': None}
            for d in GRID_STEPS if 0 <= k + d < len(grid)]


def _with_gains(setup, name: str, gains: Optional[List[float]],
                correlation_time: Optional[float] = None):
    out = replace(setup, **{gains_key(name): None if gains is None else list(gains)})
    if correlation_time is not None:
        out = replace(out, model_kf_correlation_time=float(correlation_time))
    return out


def _estimator(name: str) -> str:
    # the estimator a closed-loop variant runs (FEEDFORWARD: model_kf)
    return 'model_kf' if name == FEEDFORWARD else name


def _loop_setup(setup, name: str, gains: Optional[List[float]],
                correlation_time: Optional[float] = None):
    # the closed loop of ``name`` (an estimator or FEEDFORWARD) at a point of its sweep
    out = _with_gains(setup, _estimator(name), gains, correlation_time)
    return replace(out, disturbance_feedforward=name == FEEDFORWARD)


#: the identification and replay stages' names in a study's TaskStore
IDENT_STAGE = 'identification'
REPLAY_STAGE = 'replay'


def _replay_case(task: tuple) -> list:
    """
    Replay estimator settings over a case's held-out bags, each bag read once.

    :param task: (bags, [(key, setup, estimator name), ...])
    :returns: [(key, [est_err_rms per bag]), ...]
    """
    bags, settings = task
    rms: Dict[tuple, list] = {key: [] for key, _, _ in settings}
    for bag in bags:
        events, truth, _ = read_events(ReplaySettings(input=bag))
        for key, setup, name in settings:
            pipe = EstimationPipeline(cached_arm(setup), name, setup.gains_for(name),
                                      setup.max_gap, period=setup.sample_period,
                                      options=setup.options_for(name))
            rms[key].append(truth_rms(events, pipe, truth))
    return [(key, rms[key]) for key, _, _ in settings]


def _sweep_points(per: Dict[tuple, List[dict]], grids: Dict[tuple, List[dict]], case: str,
                  name: str) -> List[dict]:
    # the sweep's points of (case, estimator) with their seed means
    pts = []
    for k, point in enumerate(grids[(case, name)]):
        p = mean_over_seeds(per[('identified', case, name, k)])
        p.update(point)
        p.setdefault('per_joint', False)
        p['refused'] = ''
        pts.append(p)
    return pts


def _usable(points: List[dict]) -> List[dict]:
    # the points a choice may take: none of their runs diverged, refused or saturated
    return [p for p in points if p['diverged_runs'] == 0 and not p['refused']
            and p['saturated_fraction'] <= SATURATION_MARK]


def _choose(points: List[dict], metric: str) -> Optional[dict]:
    ok = _usable(points)
    if not ok:
        return None
    return min(ok, key=lambda p: float(np.mean(p[metric])))


def per_joint_points(points: List[dict], n: int, metric: str = 'pos_err_rms_deg') -> List[dict]:
    """
    Return the sweep's per-joint points: each joint's gain from the point best on that joint.

    Only points usable by :func:`_choose` (not diverged, refused or saturated) count; one
    per-joint point per correlation time of the sweep (model_kf's T is one for all joints; the
    other estimators have none), none where every joint's best is the same point (nothing new
    to run).

    :param points: the sweep's points with their seed means (``gains``, ``correlation_time``,
        ``metric`` per joint)
    :param n: joints
    :returns: ``[{'gains': [per joint], 'correlation_time': T or None}, ...]``
    """
    ok = _usable(points)
    out = []
    for t in dict.fromkeys(p['correlation_time'] for p in ok):   # in the sweep's order
        same = [p for p in ok if p['correlation_time'] == t]
        picks = [min(same, key=lambda p: float(p[metric][j])) for j in range(n)]
        if all(p is picks[0] for p in picks):
            continue
        gains = [float(np.broadcast_to(np.asarray(p['gains'], dtype=float), (n,))[j])
                 for j, p in enumerate(picks)]
        out.append({'gains': gains, 'correlation_time': t})
    return out


def compare_joint(mine: np.ndarray, other: np.ndarray) -> dict:
    """
    Return whether ``mine`` is as good as ``other`` on one joint (errors per seed, paired).

    As good: mean(mine) - mean(other) <= max(:data:`SHARE` x mean(other), 2 SE), SE the
    standard error of the paired difference over the seeds.
    """
    diff = np.asarray(mine, dtype=float) - np.asarray(other, dtype=float)
    se = float(np.std(diff, ddof=1) / np.sqrt(diff.size)) if diff.size > 1 else 0.0
    margin = max(SHARE * float(np.mean(other)), 2.0 * se)
    excess = float(np.mean(diff))
    return {'excess': excess, 'margin': margin, 'relative': excess / float(np.mean(other)),
            'as_good': bool(excess <= margin)}


def judge(per_estimator: Dict[str, np.ndarray], joints: Sequence[str],
          candidate: str = 'model_kf') -> dict:
    """
    Judge ``candidate`` against the best other estimator on every joint.

    :param per_estimator: name -> errors, (seeds, joints), the same seeds in the same order
    :param joints: the joint names
    :param candidate: the judged estimator
    :returns: per joint the best other estimator and :func:`compare_joint`'s figures; ``all``
    """
    out: Dict[str, object] = {}
    mine = np.asarray(per_estimator[candidate], dtype=float)
    others = {n: np.asarray(v, dtype=float) for n, v in per_estimator.items() if n != candidate}
    ok = True
    for j, name in enumerate(joints):
        best = min(others, key=lambda n: float(np.mean(others[n][:, j])))
        verdict = compare_joint(mine[:, j], others[best][:, j])
        verdict['best_other'] = best
        out[name] = verdict
        ok = ok and verdict['as_good']
    out['all'] = bool(ok)
    return out


def observer_vs_baseline(obs: List[dict], fd: List[dict]) -> dict:
    """Return the observer's tracking error relative to filtered_diff (mean over joints)."""
    a = np.array([np.mean(m['pos_err_rms_deg']) for m in obs])
    b = np.array([np.mean(m['pos_err_rms_deg']) for m in fd])
    return {'ratio': float(a.mean() / b.mean()), 'seeds_better': int(np.sum(a < b)),
            'wins': bool(np.all(a < b))}


def _per_seed(points: dict, metric: str) -> np.ndarray:
    return np.array([m[metric] for m in sorted(points['per_seed'], key=lambda m: m['seed'])],
                    dtype=float)


def identified_study(setup, cases: Optional[Sequence[str]] = None, out: Path = Path('.'),
                     seed: int = 0, seeds: int = SEEDS, jobs: int = 2,
                     quiet: bool = False, ident_duration: float = IDENT_DURATION,
                     ident_excitation: str = 'task',
                     best: Optional[Dict[str, float]] = None,
                     feedforward: bool = False, cluster=None,
                     store: Optional[TaskStore] = None) -> dict:
    """
    Run the study of the module text; the bags and models go under ``out/cases/CASE/``.

    :param setup: the experiment (dry; its model_params unset: the URDF is the prior)
    :param cases: case names (default every case of :data:`~.mismatch.CASES`)
    :param out: the output folder
    :param seed: the closed loop's first seed
    :param seeds: closed-loop seeds per point (the held-out bags stay :data:`SEEDS`)
    :param jobs: processes
    :param quiet: no progress output
    :param ident_duration: s, each identification run
    :param ident_excitation: one of :data:`IDENT_EXCITATIONS`
    :param best: per estimator the gain the sweep is centred on and the URDF contrast runs at
        (default the documented best on the PUMA; another arm: :mod:`~.arms`' rule)
    :param feedforward: also run :data:`FEEDFORWARD`, model_kf with the disturbance
        feed-forward (``setup``'s own ``disturbance_feedforward`` is not used: every other
        loop is eq. 6 without it)
    :param cluster: None, or a :class:`~manip_observer.offline.pool.Cluster` to run every
        stage on (its workers write and read ``out`` at the same path)
    :param store: the study's finished tasks: identifications, closed-loop runs and replays
        found there are not run again (a resumed case's identification starts its folder
        afresh)
    :raises ConfigError: on an unknown case, a setup in water or with a model file
    """
    t_start = time.perf_counter()
    cases = mismatch_cases(setup, cases, 'identified')
    if setup.model_params:
        raise ConfigError('--model-params: the identified study identifies its own models')
    if ident_excitation not in IDENT_EXCITATIONS:
        raise ConfigError(f'identification excitation: {ident_excitation!r} is not one of '
                          f'{", ".join(IDENT_EXCITATIONS)}')
    setup = replace(setup, trajectory='quintic', disturbance_feedforward=False)
    loops = ESTIMATORS + ((FEEDFORWARD,) if feedforward else ())
    best = dict(documented_best() if best is None else best)
    folders = {c: Path(out) / 'cases' / c for c in cases}
    if not quiet:
        print(f'identifying {len(cases)} plants ...', flush=True)
    work = [(setup, c, str(folders[c]), ident_duration, ident_excitation) for c in cases]
    if store is not None and store.resume:
        for item in work:
            if store.get(IDENT_STAGE, item) is None and Path(item[2]).exists():
                shutil.rmtree(item[2])   # what a killed identification left: its bags unclosed
    prepared = {p['case']: p for p in resumable_map(prepare_case, work, IDENT_STAGE, jobs,
                                                    cluster, store)}
    joints = cached_arm(setup).joint_names
    tasks = []
    grids: Dict[tuple, List[List[float]]] = {}
    for c in cases:
        ident = replace(setup, model_params=prepared[c]['model'])
        arm = cached_arm(ident)
        for name in loops:
            est = _estimator(name)
            # a point the nodes' safety checks refuse is not run (filtered_diff's a = 190 1/s:
            # a Delta > 1 at 150 Hz); model_kf's checks do not depend on its S
            grids[(c, name)] = [p for p in tuning_grid(est, arm, best)
                                if est == 'model_kf'
                                or not refused_reason(ident, name, p['gains'][0])]
            for k, point in enumerate(grids[(c, name)]):
                s = _loop_setup(ident, name, point['gains'], point['correlation_time'])
                for sd in range(seed, seed + seeds):
                    tasks.append((('identified', c, name, k), s, est, sd, False, c))
            if name == FEEDFORWARD:
                continue   # no URDF contrast: model_kf's is there
            s = _with_gains(setup, name, [best[name]] if name in best else None)
            for sd in range(seed, seed + seeds):
                tasks.append((('urdf', c, name, 0), s, name, sd, False, c))
        # the reference: the controller (with the identified model) fed the true velocity
        s = replace(_with_gains(ident, LOOP_ESTIMATOR, [best[LOOP_ESTIMATOR]]),
                    true_velocity=True)
        for sd in range(seed, seed + seeds):
            tasks.append((('truth', c, LOOP_ESTIMATOR, 0), s, LOOP_ESTIMATOR, sd, False, c))
    results = run_many(tasks, jobs, quiet, 'identified', cluster, store)
    per: Dict[tuple, List[dict]] = {}
    for key, m, _ in results:
        per.setdefault(key, []).append(m)
    # each estimator's per-joint points: the gain best on each joint, run as more points
    extra = []
    for c in cases:
        ident = replace(setup, model_params=prepared[c]['model'])
        for name in loops:
            est = _estimator(name)
            for point in per_joint_points(_sweep_points(per, grids, c, name), len(joints)):
                if est != 'model_kf' and refused_reason(ident, name, point['gains']):
                    continue
                grids[(c, name)].append(dict(point, per_joint=True))
                k = len(grids[(c, name)]) - 1
                s = _loop_setup(ident, name, point['gains'], point['correlation_time'])
                for sd in range(seed, seed + seeds):
                    extra.append((('identified', c, name, k), s, est, sd, False, c))
    if extra:
        more = run_many(extra, jobs, quiet, 'identified (per joint)', cluster, store)
        for key, m, _ in more:
            per.setdefault(key, []).append(m)
        results = list(results) + list(more)
    data: Dict[str, dict] = {}
    replay_tasks = []
    for c in cases:
        ident = replace(setup, model_params=prepared[c]['model'])
        entry = {'identification': prepared[c], 'identified': {}, 'urdf': {},
                 'true_velocity': mean_over_seeds(per[('truth', c, LOOP_ESTIMATOR, 0)])}
        settings = []
        keep = ('gains', 'correlation_time', 'per_joint', 'pos_err_rms_deg', 'est_err_rms',
                'dtau_rms', 'diverged_runs', 'saturated_fraction')
        for name in loops:
            pts = _sweep_points(per, grids, c, name)
            loop = _choose(pts, 'pos_err_rms_deg') or pts[len(pts) // 2]
            entry['identified'][name] = {'sweep': [{k: p[k] for k in keep} for p in pts],
                                         'closed_loop': loop}
            if name == FEEDFORWARD:
                continue   # replayed as model_kf
            est = _choose(pts, 'est_err_rms') or loop
            entry['identified'][name].update(replay_gains=est['gains'],
                                             replay_correlation_time=est['correlation_time'])
            urdf = mean_over_seeds(per[('urdf', c, name, 0)])
            entry['urdf'][name] = {'closed_loop': urdf}
            settings.append((('identified', c, name),
                             _with_gains(ident, name, est['gains'], est['correlation_time']),
                             name))
            plain = _with_gains(setup, name, [best[name]] if name in best else None)
            settings.append((('urdf', c, name), plain, name))
        replay_tasks.append((prepared[c]['bags'], settings))
        data[c] = entry
    if not quiet:
        print(f'replaying the held-out bags of {len(replay_tasks)} plants ...', flush=True)
    replays = resumable_map(_replay_case, replay_tasks, REPLAY_STAGE, jobs, cluster, store,
                            decode=lambda task, stored: [(tuple(k), v) for k, v in stored])
    for replayed in replays:
        for (model, c, name), rms in replayed:
            data[c][model][name]['replay_est_err_rms'] = np.mean(rms, axis=0).tolist()
            data[c][model][name]['replay_per_bag'] = rms
    for c, entry in data.items():
        for model in ('identified', 'urdf'):
            e = entry[model]
            loop = {n: _per_seed(e[n]['closed_loop'], 'pos_err_rms_deg') for n in ESTIMATORS}
            replay = {n: np.array(e[n]['replay_per_bag'], dtype=float) for n in ESTIMATORS}
            entry[f'{model}_verdict'] = {'tracking': judge(loop, joints),
                                         'replay': judge(replay, joints)}
            if FEEDFORWARD in e:
                # against the same others (model_kf without the feed-forward is not one)
                loop[FEEDFORWARD] = _per_seed(e[FEEDFORWARD]['closed_loop'], 'pos_err_rms_deg')
                del loop['model_kf']
                entry[f'{model}_verdict']['tracking_feedforward'] = judge(loop, joints,
                                                                          FEEDFORWARD)
            entry[f'{model}_observer_vs_filtered_diff'] = observer_vs_baseline(
                e['observer']['closed_loop']['per_seed'],
                e['filtered_diff']['closed_loop']['per_seed'])
    return {'study': 'identified', 'seeds': list(range(seed, seed + seeds)),
            'replay_seeds': list(range(REPLAY_SEED, REPLAY_SEED + SEEDS)),
            'joints': joints, 'estimators': list(ESTIMATORS), 'loops': list(loops),
            'cases': {c: CASES[c].description for c in cases},
            'settings': {'ident_duration_s': ident_duration,
                         'ident_excitation': ident_excitation,
                         'task_excitation_amplitude': TASK_EXCITATION_AMPLITUDE,
                         'ident_seed': IDENT_SEED,
                         'holdout': HOLDOUT, 'loop_estimator': LOOP_ESTIMATOR,
                         'hold_compensation': bool(setup.hold_compensation),
                         'feedforward': bool(feedforward),
                         'grid_steps': list(GRID_STEPS),
                         'model_kf_points': [list(p) for p in MODEL_KF_POINTS],
                         'share': SHARE,
                         'documented_best': best},
            'data': data, 'run_seconds': run_timing(results),
            'total_seconds': time.perf_counter() - t_start}


# -- table and figure --------------------------------------------------------------------------
def _cell(values: Sequence[float]) -> str:
    return ' / '.join(f'{v:.3g}' for v in values)


def _verdict_text(v: dict, joints: Sequence[str]) -> str:
    parts = []
    for j in joints:
        x = v[j]
        mark = 'ok' if x['as_good'] else f'**{100 * x["relative"]:+.0f} %**'
        parts.append(f'{mark} ({x["best_other"]})')
    return ' / '.join(parts)


def _excitation_text(settings: dict) -> str:
    if settings.get('ident_excitation', 'start') == 'task':
        return (f'centred on the task\'s range, peak {settings["task_excitation_amplitude"]:g} '
                'rad per joint')
    return "the parameter file's excitation around the start"


def _controller_text(settings: dict) -> str:
    if settings.get('hold_compensation'):
        return "eq. (6) with hold compensation (at the middle of each command's hold)"
    return "eq. (6) as the paper's (on the latest measurement)"


def identified_markdown(result: dict) -> str:
    """
    Return the study as Markdown: identification, closed loop, replay and the verdicts.

    A result of another arm (``rule``: :mod:`~.arms`' values) starts with the rule's line.
    """
    joints = result['joints']
    names = result['estimators']
    jn = ' / '.join(joints)
    lines = [rule_markdown(result)] if 'rule' in result else []
    lines += [f'Plants of the mismatch study, each identified from its own '
              f'{result["settings"]["ident_duration_s"]:g} s '
              f'excitation bag ({_excitation_text(result["settings"])}, seed '
              f'{result["settings"]["ident_seed"]}, last '
              f'{100 * HOLDOUT:g} % held out); closed loop: quintic task, seeds '
              f'{result["seeds"][0]}..{result["seeds"][-1]}; replay: {SEEDS} held-out bags of '
              f'the plant (seeds {result["replay_seeds"][0]}..{result["replay_seeds"][-1]}); '
              f'{_controller_text(result["settings"])}. Each cell {jn}.', '',
              '### Identification (torque residual RMS on the held-out part, N m)', '',
              '| case | URDF | identified | condition number | regularisation |',
              '|---|---|---|---|---|']
    for c in result['cases']:
        i = result['data'][c]['identification']
        lines.append(f'| {c} | {_cell(i["residual_rms_urdf"])} | '
                     f'{_cell(i["residual_rms_identified"])} | {i["condition_number"]:.3g} | '
                     f'{i["regularisation"]:g} |')
    for model, title in (('identified', 'with the identified model, each estimator tuned per '
                                        'case'),
                         ('urdf', "with the URDF's model, each at the documented best "
                                  '(contrast)')):
        for metric, what in (('tracking', 'RMS position tracking error, closed loop (deg)'),
                             ('replay', 'RMS velocity estimation error, replay of the held-out '
                                        'bags (rad/s)')):
            # the true-velocity reference beside the identified model's closed loop
            truth = metric == 'tracking' and model == 'identified' and \
                all('true_velocity' in result['data'][c] for c in result['cases'])
            ff = metric == 'tracking' and model == 'identified' and \
                FEEDFORWARD in result.get('loops', ())
            lines += ['', f'### {what}, {title}', '',
                      '| case | ' + ' | '.join(names) + ' | model_kf vs the best other |'
                      + (' model_kf + d^ feed-forward | its verdict |' if ff else '')
                      + (' true velocity |' if truth else ''),
                      '|---|' + '---|' * (len(names) + 1 + 2 * ff + truth)]
            for c in result['cases']:
                e = result['data'][c][model]
                cells = []
                for n in names:
                    vals = e[n]['closed_loop']['pos_err_rms_deg'] if metric == 'tracking' \
                        else e[n]['replay_est_err_rms']
                    cells.append(_cell(vals))
                verdicts = result['data'][c][f'{model}_verdict']
                cells.append(_verdict_text(verdicts[metric], joints))
                if ff:
                    cells.append(_cell(e[FEEDFORWARD]['closed_loop']['pos_err_rms_deg']))
                    cells.append(_verdict_text(verdicts['tracking_feedforward'], joints))
                if truth:
                    cells.append(_cell(result['data'][c]['true_velocity']['pos_err_rms_deg']))
                lines.append(f'| {c} | ' + ' | '.join(cells) + ' |')
    lines += ['', '"ok": model_kf not worse than the best other estimator on that joint (in '
              f'brackets) by more than max({100 * SHARE:g} %, 2 standard errors of the paired '
              'per-seed difference); otherwise by how much it is worse. "true velocity": the '
              "same controller and identified model fed the simulated arm's true velocity "
              '(`--true-velocity`), a reference, not an estimator.'
              + (' "model_kf + d^ feed-forward": the controller also cancels model_kf\'s '
                 'disturbance estimate (`disturbance_feedforward`), its own sweep, judged '
                 'against the same other estimators (which have no d^ to give).'
                 if FEEDFORWARD in result.get('loops', ()) else ''), '',
              '### The observer against filtered_diff (closed-loop tracking, mean over joints)',
              '', '| case | URDF: ratio, seeds better | identified: ratio, seeds better |',
              '|---|---|---|']
    n_seeds = len(result['seeds'])
    gain_names = list(result.get('loops', names))
    for c in result['cases']:
        d = result['data'][c]
        a, b = d['urdf_observer_vs_filtered_diff'], d['identified_observer_vs_filtered_diff']
        lines.append(f'| {c} | {a["ratio"]:.2f}, {a["seeds_better"]}/{n_seeds} | '
                     f'{"**" if b["wins"] else ""}{b["ratio"]:.2f}, {b["seeds_better"]}/'
                     f'{n_seeds}{"**" if b["wins"] else ""} |')
    lines += ['', 'Gains (identified model): closed loop at the least tracking error (mean over '
              "the joints) of the per-case sweep and its per-joint point (each joint's gain "
              'from the point best on that joint, run as one more point); replay at the least '
              'closed-loop estimation error.', '',
              '| case | ' + ' | '.join(gain_names) + ' |', '|---|' + '---|' * len(gain_names)]
    for c in result['cases']:
        e = result['data'][c]['identified']
        cells = []
        for n in gain_names:
            loop = e[n]['closed_loop']
            text = f'{_cell(loop["gains"])}{" (per joint)" if loop.get("per_joint") else ""}'
            if n != FEEDFORWARD:
                text += f'; {_cell(e[n]["replay_gains"])}'
            if loop.get('correlation_time') is not None:
                text += f' (T {loop["correlation_time"]:g}'
                text += ' s)' if n == FEEDFORWARD else \
                    f'; {e[n]["replay_correlation_time"]:g} s)'
            cells.append(text)
        lines.append(f'| {c} | ' + ' | '.join(cells) + ' |')
    summary = summary_counts(result)
    lines += ['', f'model_kf as good as the best other on every joint: tracking in '
              f'{summary["tracking_all"]} of {summary["cases"]} cases'
              + (f' ({summary["tracking_feedforward_all"]} with the d^ feed-forward)'
                 if 'tracking_feedforward_all' in summary else '')
              + f', replay in '
              f'{summary["replay_all"]}; the observer beats filtered_diff on every seed in '
              f'{summary["observer_wins_urdf"]} cases with the URDF, '
              f'{summary["observer_wins_identified"]} identified.']
    t = result.get('run_seconds', {})
    if t:
        lines += ['', f'{t["runs"]} closed-loop runs, {t["mean"]:.2f} s each on average; '
                  f'the whole study {result["total_seconds"]:.0f} s.']
    return '\n'.join(lines) + '\n'


def summary_counts(result: dict) -> dict:
    """Return in how many cases each verdict holds (identified model)."""
    data = result['data']
    out = {}
    if all('tracking_feedforward' in d['identified_verdict'] for d in data.values()) and data:
        out['tracking_feedforward_all'] = sum(
            d['identified_verdict']['tracking_feedforward']['all'] for d in data.values())
    return {**out, 'cases': len(data),
            'tracking_all': sum(d['identified_verdict']['tracking']['all']
                                for d in data.values()),
            'replay_all': sum(d['identified_verdict']['replay']['all'] for d in data.values()),
            'observer_wins_urdf': sum(d['urdf_observer_vs_filtered_diff']['wins']
                                      for d in data.values()),
            'observer_wins_identified': sum(d['identified_observer_vs_filtered_diff']['wins']
                                            for d in data.values())}


def identified_figure(result: dict, out: Path) -> Path:
    """Draw tracking and replay estimation error per case, identified model, mean of joints."""
    plt = pyplot()
    names = result['estimators']
    cases = list(result['cases'])
    fig, axes = plt.subplots(2, 1, figsize=(13, 8), sharex=True)
    loops = list(result.get('loops', names))
    width = 0.8 / len(loops)
    x = np.arange(len(cases))
    for ax, metric, ylabel in ((axes[0], 'tracking', 'RMS tracking error (deg),\nclosed loop'),
                               (axes[1], 'replay', 'RMS estimation error (rad/s),\nreplay')):
        for k, name in enumerate(loops if metric == 'tracking' else names):
            vals, urdf = [], []
            for c in cases:
                for model, into in (('identified', vals), ('urdf', urdf)):
                    if name not in result['data'][c][model]:
                        continue   # the feed-forward: the identified model only
                    e = result['data'][c][model][name]
                    v = e['closed_loop']['pos_err_rms_deg'] if metric == 'tracking' \
                        else e['replay_est_err_rms']
                    into.append(float(np.mean(v)))
            pos = x + (k - (len(loops) - 1) / 2) * width
            label = 'model_kf + d^ feed-forward' if name == FEEDFORWARD else name
            ax.bar(pos, vals, width, label=f'{label} (identified)', color=f'C{k}')
            if urdf:
                ax.plot(pos, urdf, '_', color=f'C{k}', ms=10, mew=2)
        ax.set_yscale('log')
        ax.set_ylabel(ylabel + ', mean of joints')
        ax.grid(True, axis='y', which='both', lw=0.3)
    axes[1].set_xticks(x)
    axes[1].set_xticklabels(cases, rotation=30, ha='right', fontsize=8)
    axes[0].legend(fontsize=8, ncol=len(loops))
    fig.suptitle('Mismatched plants after identification from an excitation bag: bars the '
                 "identified model (tuned per case), dashes the URDF's")
    p = save_figure(fig, Path(out) / 'identified_study.png')
    return p
