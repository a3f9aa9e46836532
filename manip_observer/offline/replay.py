"""
``replay_bag``: run a velocity estimator over a recorded bag, offline.

Reads a rosbag2 bag (sqlite3 or mcap), feeds its joint states (time = ``header.stamp``) and its
effort commands (held from their bag log time) through the one
:class:`~manip_observer.runtime.pipeline.EstimationPipeline` that ``observer_node`` runs, in
    log-time order, and writes a new sqlite3 bag holding every input topic (copied raw) plus
    ``/joint_states_estimated`` (log time = the input joint state's). With ``/joint_states_true``
    in the bag it also reports the RMS estimation error per joint.
"""

from collections import Counter
from dataclasses import dataclass, fields, replace
import json
import math
from pathlib import Path
import sys
from typing import Any, Dict, Optional, Sequence

import numpy as np

from . import compare
from .. import exits
from ..bag.bagfile import (BagError, BagMessage, BagReader, BagWriter, check_type, ns_to_sec,
                           stamp_to_ns, typestore)
from ..bag.cdr import (decode_float64_multi_array, decode_joint_state, encode_joint_state,
                       JointStateData)
from ..config.params import ConfigError, load_arm, load_params, node_params, pipeline_settings
from ..config.tables import default, SHARED
from ..core.hydro import modelled_water
from ..estimators import ESTIMATORS
from ..runtime.pipeline import EstimationPipeline

PROG = 'replay_bag'
JOINT_STATE = 'sensor_msgs/msg/JointState'
EFFORT = 'std_msgs/msg/Float64MultiArray'
ESTIMATED_TOPIC = '/joint_states_estimated'
TRUTH_TOPIC = '/joint_states_true'


class EffortMissing(exits.BadInput):
    """A bag without the efforts the replay needs; ``source``: the effort source lacking them."""

    def __init__(self, message: str, source: str):
        """Name the bag and the problem; ``source``: ``'command'`` or ``'joint_states'``."""
        super().__init__(message)
        self.source = source


@dataclass(frozen=True)
class ReplaySettings:
    """
    What to replay and how: the bags, the topics and the overrides of the parameter file.

    A None override takes the parameter file's value (observer section and shared keys).
    """

    #: the bag to read (directory, .db3 or .mcap)
    input: str = ''  # noqa: A003 - replay_bag's INPUT_BAG
    #: the bag to write (sqlite3; :func:`replay` only)
    output: str = ''
    #: the ROS 2 parameter file; None: the package's
    params: Optional[str] = None
    estimator: Optional[str] = None
    #: the estimator's gains, one per joint or one for all
    gains: Optional[Sequence[float]] = None
    urdf: Optional[str] = None
    joints: Optional[Sequence[str]] = None
    #: kg m^2, one per joint or one for all
    rotor_inertia: Optional[Sequence[float]] = None
    #: an identified model's file; '' the URDF's values
    model_params: Optional[str] = None
    #: 'command' or 'joint_states'
    effort_source: Optional[str] = None
    joint_states_topic: str = '/joint_states'
    effort_topic: str = '/effort_controller/commands'
    #: s, half-width of the hidden samples' fit in :func:`compare_bag`
    compare_window: float = compare.WINDOW
    #: the estimators :func:`compare_bag` ranks
    compare: Sequence[str] = ()

    @classmethod
    def from_options(cls, options: Any, **changes) -> 'ReplaySettings':
        """
        Return the settings that ``options`` holds as attributes of the same names, changed.

        :param options: e.g. a parsed command line; an attribute it lacks, or None, keeps the
            default
        :param changes: settings that replace the options'
        """
        given = {f.name: getattr(options, f.name) for f in fields(cls)
                 if getattr(options, f.name, None) is not None}
        return cls(**{**given, **changes})


def _setting(value, params: dict, key: str, default=None):
    if value is not None:
        return value
    value = params.get(key, default)
    return default if value is None else value


