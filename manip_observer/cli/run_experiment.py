"""``run_experiment``: the offline closed loop of the paper and its studies."""

import contextlib
import json
from pathlib import Path
import sys
import time
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from .. import exits
from ..config.params import ConfigError, load_arm
from ..core.model import ModelError
from ..core.plant import Plant
from ..core.trajectory import TRAJECTORIES
from ..offline.closed_loop import ESTIMATOR_NAMES, Setup
from ..offline.mismatch import CASES, DEFAULT_CASES
from ..offline.pool import Cluster, STORE_NAME, TaskStore
from ..offline.report import summary_markdown, write_results
from ..offline.runs import cached_plant, default_jobs, run_experiment
from ..studies import arms, identified
from ..studies.report import mismatch_text, write_study
from ..studies.sweeps import (check_estimators, documented_best, mismatch_study, noise_markdown,
                              noise_study, STUDY_SEEDS, sweep, sweep_markdown, SWEEPS)


def _best_gains(path: Path) -> Dict[str, Optional[float]]:
    try:
        data = json.loads(path.read_text())
        return {name: (d['best'] or {}).get('gain') for name, d in data['estimators'].items()}
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        raise exits.BadInput(f'--best-from {path}: not a readable sweep metrics.json') from None


def _on_arm(args, setup: Setup, urdf_arm, estimators: Sequence[str]):
    """
    Return the setup, the cases and the rule of a mismatch or identified study.

    With ``--urdf``: the any-arm rule's K_p, K_d and task, its values, and by default the dry
    cases (the water case's buoyancy is the PUMA's); without: ``setup``, ``--cases``, None.
    """
    if args.urdf is None:
        return setup, args.cases, None
    cases = args.cases or [c for c in DEFAULT_CASES if c != 'water']
    setup, rule = arms.arm_base_setup(setup, urdf_arm, estimators,
                                      args.bandwidth or arms.PUMA_LOOP_BANDWIDTH)
    return setup, cases, rule


def _plant_line(setup: Setup, urdf_arm, cases: Sequence[str] = ()) -> str:
    """
    Return the simulated arm's RK4 step for the start-up line.

    :raises StiffPlantError: when the arm needs more sub-steps per physics period than the
        plant takes (one line naming the joint)
    """
    arm = urdf_arm if urdf_arm is not None else load_arm(setup.urdf_path, setup.joints,
                                                         setup.rotor_inertia)
    plant = Plant(arm, np.clip(np.zeros(arm.nv), arm.lower_limit, arm.upper_limit),
                  physics_rate=setup.physics_rate, hydro=setup.hydro(),
                  stability_rule=setup.stability_rule)
    most = setup.steps_per_advance()
    longest = f' per advance of up to {most} periods' if most > 1 else ''
    line = (f'plant {Path(arm.source).name}: physics {setup.physics_rate:g} Hz, '
            f'{plant.describe_step(most)}{longest}')
    steps = []
    for case in (c for c in cases if c in CASES):   # an unknown one: the study's own error
        # a study's cases (friction, water) step by the same rule on their own stiffness
        mp = cached_plant(setup, case)
        p = Plant(mp.arm, np.clip(np.zeros(arm.nv), arm.lower_limit, arm.upper_limit),
                  physics_rate=setup.physics_rate, hydro=mp.hydro, extra_torque=mp.extra_torque,
                  stability_rule=setup.stability_rule)
        steps.append(f'{case} x{p.substeps(most)} (h = {p.stiffness.rate:.4g} 1/s on '
                     f'{p.stiffness.joint})')
    return line + ('; the cases: RK4 sub-steps per advance ' + ', '.join(steps) if steps else '')


