"""``tune_estimator``: per-joint gains for every estimator from a bag, the best one written."""

from dataclasses import replace
import json
import math
from pathlib import Path
import sys
from typing import List, Optional, Sequence

import numpy as np
import yaml

from .. import exits
from ..bag.bagfile import BagError
from ..config.params import ConfigError, gains_key, is_shipped_urdf, load_params, node_params
from ..config.paths import default_params
from ..config.tables import default, SHARED
from ..config.writer import doc_sections, write_param_file
from ..core.model import ModelError
from ..estimators import ESTIMATORS
from ..offline import compare, tune
from ..offline.replay import make_pipeline, read_events, ReplaySettings, truth_rms
from ..runtime.pipeline import EFFORT_SOURCES

PROG = 'tune_estimator'
USAGE = ('%(prog)s BAG -o PARAMS.yaml [--estimators NAME...] [--urdf PATH] [--joints J...]\n'
         '       [--model-params MODEL.yaml] [--params YAML] '
         '[--effort-source command|joint_states]\n'
         '       [--joint-states-topic T] [--effort-topic T] [--compare-window S]\n'
         '       [--report FILE.json]')


def build_parser() -> exits.Parser:
    """Return the command-line parser."""
    p = exits.Parser(
        prog=PROG, usage=USAGE,
        description='Choose per-joint gains for each estimator from a recorded bag, without '
                    'ground truth (the decimation cross-validation of replay_bag --compare, '
                    'on a log grid, then refined), rank the estimators, and write a complete '
                    'ROS 2 parameter file with the best one: the --params file with the '
                    "observer's estimator and gains, the bag's measured sample_period and "
                    'model_params replaced. Ground truth in the bag is only reported.')
    p.add_argument('input', metavar='BAG', help='the bag (directory, .db3 or .mcap)')
    p.add_argument('-o', '--output', metavar='PARAMS.yaml', required=True,
                   help='the parameter file to write')
    p.add_argument('--estimators', metavar='NAME', nargs='+', choices=list(tune.GRID),
                   help='the estimators to tune (default: every one the bag allows: the '
                        'model-free ones always, the model-based ones when it has efforts)')
    p.add_argument('--params', metavar='YAML',
                   help="the parameter file to start from (default: the package's)")
    p.add_argument('--urdf', metavar='PATH', help="arm URDF (default: the parameter file's)")
    p.add_argument('--joints', metavar='J', nargs='+', help='the estimated joints')
    p.add_argument('--model-params', metavar='MODEL.yaml',
                   help='an identified model (identify_model) for the model-based estimators')
    p.add_argument('--effort-source', choices=EFFORT_SOURCES,
                   help="the effort the model uses (default: the parameter file's)")
    p.add_argument('--joint-states-topic', metavar='T', default='/joint_states',
                   help='measured joint states (default: %(default)s)')
    p.add_argument('--effort-topic', metavar='T', default='/effort_controller/commands',
                   help='effort commands (default: %(default)s)')
    p.add_argument('--compare-window', metavar='S', type=float, default=compare.WINDOW,
                   help="s, half-width of the hidden samples' fit (default: %(default)s)")
    p.add_argument('--report', metavar='FILE.json',
                   help="write every estimator's tuned gains and criteria as JSON")
    return p


def measured_period(events: Sequence[tuple]) -> float:
    """Return the median interval between the bag's joint-state stamps (s)."""
    stamps = np.array([e[1] for e in events if e[0] == 'js'])
    steps = np.diff(stamps)
    steps = steps[steps > 0.0]
    if steps.size == 0:
        raise exits.BadInput('the bag has fewer than two distinct joint-state stamps')
    return float(np.median(steps))


def write_params(path: Path, start: Optional[str], result: dict, joints: List[str],
                 period: float, model_params: Optional[str], urdf: Optional[str] = None,
                 shipped: bool = True) -> None:
    """
    Write the start file with the winner's estimator, gains and the bag's sample period.

    With ``urdf`` (another arm than the start file's) its absolute path and ``joints`` are
    written, and the start file's per-joint lists of another length and the PUMA's rotor
    inertia are left out (:func:`~manip_observer.config.writer.doc_sections`): the nodes'
    defaults for this arm apply.
    """
    source = Path(start) if start else default_params()
    doc = yaml.safe_load(source.read_text()) or {}
    best = result['best']
    chosen = result['estimators'][best]
    shared = doc.setdefault('/**', {}).setdefault('ros__parameters', {})
    shared['sample_period'] = float(period)
    if urdf:
        shared['urdf_path'] = str(Path(urdf).resolve())
        shared['joints'] = list(joints)
    if model_params is not None:
        shared['model_params'] = str(model_params)
    observer = doc.setdefault('observer', {}).setdefault('ros__parameters', {})
    observer['estimator'] = best
    observer[gains_key(best)] = [float(g) for g in chosen['gains']]
    lines = [f'tune_estimator {source.name} on a bag: estimator {best}, sample_period '
             f'{period:.6g} s (measured)',
             'cv_err_rms (rad/s, decimation cross-validation) per joint at its gain:']
    for name, g, cv in zip(joints, chosen['gains'], chosen['cv_err_rms']):
        lines.append(f'  {name}: gain {g:.4g}, cv_err_rms {cv:.4g}')
    lines.append('ranking by mean cv_err_rms: ' + ', '.join(
        f'{n} {result["estimators"][n]["score"]:.4g}' for n in result['ranking']))
    write_param_file(path, lines, doc_sections(doc, len(joints), shipped))