def make_pipeline(settings: ReplaySettings, observer: dict) -> EstimationPipeline:
    """
    Build the model and the pipeline from the options over the parameter file's values.

    The pipeline's settings are :func:`~manip_observer.config.params.pipeline_settings` of the
    observer section, as observer_node makes them: the file's guards, time-outs, ``max_gap``,
    ``sample_period`` and ``effort_source`` included.

    :param settings: the overrides of the parameter file
    :param observer: the parameter file's observer parameters (shared keys merged)
    :raises ModelError: on a bad URDF, joint list, rotor inertia, estimator or gains
    :raises ConfigError: on a parameter of the wrong type
    """
    urdf = str(_setting(settings.urdf, observer, 'urdf_path', ''))
    joints = _setting(settings.joints, observer, 'joints', None) or None
    rotor = _setting(settings.rotor_inertia, observer, 'rotor_inertia', None)
    model_params = str(_setting(settings.model_params, observer, 'model_params', ''))
    # the water in the model as observer_node takes it (model_water and the shared water keys)
    arm = load_arm(urdf, joints, rotor, model_params, water=modelled_water(observer))
    pipeline = pipeline_settings(
        arm, observer, estimator=settings.estimator,
        gains=list(settings.gains) if settings.gains is not None else None,
        effort_source=settings.effort_source)
    return pipeline.build(arm)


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


def _joint_state(reader: BagReader, m: BagMessage) -> JointStateData:
    # the CDR read straight into arrays; rosbags for anything else (and its errors)
    js = decode_joint_state(m.rawdata)
    if js is None:
        msg = reader.deserialize(m.rawdata, m.msgtype)
        stamp = msg.header.stamp
        js = JointStateData(int(stamp.sec), int(stamp.nanosec), msg.header.frame_id,
                            list(msg.name), msg.position, msg.velocity, msg.effort)
    return js


def _effort(reader: BagReader, m: BagMessage) -> np.ndarray:
    data = decode_float64_multi_array(m.rawdata)
    return data if data is not None else reader.deserialize(m.rawdata, m.msgtype).data


def _progress(total: int):
    if not sys.stderr.isatty():
        return None
    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover - tqdm is a dependency, but a bar is optional
        return None
    return tqdm(total=total, unit='msg', file=sys.stderr, desc=PROG, leave=False)


def replay(settings: ReplaySettings) -> dict:
    """
    Replay ``settings.input`` into ``settings.output`` and return the summary.

    :param settings: the bags, the topics and the overrides of the parameter file
    :raises BagError: on an unreadable bag or an unwritable output
    :raises exits.BadInput: on a missing joint-states topic
    :raises EffortMissing: on an estimator that needs efforts the bag does not hold
    :raises ModelError: on a bad model, estimator or gains
    :raises ConfigError: on a bad parameter file
    """
    observer = node_params(load_params(settings.params), 'observer')
    pipe = make_pipeline(settings, observer)
    joints = pipe.model.joint_names
    inp, out = Path(settings.input), Path(settings.output)
    js_topic, effort_topic = settings.joint_states_topic, settings.effort_topic
    if out.exists() or out.is_symlink():
        raise BagError(f'{out}: exists already, not overwriting')
    with BagReader(inp) as reader:
        if not check_type(reader, js_topic, JOINT_STATE):
            topics = ', '.join(sorted(reader.topics)) or 'none'
            raise exits.BadInput(f'{inp}: no {js_topic} topic (topics: {topics})')
        from_js = pipe.effort_source == 'joint_states'
        has_effort = check_type(reader, effort_topic, EFFORT) and not from_js
        if pipe.estimator.needs_effort and not has_effort and not from_js:
            raise EffortMissing(f'{inp}: no {effort_topic} topic; the {pipe.estimator.name} '
                                'estimator needs effort commands', 'command')
        has_truth = check_type(reader, TRUTH_TOPIC, JOINT_STATE)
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
                        pipe.add_effort(ns_to_sec(m.timestamp), _effort(reader, m))
                    elif m.topic == js_topic:
                        js = _joint_state(reader, m)
                        stamp_ns = js.stamp_ns
                        est = pipe.add_joint_state(ns_to_sec(stamp_ns), js.name, js.position,
                                                   effort=js.effort)
                        if est is None:
                            if from_js and pipe.last_rejection.startswith('effort_'):
                                raise EffortMissing(
                                    f'{inp}: {js_topic} at {ns_to_sec(stamp_ns):.6f} s: '
                                    f'{pipe.last_rejection}', 'joint_states')
                            continue
                        estimated += 1
                        # the CDR written directly: rosbags' bytes (test/test_cdr.py)
                        writer.write(est_conn, m.timestamp, encode_joint_state(
                            stamp_ns, joints, est.q, est.v, () if est.d is None else est.d,
                            frame_id=js.frame_id))
                        if has_truth:
                            estimates[stamp_ns] = est.v
                    elif m.topic == TRUTH_TOPIC and has_truth:
                        js = _joint_state(reader, m)
                        vel = _truth_velocities(js)
                        if vel is not None:
                            truth[js.stamp_ns] = vel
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