def _diverged(result: dict, setup: Setup) -> str:
    """Return one line on the diverged runs of a comparison, '' when none diverged."""
    per = {k: v for k, v in result.items() if isinstance(v, dict) and 'diverged_runs' in v}
    count = sum(m['diverged_runs'] for m in per.values())
    if not count:
        return ''
    total = sum(len(m['per_seed']) for m in per.values())
    joints: Dict[str, int] = {}
    for m in per.values():
        for j, c in m.get('diverged_joints', {}).items():
            joints[j] = joints.get(j, 0) + c
    where = ', '.join(f'{j} in {c}' for j, c in sorted(joints.items(), key=lambda x: -x[1]))
    arm = Path(setup.urdf_path).name if setup.urdf_path else 'the shipped PUMA'
    return (f'{arm}: {count} of {total} runs diverged (fastest joint when stopped: {where}); '
            'their figures are not results')


def _study(args, setup: Setup, urdf_arm, out: Path, cluster: Optional[Cluster],
           store: TaskStore) -> Tuple[List[Path], str, str]:
    """
    Run the study ``args`` names; return the files, the summary and a divergence line.

    The line tells of the comparison's diverged runs ('' when none).

    :param args: the parsed command line
    :param setup: the experiment
    :param urdf_arm: with ``--urdf``, its model
    :param out: the output folder
    :param cluster: None, or the Dask cluster every stage runs on
    :param store: the study's finished tasks
    """
    diverged = ''
    if args.study == 'identified':
        setup, cases, rule = _on_arm(args, setup, urdf_arm, identified.ESTIMATORS)
        best = None if rule is None else rule['estimator_gains']
        res = identified.identified_study(setup, cases, out, args.seed,
                                          args.seeds or identified.SEEDS, args.jobs,
                                          args.quiet, ident_excitation=args.ident_excitation,
                                          best=best,
                                          feedforward=setup.disturbance_feedforward,
                                          cluster=cluster, store=store)
        if rule is not None:
            res['rule'] = rule   # the summary's first line, and metrics.json
        paths = write_study(res, out, not args.no_figures)
        text = identified.identified_markdown(res)
    elif args.study == 'mismatch':
        names = check_estimators(args.estimators or list(SWEEPS))
        setup, cases, rule = _on_arm(args, setup, urdf_arm, names)
        # another arm: the PUMA's sweep gains scaled to its bandwidth by the rule
        best = {} if args.yaml_gains else (
            documented_best() if rule is None else dict(rule['estimator_gains']))
        if args.best_from:
            best.update({n: g for n, g in _best_gains(Path(args.best_from)).items()
                         if g is not None})
        res = mismatch_study(setup, names, best, cases, args.seed,
                             args.seeds or STUDY_SEEDS, args.jobs, args.quiet, cluster, store)
        if rule is not None:
            res['rule'] = rule   # the summary's first line, and metrics.json
        paths = write_study(res, out, not args.no_figures)
        text = mismatch_text(res)
    elif args.urdf is not None:
        names = check_estimators(args.estimators or list(SWEEPS))
        result = arms.compare(setup, names, args.seed, args.seeds or STUDY_SEEDS,
                              args.bandwidth or arms.PUMA_LOOP_BANDWIDTH, args.jobs, args.quiet,
                              cluster, store)
        paths = write_results(result, out, with_figures=not args.no_figures)
        text = arms.rule_markdown(result) + '\n' + summary_markdown(result)
        paths[1].write_text(text)
        diverged = _diverged(result, setup)
    elif args.study == 'paper':
        names = check_estimators(args.estimators or ESTIMATOR_NAMES)
        result = run_experiment(setup, args.seed, args.seeds, quiet=args.quiet,
                                estimators=names, jobs=args.jobs, cluster=cluster,
                                store=store)
        paths = write_results(result, out, with_figures=not args.no_figures)
        text = summary_markdown(result)
        diverged = _diverged(result, setup)
    else:
        names = check_estimators(args.estimators or list(SWEEPS))
        seeds = args.seeds or STUDY_SEEDS
        paths, text = [], ''
        best: Dict[str, Optional[float]] = {}
        if args.best_from:
            best = _best_gains(Path(args.best_from))
        if args.study in ('sweep', 'all'):
            res = sweep(setup, names, args.seed, seeds, args.points, args.jobs, args.quiet,
                        cluster, store)
            where = out / 'sweep' if args.study == 'all' else out
            paths += write_study(res, where, not args.no_figures)
            text += sweep_markdown(res)
            best = {n: (d['best'] or {}).get('gain') for n, d in res['estimators'].items()}
        if args.study in ('noise', 'all'):
            res = noise_study(setup, names, best, args.seed, seeds, args.jobs, args.quiet,
                              cluster, store)
            where = out / 'noise' if args.study == 'all' else out
            paths += write_study(res, where, not args.no_figures)
            text += noise_markdown(res)
    return paths, text, diverged