def format_result(result: dict, joints: List[str], truth: Optional[dict]) -> str:
    """Return the ranking table, each estimator's gains and criterion per joint."""
    lines = [f'  {"rank":>4} {"estimator":<14} {"mean":>9}  per joint: gain / cv_err_rms'
             + (' / est_err_rms (truth, reported only)' if truth else '')]
    for place, name in enumerate(result['ranking'], 1):
        r = result['estimators'][name]
        cells = []
        for j, name_j in enumerate(joints):
            end = ' (grid end)' if r['at_end'][j] else ''
            cell = f'{name_j} {r["gains"][j]:.4g}{end} / {r["cv_err_rms"][j]:.4f}'
            if truth and truth.get(name) is not None:
                cell += f' / {truth[name][j]:.4f}'
            cells.append(cell)
        lines.append(f'  {place:>4} {name:<14} {r["score"]:9.4f}  ' + '; '.join(cells))
    for name, r in result['estimators'].items():
        if r['score'] is None:
            lines.append(f'  {"-":>4} {name:<14} every gain of the grid refused')
    return '\n'.join(lines) + '\n'


def weak_inertial_joints(model_params: Optional[str], joints: Sequence[str]) -> List[tuple]:
    """
    Return (joint, share) of the joints whose inertial share in the model file is under 0.5.

    The share (``inertial_share``, identify_model) is the part of the held-out effort beyond
    gravity and friction that H q'' + C q' explains; a file without it gives none.
    """
    if not model_params:
        return []
    try:
        doc = yaml.safe_load(Path(model_params).read_text())
    except (OSError, yaml.YAMLError):
        return []    # make_pipeline has read it: reported there
    shares = doc.get('inertial_share') if isinstance(doc, dict) else None
    names = doc.get('joints') if isinstance(doc, dict) else None
    if not isinstance(shares, list) or not isinstance(names, list) \
            or len(shares) != len(names):
        return []
    weak = []
    for name, share in zip(names, shares):
        if name in joints and isinstance(share, (int, float)) and share < 0.5:
            weak.append((name, float(share)))
    return weak


def _main(argv: Optional[Sequence[str]]) -> int:
    args = build_parser().parse_args(argv)
    if not args.compare_window > 0.0:
        raise exits.BadInput(f'--compare-window: must be > 0 s, got {args.compare_window}')
    output = Path(args.output)
    if output.exists() and output.is_dir():
        raise exits.BadInput(f'-o {output}: is a folder')
    observer = node_params(load_params(args.params), 'observer')
    sigma = math.radians(float(observer.get('position_noise_stddev_deg',
                                            default(SHARED, 'position_noise_stddev_deg'))))
    settings = ReplaySettings.from_options(args)
    events, truth, has_effort = read_events(settings)
    period = measured_period(events)
    observer['sample_period'] = period
    if args.estimators:
        names = list(dict.fromkeys(args.estimators))
    else:
        names = [n for n in tune.GRID if has_effort or not ESTIMATORS[n].needs_effort]

    def maker(name: str):
        def make(gains):
            return make_pipeline(replace(settings, estimator=name, gains=gains), observer)
        return make

    makers = {}
    joints: List[str] = []
    for name in names:
        probe = maker(name)(None)
        joints = probe.model.joint_names
        if probe.estimator.needs_effort and not has_effort:
            raise exits.BadInput(f'{args.input}: no {args.effort_topic} topic; the {name} '
                                 'estimator needs effort commands')
        makers[name] = maker(name)
    model_based = [n for n in names if ESTIMATORS[n].needs_effort]
    for joint, share in weak_inertial_joints(args.model_params, joints):
        if model_based:
            sys.stderr.write(f'{PROG}: warning: {joint}: in the model file the inertial terms '
                             f'explain {100.0 * share:.0f} % of its held-out effort beyond '
                             'gravity and friction; the model-based estimators '
                             f'({", ".join(model_based)}) rest on accelerations it does '
                             'not predict there\n')
    result = tune.tune(events, makers, joints, sigma, args.compare_window, period)
    if result['best'] is None:
        raise exits.BadInput('every estimator refused every gain of its grid')
    reported = None
    if truth:
        reported = {}
        for name in result['ranking']:
            pipe = makers[name](result['estimators'][name]['gains'])
            reported[name] = truth_rms(events, pipe, truth)
    sys.stdout.write(f'{args.input}: sample_period {period:.6g} s, sigma '
                     f'{math.degrees(sigma):.4g} deg; estimators ranked by mean cv_err_rms '
                     '(rad/s)\n')
    sys.stdout.write(format_result(result, joints, reported))
    write_params(output, args.params, result, joints, period, args.model_params, args.urdf,
                 shipped=is_shipped_urdf(probe.model.source))
    if args.report:
        report = {'input': str(args.input), 'joints': list(joints), 'sample_period': period,
                  'sigma': sigma, 'ranking': result['ranking'], 'best': result['best'],
                  'estimators': result['estimators'], 'est_err_rms_truth': reported}
        try:
            Path(args.report).write_text(json.dumps(report, indent=2) + '\n')
        except OSError as exc:
            raise exits.BadInput(f'{args.report}: cannot write ({exc.strerror})') from None
    sys.stdout.write(f'wrote {output}: estimator {result["best"]}\n')
    return exits.EXIT_OK


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Entry point of ``tune_estimator``; returns the exit code (0, 1 or 2)."""
    return exits.run(PROG, _main, argv, bad_input=(BagError, ConfigError, ModelError))


if __name__ == '__main__':
    sys.exit(main())
