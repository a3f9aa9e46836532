"""
``identify_model``: identify the arm's model from a recorded bag and write MODEL.yaml.

Reads the bag's joint states (positions at their ``header.stamp``) and the effort (the command
topic, held from each command's log time and averaged over each sample's interval, or the
``effort`` field of the joint states), runs :func:`manip_observer.identification.identify`
and writes the identified model (:mod:`manip_observer.model_file`), optionally as a URDF too.
"""

from pathlib import Path
import sys
from typing import Optional, Sequence

import numpy as np

from . import cli
from .bagio import BagError, BagReader, ns_to_sec, stamp_to_ns
from .config import ConfigError, load_arm, load_params, node_params
from .effort import HeldEffort
from .identification import (DEFAULT_COULOMB_VELOCITY, DEFAULT_CUTOFF, IdentificationError,
                             identify, POOR_EXCITATION, REGULARISATION_CANDIDATES)
from .model import ModelError
from .model_file import model_document, write_model_file, write_urdf
from .paths import default_urdf

PROG = 'identify_model'
JOINT_STATE = 'sensor_msgs/msg/JointState'
EFFORT = 'std_msgs/msg/Float64MultiArray'
EFFORT_SOURCES = ('command', 'joint_states')
#: the condition number with the offsets over the one without above which identify_model says
#: that the offsets are nearly collinear with the gravity moments (on the identified study's
#: bags 77 against 6, on the workflow's live bag 310 against 5)
OFFSET_HINT = 10.0
USAGE = ('%(prog)s BAG -o MODEL.yaml [--urdf PATH] [--joints J...] [--holdout FRACTION]\n'
         '       [--effort-source command|joint_states] [--params YAML] [--urdf-out FILE]\n'
         '       [--cutoff HZ] [--coulomb-velocity V] [--net-weight] [--no-offset]\n'
         '       [--regularisation W]')


def build_parser() -> cli.Parser:
    """Return the command-line parser."""
    p = cli.Parser(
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
                   help='rad/s, v_s of the smooth Coulomb friction tanh(v/v_s) '
                        '(default: %(default)s)')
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


def _check_type(reader: BagReader, topic: str, expected: str) -> bool:
    types = {c.msgtype for c in reader.connections if c.topic == topic}
    if not types:
        return False
    if types != {expected}:
        raise cli.BadInput(f'{reader.path}: topic {topic} has type {", ".join(sorted(types))}, '
                           f'expected {expected}')
    return True


