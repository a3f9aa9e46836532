"""
``replay_bag``: run a velocity estimator over a recorded bag, offline.

Reads a rosbag2 bag (sqlite3 or mcap), feeds its joint states (time = ``header.stamp``) and its
effort commands (held from their bag log time) through the one
:class:`~manip_observer.pipeline.EstimationPipeline` that ``observer_node`` runs, in log-time
order, and writes a new sqlite3 bag holding every input topic (copied raw) plus
``/joint_states_estimated`` (log time = the input joint state's). With ``/joint_states_true``
in the bag it also reports the RMS estimation error per joint.
"""

from collections import Counter
import json
import math
from pathlib import Path
import sys
from typing import Dict, Optional, Sequence

import numpy as np

from . import cli
from .bagio import (BagError, BagReader, BagWriter, joint_state, ns_to_sec, stamp_to_ns,
                    typestore)
from .config import (ConfigError, estimator_options, gains_key, load_arm, load_params,
                     node_params, per_joint_or_default, PUMA_GAINS)
from .estimators import ESTIMATORS, NOMINAL_PERIOD
from .model import ModelError
from .pipeline import EFFORT_SOURCES, EstimationPipeline

PROG = 'replay_bag'
JOINT_STATE = 'sensor_msgs/msg/JointState'
EFFORT = 'std_msgs/msg/Float64MultiArray'
ESTIMATED_TOPIC = '/joint_states_estimated'
TRUTH_TOPIC = '/joint_states_true'
USAGE = ('%(prog)s INPUT_BAG -o OUTPUT_BAG [--estimator NAME] [--gains G...] [--params YAML]\n'
         '       [--urdf PATH] [--joints J...] [--rotor-inertia I...] [--joint-states-topic T]\n'
         '       [--effort-topic T] [--report FILE.json] [--model-params MODEL.yaml]\n'
         '       [--effort-source command|joint_states]')


def build_parser() -> cli.Parser:
    """Return the command-line parser."""
    p = cli.Parser(
        prog=PROG, usage=USAGE,
        description='Run a joint-velocity estimator over a recorded rosbag2 bag (sqlite3 or '
                    'mcap) and write a sqlite3 bag with the input topics and '
                    f'{ESTIMATED_TOPIC}. Defaults come from the parameter file (observer '
                    'section and shared keys).')
    p.add_argument('input', metavar='INPUT_BAG', help='the bag to replay (directory, .db3 or '
                   '.mcap)')
    p.add_argument('-o', '--output', metavar='OUTPUT_BAG', required=True,
                   help='the bag to write (sqlite3); must not exist')
    p.add_argument('--estimator', metavar='NAME',
                   help=f"{' | '.join(ESTIMATORS)} (default: the parameter file's)")
    p.add_argument('--gains', metavar='G', nargs='+', type=float,
                   help="the estimator's gains, one per joint or one for all: 1/s for observer, "
                        'filtered_diff and full_order, rad^2/s^5 for kalman, rad/s^3 for levant '
                        "(default: the parameter file's gains / kalman_gains / levant_gains / "
                        "full_order_gains; the paper's 20 30 on the PUMA)")
    p.add_argument('--params', metavar='YAML',
                   help="ROS 2 parameter file (default: the package's manip_observer.yaml)")
    p.add_argument('--urdf', metavar='PATH',
                   help="arm URDF (default: the parameter file's urdf_path, the shipped PUMA)")
    p.add_argument('--joints', metavar='J', nargs='+',
                   help='estimated joints (default: every movable joint of the URDF; others '
                        'are locked at neutral)')
    p.add_argument('--rotor-inertia', metavar='I', nargs='+', type=float,
                   help='kg m^2, one per joint or one for all (default: PUMA values on the '
                        'shipped URDF, 0 otherwise)')
    p.add_argument('--joint-states-topic', metavar='T', default='/joint_states',
                   help='measured joint states (default: %(default)s)')
    p.add_argument('--effort-topic', metavar='T', default='/effort_controller/commands',
                   help='effort commands, Float64MultiArray in joint order '
                        '(default: %(default)s)')
    p.add_argument('--report', metavar='FILE.json', help='write the summary as JSON')
    p.add_argument('--model-params', metavar='MODEL.yaml',
                   help="an identified model (identify_model); default the parameter file's "
                        "model_params, '' = the URDF's values")
    p.add_argument('--effort-source', choices=EFFORT_SOURCES,
                   help="the effort the model uses: the effort topic (command) or joint_states' "
                        "effort field (default: the parameter file's effort_source, command)")
    return p