def format_counts(counter: dict) -> str:
    return ', '.join(f'{k} {v}' for k, v in counter.items()) if counter else 'none'


def gain_unit(estimator: str) -> str:
    """Return the unit of ``estimator``'s gains (the first word of its ``gain_doc``)."""
    cls = ESTIMATORS.get(estimator)
    return cls.gain_doc.split(',')[0] if cls is not None else ''


def format_summary(s: dict) -> str:
    """Return the human-readable summary of :func:`replay`."""
    gains = ', '.join(f'{g:g}' for g in s['gains'])
    lines = [
        f'{s["input"]} ({s["storage"]}) -> {s["output"]} (sqlite3)',
        f'  read:      {s["read"]} messages ({format_counts(s["read_per_topic"])})',
        f'  estimator: {s["estimator"]}, gains [{gains}] {gain_unit(s["estimator"])}, '
        f'joints {", ".join(s["joints"])}',
        f'  estimated: {s["estimated"]} of {s["joint_states"]} joint states; '
        f'effort commands used: {s["effort_accepted"]} of {s["effort_commands"]}',
        f'  rejected:  {format_counts(s["rejected"])}',
        f'  restarts:  {format_counts(s["restarts"])}',
    ]
    if s['dropped']:
        lines.append(f'  dropped:   {format_counts(s["dropped"])} (an input {ESTIMATED_TOPIC} is '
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


def read_events(settings: ReplaySettings) -> tuple:
    """Return the bag's joint states and efforts as compare events, and its truth by stamp."""
    inp = Path(settings.input)
    js_topic, effort_topic = settings.joint_states_topic, settings.effort_topic
    events, truth = [], {}
    with BagReader(inp) as reader:
        if not check_type(reader, js_topic, JOINT_STATE):
            topics = ', '.join(sorted(reader.topics)) or 'none'
            raise exits.BadInput(f'{inp}: no {js_topic} topic (topics: {topics})')
        has_effort = check_type(reader, effort_topic, EFFORT)
        has_truth = check_type(reader, TRUTH_TOPIC, JOINT_STATE)
        wanted = {js_topic, effort_topic, TRUTH_TOPIC}
        for m in reader.messages():
            if m.topic not in wanted:
                continue
            msg = reader.deserialize(m.rawdata, m.msgtype)
            if m.topic == effort_topic:
                events.append(('effort', ns_to_sec(m.timestamp), list(msg.data)))
            elif m.topic == js_topic:
                events.append(('js', ns_to_sec(stamp_to_ns(msg.header.stamp)), list(msg.name),
                               list(msg.position)))
            elif has_truth:
                vel = _truth_velocities(msg)
                if vel is not None:
                    truth[ns_to_sec(stamp_to_ns(msg.header.stamp))] = vel
    return events, truth, has_effort


def truth_rms(events, pipe: EstimationPipeline, truth: dict) -> Optional[list]:
    # the ordinary full-rate replay's error against the bag's ground truth
    estimates = {}
    for event in events:
        if event[0] == 'effort':
            pipe.add_effort(event[1], event[2])
        else:
            est = pipe.add_joint_state(event[1], event[2], event[3])
            if est is not None:
                estimates[event[1]] = est.v
    return _rms_error(estimates, truth, pipe.model.joint_names)[0]


def compare_bag(settings: ReplaySettings) -> dict:
    """
    Rank ``settings.compare``'s estimators on the bag by decimation cross-validation.

    See :mod:`manip_observer.offline.compare` for the criterion. With ``/joint_states_true`` in the
    bag each estimator's ordinary (full-rate) ``est_err_rms`` is given beside its score.

    :param settings: the bag, the estimators, the window and the overrides of the parameter file
    :raises ValueError: on a window that is not > 0 s
    :raises exits.BadInput: on a missing topic or a model-based estimator without efforts
    """
    window = settings.compare_window
    if not window > 0.0:
        raise ValueError(f'compare window: must be > 0 s, got {window}')
    observer = node_params(load_params(settings.params), 'observer')
    try:
        sigma_deg = observer.get('position_noise_stddev_deg',
                                 default(SHARED, 'position_noise_stddev_deg'))  # degrees
        sigma = math.radians(float(sigma_deg))  # rad
    except (TypeError, ValueError):
        raise ConfigError('position_noise_stddev_deg: not a number') from None
    events, truth, has_effort = read_events(settings)
    scores = {}
    joints: Sequence[str] = []
    for name in dict.fromkeys(settings.compare):          # each once, in the order given
        one = replace(settings, estimator=name, gains=None)
        pipe = make_pipeline(one, observer)
        joints = pipe.model.joint_names
        if pipe.estimator.needs_effort and not has_effort:
            raise exits.BadInput(f'{settings.input}: no {settings.effort_topic} topic; the '
                                 f'{name} estimator needs effort commands')
        scores[name] = compare.cross_validate(
            events, lambda: make_pipeline(one, observer), joints, sigma, window)
        scores[name]['gains'] = pipe.estimator.gains.tolist()
        if truth:
            scores[name]['est_err_rms'] = truth_rms(events, pipe, truth)
    ranking = compare.rank(scores)
    for place, name in enumerate(ranking, 1):
        scores[name]['rank'] = place
    return {'input': str(settings.input), 'joints': list(joints),
            'criterion': 'decimation cross-validation: estimate from the even samples, '
                         'reference = slope of a local cubic least-squares fit of the hidden '
                         f'odd samples within +-{window:g} s; cv_err_rms = '
                         'sqrt(mean (v^ - v_ref)^2 - sigma^2 mean |w|^2)',
            'window': window, 'sigma': sigma, 'ranking': ranking,
            'estimators': scores, 'truth': bool(truth)}


def format_ranking(c: dict) -> str:
    """Return the ranking table of :func:`compare_bag`."""
    joints = c['joints']
    head = ' '.join(f'{j[:12]:>12}' for j in joints)
    lines = [f'{c["input"]}: estimators ranked by {c["criterion"]}',
             f'  sigma {math.degrees(c["sigma"]):.4g} deg; cv_err_rms per joint (rad/s)'
             + ('; est_err_rms against /joint_states_true (full rate) below each' if c['truth']
                else ''),
             f'  {"rank":>4} {"estimator":<14} {head} {"mean":>9}']

    def cells(values):
        return ' '.join(f'{v:12.4f}' if v is not None else f'{"n/a":>12}' for v in values)

    for name in c['ranking']:
        s = c['estimators'][name]
        mean = f'{s["score"]:9.4f}' if s['score'] is not None else f'{"n/a":>9}'
        lines.append(f'  {s["rank"]:>4} {name:<14} {cells(s["cv_err_rms"])} {mean}')
        if c['truth'] and s.get('est_err_rms') is not None:
            truth = s['est_err_rms']
            lines.append(f'  {"":>4} {"  (truth)":<14} {cells(truth)} '
                         f'{float(np.mean([t for t in truth if t is not None])):9.4f}')
    measured = c['estimators'][c['ranking'][0]]['sigma_measured']
    if measured and measured[0] is not None:
        lines.append('  noise in the fits: sigma_measured '
                     + ', '.join(f'{j} {math.degrees(m):.4g}' for j, m in zip(joints, measured))
                     + ' deg (the criterion assumes the sigma above)')
    return '\n'.join(lines) + '\n'


def write_report(path: str, content: dict) -> None:
    report = Path(path)
    try:
        report.write_text(json.dumps(content, indent=2) + '\n')
    except OSError as exc:
        raise exits.BadInput(f'{report}: cannot write report ({exc.strerror})') from None