def read_recording(path: 'str | Path', joints: Sequence[str], effort_source: str = 'command',
                   js_topic: str = '/joint_states',
                   effort_topic: str = '/effort_controller/commands') -> tuple:
    """
    Read the positions and the applied effort per joint-state sample from a bag.

    With ``command`` each sample's effort is the time-weighted mean of the held command over
    the half-intervals around it; samples before the first command are dropped. With
    ``joint_states`` it is the message's ``effort`` field.

    :param path: the bag
    :param joints: the joint names, the order of the columns
    :param effort_source: ``command`` or ``joint_states``
    :param js_topic: the joint states' topic
    :param effort_topic: the command topic
    :returns: t (s, (N,)), q (rad, (N, n)), tau (N m, (N, n))
    :raises BagError: on an unreadable bag
    :raises cli.BadInput: on a missing topic, missing joints or missing effort
    """
    joints = list(joints)
    n = len(joints)
    ts, qs, taus = [], [], []
    held = HeldEffort(n)
    bad_effort = 0
    first_bad = ''
    with BagReader(path) as reader:
        if not _check_type(reader, js_topic, JOINT_STATE):
            topics = ', '.join(sorted(reader.topics)) or 'none'
            raise cli.BadInput(f'{path}: no {js_topic} topic (topics: {topics})')
        if effort_source == 'command' and not _check_type(reader, effort_topic, EFFORT):
            raise cli.BadInput(f'{path}: no {effort_topic} topic (use --effort-topic, or '
                               '--effort-source joint_states)')
        topics = [js_topic] + ([effort_topic] if effort_source == 'command' else [])
        index = None
        last_names = None
        for m in reader.messages(topics):
            msg = reader.deserialize(m.rawdata, m.msgtype)
            if m.topic == effort_topic and effort_source == 'command':
                data = np.asarray(msg.data, dtype=float)
                if data.size == n and np.all(np.isfinite(data)):
                    held.add(ns_to_sec(m.timestamp), data)
                continue
            names = list(msg.name)
            if names != last_names:
                missing = [j for j in joints if j not in names]
                if missing:
                    raise cli.BadInput(f'{path}: {js_topic} has no joint {", ".join(missing)} '
                                       f'(its joints: {", ".join(names)})')
                index = np.array([names.index(j) for j in joints])
                last_names = names
            pos = np.asarray(msg.position, dtype=float)
            if pos.size != len(names) or not np.all(np.isfinite(pos[index])):
                continue
            if effort_source == 'joint_states':
                eff = np.asarray(msg.effort, dtype=float)
                if eff.size != len(names) or not np.all(np.isfinite(eff[index])):
                    bad_effort += 1
                    first_bad = first_bad or f'{eff.size} effort values for {len(names)} names'
                    continue
                taus.append(eff[index])
            ts.append(ns_to_sec(stamp_to_ns(msg.header.stamp)))
            qs.append(pos[index])
    if effort_source == 'joint_states' and bad_effort:
        raise cli.BadInput(f'{path}: {js_topic}: {bad_effort} samples without a usable effort '
                           f'field ({first_bad}); record effort, or use --effort-source '
                           'command')
    if not ts:
        raise cli.BadInput(f'{path}: no usable {js_topic} sample')
    t = np.array(ts)
    order = np.argsort(t, kind='stable')
    t, q = t[order], np.array(qs)[order]
    if effort_source == 'command':
        dt = float(np.median(np.diff(t))) if t.size > 1 else 0.0
        first = held.first_time
        if first is None:
            raise cli.BadInput(f'{path}: no usable effort command on {effort_topic}')
        keep = t - 0.5 * dt >= first
        t, q = t[keep], q[keep]
        tau = np.array([held.mean(ti - 0.5 * dt, ti + 0.5 * dt) for ti in t]) \
            if t.size else np.zeros((0, n))
    else:
        tau = np.array(taus)[order]
    return t, q, tau


def _fmt(values) -> str:
    return '[' + ', '.join(f'{v:.4g}' for v in values) + ']'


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
        raise cli.BadInput(f'effort_source: {source!r} is not one of {", ".join(EFFORT_SOURCES)}')
    prior, urdf_path = _prior(args, params)
    out = Path(args.output)
    t, q, tau = read_recording(args.bag, prior.joint_names, source, args.joint_states_topic,
                               args.effort_topic)
    try:
        res = identify(prior, t, q, tau, holdout=args.holdout, cutoff=args.cutoff,
                       coulomb_velocity=args.coulomb_velocity, net_weight=args.net_weight,
                       regularisation=args.regularisation, offset=not args.no_offset)
    except IdentificationError as exc:
        raise cli.BadInput(f'{args.bag}: {exc}') from None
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
        f'  {"joint":12s} {before:>14s} {"identified":>11s}  (N m RMS, held out)',
    ]
    for k, name in enumerate(prior.joint_names):
        lines.append(f'  {name:12s} {res.residual_rms_prior[k]:14.4g} '
                     f'{res.residual_rms[k]:11.4g}')
    arm = res.arm
    lines += [f'  rotor inertia {_fmt(arm.rotor_inertia)} kg m^2; viscous {_fmt(arm.F)} '
              f'N m s/rad; coulomb {_fmt(arm.coulomb)} N m (v_s {args.coulomb_velocity:g} '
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
    if not res.fit.success:
        sys.stderr.write(f'{PROG}: warning: the fit stopped early ({res.fit.message})\n')
    return cli.EXIT_OK


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Entry point of ``identify_model``; returns the exit code (0, 1 or 2)."""
    return cli.run(PROG, _main, argv, bad_input=(BagError, ConfigError, ModelError))


if __name__ == '__main__':
    sys.exit(main())