def _setting(args_value, params: dict, key: str, default=None):
    if args_value is not None:
        return args_value
    value = params.get(key, default)
    return default if value is None else value


def make_pipeline(args, observer: dict) -> EstimationPipeline:
    """
    Build the model and the pipeline from the options over the parameter file's values.

    :param args: the parsed command line
    :param observer: the parameter file's observer parameters (shared keys merged)
    :raises ModelError: on a bad URDF, joint list, rotor inertia, estimator or gains
    :raises ConfigError: on a parameter of the wrong type
    """
    urdf = str(_setting(args.urdf, observer, 'urdf_path', ''))
    joints = _setting(args.joints, observer, 'joints', None) or None
    rotor = _setting(args.rotor_inertia, observer, 'rotor_inertia', None)
    estimator = str(_setting(args.estimator, observer, 'estimator', 'observer'))
    try:
        max_gap = float(observer.get('max_gap', 0.05))
        period = float(observer.get('sample_period', NOMINAL_PERIOD))  # s
    except (TypeError, ValueError):
        raise ConfigError('max_gap, sample_period: not numbers '
                          f'({observer.get("max_gap")!r}, '
                          f'{observer.get("sample_period")!r})') from None
    model_params = str(_setting(getattr(args, 'model_params', None), observer, 'model_params',
                                ''))
    source = str(_setting(getattr(args, 'effort_source', None), observer, 'effort_source',
                          'command'))
    arm = load_arm(urdf, joints, rotor, model_params)
    key = gains_key(estimator)
    if args.gains is not None:
        gains = list(args.gains)
    elif key == 'gains':
        gains = per_joint_or_default(observer.get(key), arm.nv, PUMA_GAINS)
    else:
        gains = observer.get(key) or None
    return EstimationPipeline(arm, estimator, gains, max_gap, period=period,
                              options=estimator_options(estimator, observer),
                              effort_source=source)


def _check_type(reader: BagReader, topic: str, expected: str) -> bool:
    types = {c.msgtype for c in reader.connections if c.topic == topic}
    if not types:
        return False
    if types != {expected}:
        raise cli.BadInput(f'{reader.path}: topic {topic} has type {", ".join(sorted(types))}, '
                           f'expected {expected}')
    return True


def _rms_error(estimates: Dict[int, np.ndarray], truth: Dict[int, dict],
               joints: Sequence[str]) -> tuple:
    """Return the RMS of (estimate - true velocity) per joint and the matched sample count."""
    sq = np.zeros(len(joints))
    count = np.zeros(len(joints), dtype=int)
    for stamp, v in estimates.items():
        true = truth.get(stamp)
        if true is None:
            continue
        for k, name in enumerate(joints):
            tv = true.get(name)
            if tv is not None and math.isfinite(tv):
                sq[k] += (v[k] - tv) ** 2
                count[k] += 1
    if not np.any(count):
        return None, 0
    rms = [math.sqrt(sq[k] / count[k]) if count[k] else None for k in range(len(joints))]
    return rms, int(np.max(count))


def _truth_velocities(msg) -> Optional[dict]:
    names = list(msg.name)
    vel = np.asarray(msg.velocity, dtype=float)
    if len(names) == 0 or len(vel) != len(names):
        return None
    return {n: float(x) for n, x in zip(names, vel)}


def _progress(total: int):
    if not sys.stderr.isatty():
        return None
    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover - tqdm is a dependency, but a bar is optional
        return None
    return tqdm(total=total, unit='msg', file=sys.stderr, desc=PROG, leave=False)


