"""
``identify_model``: identify the arm's model from a recorded bag and write MODEL.yaml.

Reads the bag's joint states (positions at their ``header.stamp``) and the effort (the command
topic, held from each command's log time and averaged over each sample's interval, or the
``effort`` field of the joint states), runs :func:`manip_observer.ident.identification.identify`
and writes the identified model (:mod:`manip_observer.core.model_file`), optionally as a URDF too.
"""

from pathlib import Path
import sys
from typing import Optional, Sequence


from .. import exits
from ..bag.bagfile import BagError
from ..config.params import ConfigError, load_arm, load_params, node_params
from ..config.paths import default_urdf
from ..core.model import ModelError
from ..core.model_file import model_document, write_model_file, write_urdf
from ..ident.dataset import EFFORT_SOURCES, read_recording
from ..ident.friction import FRICTION_MODELS
from ..ident.identification import (DEFAULT_COULOMB_VELOCITY, DEFAULT_CUTOFF, IdentificationError,
                                    identify, INERTIAL_SHARE_WARNING, MIN_ACCELERATION_RMS,
                                    POOR_EXCITATION, REGULARISATION_CANDIDATES)

PROG = 'identify_model'


#: the condition number with the offsets over the one without above which identify_model says
#: that the offsets are nearly collinear with the gravity moments (on the identified study's
#: bags 77 against 6, on the workflow's live bag 310 against 5)
OFFSET_HINT = 10.0
USAGE = ('%(prog)s BAG -o MODEL.yaml [--urdf PATH] [--joints J...] [--holdout FRACTION]\n'
         '       [--effort-source command|joint_states] [--params YAML] [--urdf-out FILE]\n'
         '       [--cutoff HZ] [--coulomb-velocity V] [--net-weight] [--no-offset]\n'
         '       [--friction-models MODEL...]\n'
         '       [--regularisation W]')


def build_parser() -> exits.Parser:
    """Return the command-line parser."""
    p = exits.Parser(
        prog=PROG, usage=USAGE,
        description='Identify link inertials, rotor inertia, friction (viscous, smooth '
                    'Coulomb, offset) and optionally a per-link net weight from a bag with '
                    'joint_states and effort; write MODEL.yaml for --model-params / '
                    'model_params. Prints the held-out torque residual RMS per joint before '
                    "(URDF) and after, the base parameters and the excitation's condition "
                    'number.')
    p.add_argument('bag', metavar='BAG', help='the recorded bag (directory, .db3 or .mcap)')
    p.add_argument('-o', '--output', metavar='MODEL.yaml', required=True,
                   help='the model file to write')
    p.add_argument('--urdf', metavar='PATH',
                   help="arm URDF, the prior (default: the parameter file's urdf_path, the "
                        'shipped PUMA)')
    p.add_argument('--joints', metavar='J', nargs='+',
                   help='identified joints (default: every movable joint of the URDF)')
    p.add_argument('--rotor-inertia', metavar='I', nargs='+', type=float,
                   help='kg m^2, the prior rotor inertia (default: PUMA values on the shipped '
                        'URDF, 0 otherwise)')
    p.add_argument('--model-params', metavar='MODEL.yaml',
                   help='start from an identified model instead of the URDF (a second pass)')
    p.add_argument('--holdout', metavar='FRACTION', type=float, default=0.3,
                   help='the last part of the time kept out of the fit and used to report the '
                        'residual (default: %(default)s)')
    p.add_argument('--effort-source', choices=EFFORT_SOURCES,
                   help="where the effort comes from: the command topic or joint_states' "
                        "effort field (default: the parameter file's effort_source, command)")
    p.add_argument('--params', metavar='YAML',
                   help="ROS 2 parameter file (default: the package's manip_observer.yaml)")
    p.add_argument('--joint-states-topic', metavar='T', default='/joint_states',
                   help='measured joint states (default: %(default)s)')
    p.add_argument('--effort-topic', metavar='T', default='/effort_controller/commands',
                   help='effort commands, Float64MultiArray in joint order '
                        '(default: %(default)s)')
    p.add_argument('--cutoff', metavar='HZ', type=float, default=DEFAULT_CUTOFF,
                   help='cut-off of the zero-phase Butterworth smoothing of positions and '
                        'effort (default: %(default)s Hz)')
    p.add_argument('--coulomb-velocity', metavar='V', type=float,
                   default=DEFAULT_COULOMB_VELOCITY,
                   help='rad/s, v_s of the smooth Coulomb friction tanh(v/v_s) of the '
                        "rigid-body fit (default: %(default)s); the friction models' fits "
                        'then fit their own per joint')
    p.add_argument('--friction-models', metavar='MODEL', nargs='*',
                   choices=list(FRICTION_MODELS), default=list(FRICTION_MODELS),
                   help='per joint, the friction model chosen by held-out residual after the '
                        'rigid-body fit, among these (default: all: '
                        f'{" ".join(FRICTION_MODELS)}); none given: the fit\'s viscous + '
                        'Coulomb at --coulomb-velocity')
    p.add_argument('--net-weight', action='store_true',
                   help='also fit a per-link net weight (an arm in water: buoyancy)')
    p.add_argument('--no-offset', action='store_true',
                   help="hold each joint's constant effort offset at the prior's (0 from a "
                        'URDF) instead of fitting it: for an effort that the arm applies '
                        'exactly (a simulated arm); over a narrow motion an offset trades '
                        'against the gravity moments')
    p.add_argument('--regularisation', metavar='W', type=float,
                   help='weight of the pull toward the prior (default: chosen by validation '
                        'on the fitted part from '
                        f'{", ".join(f"{w:g}" for w in REGULARISATION_CANDIDATES)})')
    p.add_argument('--urdf-out', metavar='FILE',
                   help='also write a URDF with the identified inertials and damping')
    return p