def build_parser() -> exits.Parser:
    """Return ``run_experiment``'s argument parser (docs/tools.md shows its help)."""
    parser = exits.Parser(
        prog='run_experiment',
        description='Offline closed loop of the paper (section V), every estimator on the same '
                    "noise. --study paper (default): the paper's comparison, DIR/metrics.json, "
                    "DIR/summary.md and PNG figures. --study sweep: each estimator's gain swept "
                    'over a decade or more, Pareto figures. --study noise: each estimator at its '
                    'best gain under Student-t, spike, 12-bit and coloured noise. --study all: '
                    "sweep into DIR/sweep, then noise at the sweep's best into DIR/noise. --study "
                    'mismatch: each estimator at its best gain on plants that differ from the '
                    'model (link masses, payload, friction, Coulomb friction, rotor inertia, '
                    'water). --study identified: each of those plants identified from its own '
                    'excitation bag, then every estimator with the identified model, tuned per '
                    'case, in closed loop and on replayed held-out bags. --urdf: the comparison '
                    'on another arm, gains by a stated rule.')
    parser.add_argument('--out', required=True, metavar='DIR', help='output folder')
    parser.add_argument('--study',
                        choices=('paper', 'sweep', 'noise', 'all', 'mismatch', 'identified'),
                        default='paper',
                        help='what to run (default: paper)')
    parser.add_argument('--seed', type=int, default=0, help='first noise seed (default 0)')
    parser.add_argument('--seeds', type=int, default=None,
                        help="number of seeds (default: the YAML's, 10, for paper; "
                             f'{STUDY_SEEDS} for the studies)')
    parser.add_argument('--params', default=None, metavar='YAML', action='append',
                        help="parameter file (default: config/paper.yaml, the paper's gains; "
                             'config/manip_observer.yaml has the live ones); repeated, the '
                             'files apply in order (an overlay after its base)')
    parser.add_argument('--estimators', nargs='+', metavar='NAME', default=None,
                        help='estimators to run (default: observer filtered_diff for paper, '
                             f'all of {" ".join(SWEEPS)} for the studies)')
    parser.add_argument('--points', type=int, default=10,
                        help='sweep: gains per estimator (default 10)')
    parser.add_argument('--best-from', metavar='METRICS.json', default=None,
                        help="noise: take each estimator's gain from a sweep's metrics.json "
                             "(default: the parameter file's gains)")
    parser.add_argument('--allow-unsafe-gains', action='store_true',
                        help='run gains the stability check refuses (studies of unstable '
                             'settings; recorded in metrics.json; the nodes refuse them)')
    parser.add_argument('--plant-mass-scale', type=float, default=None, metavar='F',
                        help="the simulated arm's last link is F times heavier than the model "
                             'the estimators and the controller use (a model error; default 1)')
    parser.add_argument('--true-velocity', action='store_true',
                        help="a reference: the controller gets the simulated arm's true "
                             'velocity instead of the estimate (the estimator still runs and '
                             'is scored)')
    parser.add_argument('--hold-compensation', action='store_true',
                        help="eq. (6) at the middle of each command's hold: the measurement "
                             'extrapolated by the velocity fed to the controller, q_d half a '
                             "control period ahead (controller_node's hold_compensation; "
                             "default the paper's eq. 6, or the --params file's value)")
    parser.add_argument('--disturbance-feedforward', action='store_true',
                        help="eq. (6) minus model_kf's model error torque d^ (controller_node's "
                             'disturbance_feedforward; other estimators: eq. 6 alone). The '
                             'identified study runs model_kf both with and without it')
    parser.add_argument('--cases', nargs='+', metavar='CASE', default=None,
                        help='mismatch, identified: the plants to run (default: '
                             f'{" ".join(DEFAULT_CASES)}; also: '
                             f'{" ".join(c for c in CASES if c not in DEFAULT_CASES)}, on '
                             'the arm its friction was published for)')
    parser.add_argument('--yaml-gains', action='store_true',
                        help="mismatch: each estimator at the parameter file's gains (e.g. the "
                             "paper's K = a = 20, 30) instead of the sweep's best")
    parser.add_argument('--ident-excitation', choices=('task', 'start'), default='task',
                        help="identified: the identification run's excitation centred on the "
                             "task's range (default) or the parameter file's around the start")
    parser.add_argument('--urdf', metavar='PATH', default=None,
                        help='paper, identified and mismatch studies on this arm instead of '
                             'the PUMA: K_p, K_d, estimator gains, start, goal and move by the '
                             'rule of manip_observer.studies.arms')
    parser.add_argument('--joints', nargs='+', metavar='J', default=None,
                        help='with --urdf: the estimated joints (default every movable joint; '
                             'the others are locked at neutral)')
    parser.add_argument('--bandwidth', type=float, default=None, metavar='W',
                        help='with --urdf: the loop bandwidth omega of the rule, rad/s '
                             f"(default {arms.PUMA_LOOP_BANDWIDTH:.3g}, the PUMA loop's)")
    parser.add_argument('--duration', type=float, default=None, metavar='S',
                        help="length of each run, s (default: the YAML's, 11)")
    parser.add_argument('--trajectory', choices=TRAJECTORIES, default=None,
                        help="the desired trajectory (default: the parameter file's, quintic); "
                             'excitation: the Fourier series for identification')
    parser.add_argument('--model-params', metavar='MODEL.yaml', default=None,
                        help='an identified model (identify_model) for the estimators and the '
                             "controller; the simulated arm stays the URDF's (default: the "
                             "parameter file's model_params, '' = the URDF's values)")
    parser.add_argument('--jobs', type=int, default=default_jobs(),
                        help='parallel processes (default: 2, or 1 on a one-core machine)')
    parser.add_argument('--cluster', metavar='ADDRESS|local', default=None,
                        help='run every stage on a Dask cluster: the scheduler at ADDRESS '
                             '(tcp://HOST:8786; workers with --nthreads 1 that read the paths '
                             'given here), or local: a LocalCluster of --jobs workers (needs '
                             "dask.distributed, the 'cluster' extra)")
    parser.add_argument('--resume', action='store_true',
                        help=f'take the runs a killed study finished from DIR/{STORE_NAME} '
                             '(written as each task finishes) instead of running them again')
    parser.add_argument('--no-figures', action='store_true', help='skip the PNG figures')
    parser.add_argument('--quiet', action='store_true', help='no progress output')
    return parser