def replay(args) -> dict:
    """
    Replay a bag as the parsed command line says and return the summary.

    :param args: the parsed command line (see :func:`build_parser`)
    :raises BagError: on an unreadable bag or an unwritable output
    :raises cli.BadInput: on a missing joint-states topic or an observer with no effort topic
    :raises ModelError: on a bad model, estimator or gains
    :raises ConfigError: on a bad parameter file
    """
    observer = node_params(load_params(args.params), 'observer')
    pipe = make_pipeline(args, observer)
    joints = pipe.model.joint_names
    inp, out = Path(args.input), Path(args.output)
    js_topic, effort_topic = args.joint_states_topic, args.effort_topic
    if out.exists() or out.is_symlink():
        raise BagError(f'{out}: exists already, not overwriting')
    with BagReader(inp) as reader:
        if not _check_type(reader, js_topic, JOINT_STATE):
            topics = ', '.join(sorted(reader.topics)) or 'none'
            raise cli.BadInput(f'{inp}: no {js_topic} topic (topics: {topics})')
        from_js = pipe.effort_source == 'joint_states'
        has_effort = _check_type(reader, effort_topic, EFFORT) and not from_js
        if pipe.estimator.needs_effort and not has_effort and not from_js:
            raise cli.BadInput(f'{inp}: no {effort_topic} topic; the {pipe.estimator.name} '
                               'estimator needs effort commands (use --effort-topic, or '
                               '--estimator filtered_diff)')
        has_truth = _check_type(reader, TRUTH_TOPIC, JOINT_STATE)
        read: Counter = Counter()
        dropped: Counter = Counter()
        estimates: Dict[int, np.ndarray] = {}
        truth: Dict[int, dict] = {}
        estimated = 0
        bar = _progress(reader.message_count)
        with BagWriter(out, storage='sqlite3') as writer:
            copy = {}
            store = typestore()
            for conn in reader.connections:
                if conn.topic == ESTIMATED_TOPIC:
                    continue
                key = (conn.topic, conn.msgtype)
                if key in copy:
                    continue
                if conn.msgtype not in store.types and not (conn.msgdef.data and conn.digest):
                    copy[key] = None  # a type with no definition anywhere: cannot be copied
                    continue
                copy[key] = writer.add_topic(
                    conn.topic, conn.msgtype, msgdef=conn.msgdef.data or None,
                    rihs01=conn.digest or None,
                    qos=getattr(conn.ext, 'offered_qos_profiles', ()))
            est_conn = writer.add_topic(ESTIMATED_TOPIC, JOINT_STATE)
            try:
                for m in reader.messages():
                    read[m.topic] += 1
                    if bar is not None:
                        bar.update()
                    if m.topic == ESTIMATED_TOPIC:
                        dropped[m.topic] += 1
                        continue
                    out_conn = copy[(m.topic, m.msgtype)]
                    if out_conn is None:
                        dropped[m.topic] += 1
                        continue
                    writer.write(out_conn, m.timestamp, m.rawdata)
                    if m.topic == effort_topic and not from_js:
                        msg = reader.deserialize(m.rawdata, m.msgtype)
                        pipe.add_effort(ns_to_sec(m.timestamp), msg.data)
                    elif m.topic == js_topic:
                        msg = reader.deserialize(m.rawdata, m.msgtype)
                        stamp_ns = stamp_to_ns(msg.header.stamp)
                        est = pipe.add_joint_state(ns_to_sec(stamp_ns), list(msg.name),
                                                   msg.position, effort=msg.effort)
                        if est is None:
                            if from_js and pipe.last_rejection.startswith('effort_'):
                                raise cli.BadInput(
                                    f'{inp}: {js_topic} at {ns_to_sec(stamp_ns):.6f} s: '
                                    f'{pipe.last_rejection}; record the effort field or use '
                                    '--effort-source command')
                            continue
                        estimated += 1
                        out_msg = joint_state(stamp_ns, joints, est.q, est.v,
                                              frame_id=msg.header.frame_id)
                        writer.write_message(est_conn, m.timestamp, out_msg)
                        if has_truth:
                            estimates[stamp_ns] = est.v
                    elif m.topic == TRUTH_TOPIC and has_truth:
                        msg = reader.deserialize(m.rawdata, m.msgtype)
                        vel = _truth_velocities(msg)
                        if vel is not None:
                            truth[stamp_to_ns(msg.header.stamp)] = vel
            finally:
                if bar is not None:
                    bar.close()
            written = dict(writer.counts)
        storage = reader.storage
    summary = {
        'input': str(inp),
        'output': str(out),
        'storage': storage,
        'estimator': pipe.estimator.name,
        'effort_source': pipe.effort_source,
        'model': pipe.model.source,
        'gains': pipe.estimator.gains.tolist(),
        'joints': list(joints),
        'read': int(sum(read.values())),
        'read_per_topic': dict(sorted(read.items())),
        'joint_states': int(read[js_topic]),
        'effort_commands': int(read[effort_topic]),
        'effort_accepted': int(pipe.effort_accepted),
        'estimated': int(estimated),
        'rejected': dict(sorted(pipe.rejected.items())),
        'restarts': dict(sorted(pipe.validator.restarts.items())),
        'dropped': dict(dropped),
        'written': written,
    }
    if has_truth:
        rms, matched = _rms_error(estimates, truth, joints)
        summary['truth_matched'] = matched
        summary['est_err_rms'] = rms
    return summary