def _fmt(values) -> str:
    return '[' + ', '.join(f'{v:.4g}' for v in values) + ']'


def _judged(values) -> list:
    return [None if v is None else float(v) for v in values]


def _figure(value) -> str:
    return '-' if value is None else f'{value:.3f}'


def _prior(args, params: dict) -> tuple:
    urdf = args.urdf if args.urdf is not None else str(params.get('urdf_path') or '')
    joints = args.joints or params.get('joints') or None
    rotor = args.rotor_inertia if args.rotor_inertia is not None else \
        params.get('rotor_inertia')
    arm = load_arm(urdf, joints, rotor, args.model_params or '')
    return arm, urdf or str(default_urdf())


def _main(argv: Optional[Sequence[str]]) -> int:
    args = build_parser().parse_args(argv)
    params = node_params(load_params(args.params), 'observer')
    source = args.effort_source or str(params.get('effort_source') or 'command')
    if source not in EFFORT_SOURCES:
        raise exits.BadInput(f'effort_source: {source!r} is not one of '
                             f'{", ".join(EFFORT_SOURCES)}')
    prior, urdf_path = _prior(args, params)
    out = Path(args.output)
    t, q, tau = read_recording(args.bag, prior.joint_names, source, args.joint_states_topic,
                               args.effort_topic)
    try:
        res = identify(prior, t, q, tau, holdout=args.holdout, cutoff=args.cutoff,
                       coulomb_velocity=args.coulomb_velocity, net_weight=args.net_weight,
                       regularisation=args.regularisation, offset=not args.no_offset,
                       friction_models=args.friction_models)
    except IdentificationError as exc:
        raise exits.BadInput(f'{args.bag}: {exc}') from None
    sm = res.smoothed
    # a second pass (--model-params) starts from, and compares with, the given model
    before = 'residual prior' if args.model_params else 'residual URDF'
    report = {
        'prior': str(args.model_params or urdf_path),
        'source_bag': str(args.bag),
        'urdf': urdf_path,
        'effort_source': source,
        'filter': {'method': 'zero-phase Butterworth (scipy.signal.filtfilt) of positions and '
                             'effort; velocity and acceleration by central differences',
                   'order': 4, 'cutoff_hz': float(args.cutoff),
                   'sample_rate_hz': float(sm.rate)},
        'holdout': float(args.holdout),
        'samples': {'fit': int(res.train_samples), 'holdout': int(res.holdout_samples)},
        'condition_number': float(res.condition_number),
        'condition_number_without_offset': float(res.condition_number_without_offset),
        'regularisation': float(res.regularisation),
        'validation_scores': {f'{k:g}': float(v) for k, v in res.validation.items()},
        'poor_excitation': bool(res.poor_excitation),
        'poor_excitation_threshold': POOR_EXCITATION,
        'torque_residual_rms_urdf': [float(x) for x in res.residual_rms_prior],
        'r_squared': _judged(res.fitness.r_squared),
        'inertial_share': _judged(res.fitness.inertial_share),
        'acceleration_rms_heldout': [float(x) for x in res.fitness.acceleration_rms],
        'min_acceleration_rms': MIN_ACCELERATION_RMS,
        'friction_models': {f.joint: {'chosen': f.chosen, 'slope_at_rest': f.slope_at_rest,
                                      'heldout_rms': f.heldout_rms}
                            for f in res.friction_fits},
        'base_parameters': {'names': list(res.base.names),
                            'identified': [float(x) for x in res.base_values],
                            'urdf': [float(x) for x in res.base_prior]},
    }
    write_model_file(out, model_document(res.arm, report))
    lines = [
        f'{args.bag}: {t.size} samples at {sm.rate:.4g} Hz, effort from {source}; fit on '
        f'{res.train_samples}, held out {res.holdout_samples} (last {args.holdout:g})',
        f'  smoothing: zero-phase Butterworth, order 4, cut-off {args.cutoff:g} Hz',
        f'  condition number (base regressor, unit columns): {res.condition_number:.4g}'
        + (f' ({res.condition_number_without_offset:.3g} without the offsets: on this motion '
           'they trade against the gravity moments; --no-offset if the effort has no bias)'
           if res.condition_number > OFFSET_HINT * res.condition_number_without_offset
           else ''),
        f'  regularisation {res.regularisation:g}'
        + (' (chosen by validation: ' + ', '.join(f'{k:g} {v:.3g}' for k, v in
                                                  res.validation.items()) + ')'
           if res.validation else ''),
        f'  {"joint":12s} {before:>14s} {"identified":>11s} {"R2":>7s} {"inertial":>8s}'
        '  (N m RMS, held out; R2 of the effort and the share of it beyond g and f that '
        'H a + C v explains; '
        f'not judged (-) under {MIN_ACCELERATION_RMS:g} rad/s^2 RMS)',
    ]
    for k, name in enumerate(prior.joint_names):
        lines.append(f'  {name:12s} {res.residual_rms_prior[k]:14.4g} '
                     f'{res.residual_rms[k]:11.4g} {_figure(res.fitness.r_squared[k]):>7s} '
                     f'{_figure(res.fitness.inertial_share[k]):>8s}')
    arm = res.arm
    if res.friction_fits:
        models = list(res.friction_fits[0].heldout_rms)
        lines.append('  friction per joint, held-out RMS (N m) of each model; the chosen one '
                     'and its slope at rest (N m s/rad):')
        lines.append(f'    {"joint":12s} ' + ' '.join(f'{m:>9s}' for m in models)
                     + f' {"chosen":>9s} {"slope":>8s}')
        for f in res.friction_fits:
            lines.append(f'    {f.joint:12s} '
                         + ' '.join(f'{f.heldout_rms[m]:9.4g}' for m in models)
                         + f' {f.chosen:>9s} {f.slope_at_rest:8.3g}')
    lines += [f'  rotor inertia {_fmt(arm.rotor_inertia)} kg m^2; viscous {_fmt(arm.F)} '
              f'N m s/rad; coulomb {_fmt(arm.coulomb)} N m (v_s {_fmt(arm.coulomb_velocity)} '
              f'rad/s); offset {_fmt(arm.offset)} N m',
              f'  base parameters ({len(res.base.names)}): identified (URDF)']
    for name, v, v0 in zip(res.base.names, res.base_values, res.base_prior):
        lines.append(f'    {name}: {v:.6g} ({v0:.6g})')
    lines.append(f'  wrote {out}')
    if args.urdf_out:
        note = write_urdf(urdf_path, arm, args.urdf_out)
        lines.append(f'  wrote {args.urdf_out}')
        sys.stderr.write(f'{PROG}: {args.urdf_out}: {note}\n')
    sys.stdout.write('\n'.join(lines) + '\n')
    if res.poor_excitation:
        sys.stderr.write(f'{PROG}: warning: {args.bag}: poor excitation (condition number '
                         f'{res.condition_number:.3g} > {POOR_EXCITATION:g}): the parameters '
                         "the data do not determine stay near the URDF's; record a richer "
                         'motion (larger, faster, over more of the range)\n')
    for name, share in zip(prior.joint_names, res.fitness.inertial_share):
        if share is not None and share < INERTIAL_SHARE_WARNING:
            sys.stderr.write(f'{PROG}: warning: {name}: the inertial terms explain '
                             f'{100.0 * share:.0f} % of the held-out effort beyond gravity and '
                             'friction: its accelerations are not predicted\n')
    if not res.fit.success:
        sys.stderr.write(f'{PROG}: warning: the fit stopped early ({res.fit.message})\n')
    return exits.EXIT_OK


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Entry point of ``identify_model``; returns the exit code (0, 1 or 2)."""
    return exits.run(PROG, _main, argv, bad_input=(BagError, ConfigError, ModelError))


if __name__ == '__main__':
    sys.exit(main())