def _main(argv: Optional[Sequence[str]]) -> int:
    args = build_parser().parse_args(argv)
    setup = Setup.from_params(args.params)
    setup.allow_unsafe_gains = bool(args.allow_unsafe_gains)
    setup.true_velocity = bool(args.true_velocity)
    if args.hold_compensation:
        setup.hold_compensation = True
    if args.disturbance_feedforward:
        setup.disturbance_feedforward = True
    if args.model_params is not None:
        setup.model_params = args.model_params
    if setup.model_params:
        load_arm(setup.urdf_path, setup.joints, setup.rotor_inertia, setup.model_params)
    if args.plant_mass_scale is not None:
        if not args.plant_mass_scale > 0.0:
            raise exits.BadInput(f'--plant-mass-scale: must be > 0, got {args.plant_mass_scale}')
        setup.plant_mass_scale = float(args.plant_mass_scale)
    if args.trajectory is not None:
        setup.trajectory = args.trajectory
    if args.seeds is not None and args.seeds < 1:
        raise exits.BadInput(f'--seeds: must be >= 1, got {args.seeds}')
    if args.jobs < 1 or args.points < 2:
        raise exits.BadInput(f'--jobs must be >= 1 and --points >= 2, got {args.jobs}, '
                             f'{args.points}')
    if args.duration is not None:
        if not args.duration > 0.0:
            raise exits.BadInput(f'--duration: must be > 0 s, got {args.duration}')
        setup.duration = float(args.duration)
    if (args.joints or args.bandwidth is not None) and not args.urdf:
        raise exits.BadInput('--joints and --bandwidth: only with --urdf')
    if args.urdf is not None and args.study not in ('paper', 'identified', 'mismatch'):
        raise exits.BadInput(f'--urdf: only with --study paper, identified or mismatch, got '
                             f'--study {args.study}')
    if args.bandwidth is not None and not args.bandwidth > 0.0:
        raise exits.BadInput(f'--bandwidth: must be > 0 rad/s, got {args.bandwidth}')
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise exits.BadInput(f'--out {out}: exists and is not a folder')
    if args.study == 'identified' and args.model_params:
        raise exits.BadInput('--model-params: not with --study identified (it identifies its own '
                             'models)')
    if args.estimators:
        check_estimators(args.estimators)   # before a cluster starts
    t0 = time.monotonic()
    urdf_arm = None
    if args.urdf is not None:
        if not args.urdf:
            raise exits.BadInput('--urdf: empty path')
        setup.urdf_path = args.urdf
        setup.joints = list(args.joints) if args.joints else None
        setup.rotor_inertia = None
        # a bad URDF or joint list: one line, exit 2
        urdf_arm = load_arm(setup.urdf_path, setup.joints)
    if args.study in ('identified', 'mismatch') and args.urdf is not None and args.cases \
            and 'water' in args.cases:
        raise exits.BadInput('--cases water: not with --urdf (config/underwater.yaml '
                             "holds the PUMA links' buoyancy and drag)")
    if args.cluster is not None and not args.cluster:
        raise exits.BadInput('--cluster: empty address (tcp://HOST:PORT, or local)')
    # a plant too stiff to step: one line, exit 2
    study_cases: Sequence[str] = ()
    if args.study in ('mismatch', 'identified'):
        study_cases = args.cases or [c for c in DEFAULT_CASES
                                     if args.urdf is None or c != 'water']
    line = _plant_line(setup, urdf_arm, study_cases)
    if not args.quiet:
        sys.stdout.write(line + '\n')
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise exits.BadInput(f'--out {out}: cannot create ({exc.strerror})') from None
    with contextlib.ExitStack() as stack:
        store = stack.enter_context(TaskStore(out, args.resume))
        cluster = None
        if args.cluster is not None:
            cluster = stack.enter_context(Cluster(args.cluster, args.jobs, prog='run_experiment'))
            # the workers read the model files and write the identified study's bags and
            # models under --out, each at the path this process names
            cluster.check_paths(read=[setup.urdf_path, setup.model_params],
                                write=[out] if args.study == 'identified' else [])
        paths, text, diverged = _study(args, setup, urdf_arm, out, cluster, store)
    if diverged:
        sys.stderr.write(f'run_experiment: {diverged}; see {paths[0]}\n')
        return exits.EXIT_FAILURE
    if not args.quiet:
        sys.stdout.write(text)
        sys.stdout.write(f'\nwrote {", ".join(str(p) for p in paths)} '
                         f'in {time.monotonic() - t0:.1f} s\n')
    return 0


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Console entry point of ``run_experiment``."""
    return exits.run('run_experiment', _main, argv, bad_input=(ConfigError, ModelError))


if __name__ == '__main__':
    sys.exit(main())