def _counts(counter: dict) -> str:
    return ', '.join(f'{k} {v}' for k, v in counter.items()) if counter else 'none'


def format_summary(s: dict) -> str:
    """Return the human-readable summary of :func:`replay`."""
    gains = ', '.join(f'{g:g}' for g in s['gains'])
    lines = [
        f'{s["input"]} ({s["storage"]}) -> {s["output"]} (sqlite3)',
        f'  read:      {s["read"]} messages ({_counts(s["read_per_topic"])})',
        f'  estimator: {s["estimator"]}, gains [{gains}] 1/s, joints {", ".join(s["joints"])}',
        f'  estimated: {s["estimated"]} of {s["joint_states"]} joint states; '
        f'effort commands used: {s["effort_accepted"]} of {s["effort_commands"]}',
        f'  rejected:  {_counts(s["rejected"])}',
        f'  restarts:  {_counts(s["restarts"])}',
    ]
    if s['dropped']:
        lines.append(f'  dropped:   {_counts(s["dropped"])} (an input {ESTIMATED_TOPIC} is '
                     'replaced by the new estimate; a type with no definition is not copied)')
    if 'est_err_rms' in s:
        if s['est_err_rms'] is None:
            lines.append(f'  est_err_rms: no {TRUTH_TOPIC} sample matches an estimate')
        else:
            errs = ', '.join(f'{j} {e:.4f}' if e is not None else f'{j} n/a'
                             for j, e in zip(s['joints'], s['est_err_rms']))
            lines.append(f'  est_err_rms (rad/s, {s["truth_matched"]} samples against '
                         f'{TRUTH_TOPIC}): {errs}')
    return '\n'.join(lines) + '\n'


def _main(argv: Optional[Sequence[str]]) -> int:
    args = build_parser().parse_args(argv)
    summary = replay(args)
    sys.stdout.write(format_summary(summary))
    if summary['joint_states'] and not summary['estimated']:
        sys.stderr.write(f'{PROG}: warning: {args.input}: no joint state was accepted '
                         f'(rejected: {_counts(summary["rejected"])}); check --urdf / --joints '
                         "against the bag's joint names\n")
    if args.report:
        report = Path(args.report)
        try:
            report.write_text(json.dumps(summary, indent=2) + '\n')
        except OSError as exc:
            raise cli.BadInput(f'{report}: cannot write report ({exc.strerror})') from None
    return cli.EXIT_OK


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Entry point of ``replay_bag``; returns the exit code (0, 1 or 2)."""
    return cli.run(PROG, _main, argv, bad_input=(BagError, ConfigError, ModelError))


if __name__ == '__main__':
    sys.exit(main())
