"""
The tracking and estimation summary of a recorded run, read back from its bag.

``python -m manip_observer.launch_summary BAG [--json FILE]`` prints, per joint, the RMS
tracking error (true position minus the desired one, the desired trajectory interpolated
linearly at the true samples' stamps) and the RMS estimation error (estimated minus true
velocity, matched by stamp), per topic the messages recorded and the achieved rate, and per
node what its ``/diagnostics`` said: the worst level, the lowest rate, and every ERROR.
``--max-error DEG`` fails the run (exit 1) when a joint's largest tracking error exceeds it;
a watchdog that held (an ERROR status) or a node whose mean rate over the run fell below 90 %
of its nominal one fails it too. It is what ``scripts/launch.sh`` prints at the end of a run.
"""

import ast
import math
from pathlib import Path
from typing import Dict, List, Optional, Sequence

import numpy as np

from ..bag.bagfile import BagReader, stamp_to_ns
from ..runtime.supervisor import SATURATION_SHARE

TRUE_TOPIC = '/joint_states_true'


#: without ground truth (a real arm, ``launch.sh --no-sim --control``): tracking on the measurement
MEASURED_TOPIC = '/joint_states'
DESIRED_TOPIC = '/desired_joint_states'
ESTIMATED_TOPIC = '/joint_states_estimated'
DIAGNOSTICS_TOPIC = '/diagnostics'
LEVELS = {0: 'OK', 1: 'WARN', 2: 'ERROR', 3: 'STALE'}


#: a node whose lowest rate over a full second falls below this share of its nominal one fails
RATE_SHARE = 0.9
COMMAND_TOPIC = '/effort_controller/commands'
#: the topics read, by their default names (``summarize``'s ``names`` maps them when remapped)
TOPICS = (TRUE_TOPIC, MEASURED_TOPIC, DESIRED_TOPIC, ESTIMATED_TOPIC, DIAGNOSTICS_TOPIC,
          COMMAND_TOPIC)
#: s, the end of the run over which the final error is taken
FINAL_WINDOW = 0.5


def _rms(values: np.ndarray) -> List[float]:
    if values.shape[0] == 0:
        return [math.nan] * values.shape[1]
    return [float(x) for x in np.sqrt(np.mean(values ** 2, axis=0))]


def _joint_series(stamps: List[int], names: List[List[str]], values: List[Sequence[float]],
                  joints: List[str]):
    """Return (stamps ns, array [n, len(joints)]) of the samples that carry every joint."""
    t_out, v_out = [], []
    if not joints:
        return np.zeros(0, dtype=np.int64), np.zeros((0, 0))
    for stamp, name, value in zip(stamps, names, values):
        index = {n: i for i, n in enumerate(name)}
        if len(value) != len(name) or any(j not in index for j in joints):
            continue
        t_out.append(stamp)
        v_out.append([value[index[j]] for j in joints])
    return (np.asarray(t_out, dtype=np.int64),
            np.asarray(v_out, dtype=np.float64).reshape(-1, len(joints)))


def _rate(times_ns: List[int]) -> float:
    """Mean rate of a sorted series of nanosecond times: (n − 1) over their span; NaN if none."""
    span = (times_ns[-1] - times_ns[0]) * 1e-9 if len(times_ns) > 1 else 0.0
    return (len(times_ns) - 1) / span if span > 0 else math.nan


def summarize(bag: Path, effort_limit: Optional[Sequence[float]] = None,
              names: Optional[Dict[str, str]] = None, estimates_only: bool = False) -> Dict:
    """
    Compute the summary of a run from its bag.

    :param bag: the bag recorded by ``scripts/launch.sh`` (sqlite3 or mcap)
    :param names: the topic each default name (``/joint_states``, ...) was recorded under
        (remapped); the others keep theirs
    :param estimates_only: a run of the observer alone (``launch.sh --no-sim``): no tracking,
        ``estimates`` holds the estimates and samples counted, and the observer's rejections
        by reason from its last status (None without one)
    :returns: ``{'bag', 'duration_s', 'topics': {topic: {'type', 'count', 'rate_hz',
        'receipt_rate_hz'}},
        'joints', 'tracking': {'pos_err_rms_deg', 'pos_err_max_deg', 'samples'},
        'estimation': {'est_err_rms', 'est_err_max', 'matched'}}``; errors are per joint
        (degrees for positions, rad/s for velocities), NaN where the bag lacks the topics.
        ``rate_hz`` is the publisher's rate, from the header stamps where the messages have them
        (JointState), else from the recorder's receipt times, which is ``receipt_rate_hz``: a
        recorder that stalls gets the queued messages in a burst, so its receipt rate over a
        short run can read 10 % above what was published
        With ``effort_limit`` (N m per joint), ``saturated_commands`` counts the commands of
        ``/effort_controller/commands`` within 1 % of a limit. ``final_err_deg`` is the largest
        error over the last 0.5 s against the last desired position, per joint.
    :raises BagError: when the bag cannot be read
    """
    names = names or {}
    TRUE_TOPIC, MEASURED_TOPIC, DESIRED_TOPIC, ESTIMATED_TOPIC, DIAGNOSTICS_TOPIC, \
        COMMAND_TOPIC = (names.get(t, t) for t in TOPICS)  # noqa: N806 - the recorded names
    commands: List[Sequence[float]] = []
    log_times: Dict[str, List[int]] = {}
    header_times: Dict[str, List[int]] = {}
    types: Dict[str, str] = {}
    wanted = (TRUE_TOPIC, DESIRED_TOPIC, ESTIMATED_TOPIC, MEASURED_TOPIC)
    series: Dict[str, Dict[str, list]] = {t: {'stamp': [], 'name': [], 'position': [],
                                              'velocity': []} for t in wanted}
    nodes: Dict[str, Dict] = {}
    with BagReader(bag) as reader:
        types = dict(reader.topics)
        for topic in types:
            log_times[topic] = []
        for message in reader.messages():
            log_times[message.topic].append(message.timestamp)
            if message.topic == COMMAND_TOPIC and effort_limit is not None:
                commands.append(reader.deserialize(message.rawdata, message.msgtype).data)
            if message.topic == DIAGNOSTICS_TOPIC:
                _diagnostics(reader.deserialize(message.rawdata, message.msgtype), nodes)
            if message.msgtype == 'sensor_msgs/msg/JointState':
                msg = reader.deserialize(message.rawdata, message.msgtype)
                header_times.setdefault(message.topic, []).append(stamp_to_ns(msg.header.stamp))
            if message.topic in wanted and message.msgtype == 'sensor_msgs/msg/JointState':
                entry = series[message.topic]
                entry['stamp'].append(stamp_to_ns(msg.header.stamp))
                entry['name'].append(list(msg.name))
                entry['position'].append(np.asarray(msg.position, dtype=np.float64))
                entry['velocity'].append(np.asarray(msg.velocity, dtype=np.float64))

    topics = {}
    all_times = [t for times in log_times.values() for t in times]
    for topic, times in sorted(log_times.items()):
        receipt = _rate(times)
        stamped = _rate(sorted(header_times.get(topic, [])))
        rate = stamped if math.isfinite(stamped) else receipt
        topics[topic] = {'type': types[topic], 'count': len(times), 'rate_hz': rate,
                         'receipt_rate_hz': receipt}
    duration = (max(all_times) - min(all_times)) * 1e-9 if all_times else 0.0

    true = series[TRUE_TOPIC]
    tracked = 'true'
    if not true['stamp'] and series[MEASURED_TOPIC]['stamp']:
        true, tracked = series[MEASURED_TOPIC], 'measured'   # no ground truth: a real arm
    joints = true['name'][0] if true['name'] else []
    for topic in (DESIRED_TOPIC, ESTIMATED_TOPIC):
        if not joints and series[topic]['name']:
            joints = series[topic]['name'][0]
    n = len(joints)
    nan = [math.nan] * n

    tracking = {'pos_err_rms_deg': nan, 'pos_err_max_deg': nan, 'samples': 0}
    t_true, q_true = _joint_series(true['stamp'], true['name'], true['position'], joints)
    des = series[DESIRED_TOPIC]
    t_des, q_des = _joint_series(des['stamp'], des['name'], des['position'], joints)
    if n and len(t_des) > 1 and len(t_true):
        order = np.argsort(t_des, kind='stable')
        t_des, q_des = t_des[order], q_des[order]
        inside = (t_true >= t_des[0]) & (t_true <= t_des[-1])
        t_in = t_true[inside]
        if len(t_in):
            x = (t_in - t_des[0]) * 1e-9
            xp = (t_des - t_des[0]) * 1e-9
            q_d = np.column_stack([np.interp(x, xp, q_des[:, j]) for j in range(n)])
            err = np.degrees(q_true[inside] - q_d)
            last = t_true >= t_true[-1] - int(FINAL_WINDOW * 1e9)
            final = np.degrees(np.abs(q_true[last] - q_des[-1])).max(axis=0)
            tracking = {'pos_err_rms_deg': _rms(err),
                        'pos_err_max_deg': [float(v) for v in np.max(np.abs(err), axis=0)],
                        'final_err_deg': [float(v) for v in final],
                        'samples': int(len(t_in))}
    tracking['position'] = tracked

    estimation = {'est_err_rms': nan, 'est_err_max': nan, 'matched': 0}
    est = series[ESTIMATED_TOPIC]
    t_est, v_est = _joint_series(est['stamp'], est['name'], est['velocity'], joints)
    truth = series[TRUE_TOPIC]
    t_tv, v_true = _joint_series(truth['stamp'], truth['name'], truth['velocity'], joints)
    if n and len(t_est) and len(t_tv):
        by_stamp = {int(t): i for i, t in enumerate(t_tv)}
        pairs = [(i, by_stamp[int(t)]) for i, t in enumerate(t_est) if int(t) in by_stamp]
        if pairs:
            i_est, i_true = (np.asarray(p) for p in zip(*pairs))
            err = v_est[i_est] - v_true[i_true]
            estimation = {'est_err_rms': _rms(err),
                          'est_err_max': [float(v) for v in np.max(np.abs(err), axis=0)],
                          'matched': len(pairs)}

    for node in nodes.values():
        node.pop('_first', None)
    saturated = None
    if effort_limit is not None:
        limit = np.asarray(effort_limit, dtype=float)
        saturated = int(sum(bool(np.any(np.abs(np.asarray(c, dtype=float)[:len(limit)])
                                        >= SATURATION_SHARE * limit)) for c in commands))
    summary = {'bag': str(bag), 'duration_s': duration, 'topics': topics,
               'joints': list(joints), 'tracking': tracking, 'estimation': estimation,
               'nodes': nodes, 'saturated_commands': saturated}
    if estimates_only:
        observer = next((n for n in nodes.values() if 'estimates' in n['last']), {'last': {}})
        summary['estimates'] = {
            'topic': ESTIMATED_TOPIC, 'count': topics.get(ESTIMATED_TOPIC, {}).get('count', 0),
            'samples_topic': MEASURED_TOPIC,
            'samples': topics.get(MEASURED_TOPIC, {}).get('count', 0),
            'rejected': _rejected(observer['last'].get('rejected'))}
    return summary


def _rejected(text: Optional[str]) -> Optional[Dict[str, int]]:
    """Return the observer's rejections by reason from its status value ``{'reason': n}``."""
    try:
        value = ast.literal_eval(text) if text else None
    except (ValueError, SyntaxError):
        return None
    return {str(k): int(v) for k, v in value.items()} if isinstance(value, dict) else None


def _diagnostics(msg, nodes: Dict[str, Dict]) -> None:
    """Fold one DiagnosticArray into ``nodes``: worst level, lowest rate, ERROR messages."""
    for status in msg.status:
        level = status.level if isinstance(status.level, int) else ord(status.level)
        node = nodes.setdefault(status.name, {'worst': 'OK', 'lowest_rate_hz': math.nan,
                                              'mean_rate_hz': math.nan,
                                              'nominal_rate_hz': math.nan, 'errors': [],
                                              'last': {}, '_first': None})
        if level > {v: k for k, v in LEVELS.items()}[node['worst']]:
            node['worst'] = LEVELS.get(level, str(level))
        values = {kv.key: kv.value for kv in status.values}
        node['last'] = values
        try:
            rate, nominal = float(values.get('rate_hz', 'nan')), \
                float(values.get('nominal_rate_hz', 'nan'))
        except ValueError:
            rate = nominal = math.nan
        if math.isfinite(rate) and not rate >= node['lowest_rate_hz']:
            node['lowest_rate_hz'] = rate
        node['nominal_rate_hz'] = nominal
        try:
            point = (stamp_to_ns(msg.header.stamp), int(values.get('outputs', '')))
        except ValueError:
            point = None
        if point is not None and point[1] > 0:
            first = node['_first'] = node['_first'] or point
            if point[0] > first[0]:
                node['mean_rate_hz'] = (point[1] - first[1]) / ((point[0] - first[0]) * 1e-9)
        if level >= 2 and status.message not in node['errors']:
            node['errors'].append(status.message)


def failures(summary: Dict, max_error_deg: Optional[float] = None) -> List[str]:
    """
    Return why a run failed, one line each (empty when it did not).

    :param summary: from :func:`summarize`
    :param max_error_deg: the largest tracking error allowed per joint (None: not checked)
    """
    out = []
    for name, node in summary.get('nodes', {}).items():
        if node['worst'] == 'ERROR':
            out.append(f'{name}: ERROR ({"; ".join(node["errors"])})')
        mean, nominal = node['mean_rate_hz'], node['nominal_rate_hz']
        if math.isfinite(mean) and math.isfinite(nominal) and mean < RATE_SHARE * nominal:
            out.append(f'{name}: ran at {mean:.1f} Hz, below 90 % of {nominal:g} Hz')
    if summary.get('saturated_commands'):
        out.append(f'{summary["saturated_commands"]} commands within 1 % of an effort limit')
    estimates = summary.get('estimates')
    if estimates is not None and not estimates['count']:
        out.append(f'no estimates on {estimates["topic"]} ({estimates["samples"]} samples on '
                   f'{estimates["samples_topic"]})')
    if max_error_deg is not None and estimates is None:
        worst = summary['tracking']['pos_err_max_deg']
        for joint, err in zip(summary['joints'], worst):
            if not err <= max_error_deg:
                out.append(f'tracking error on {joint}: {err:.3f} deg > --max-error '
                           f'{max_error_deg:g} deg')
    return out


def format_summary(summary: Dict) -> str:
    """Return the summary as the text ``scripts/launch.sh`` prints."""
    lines = [f'Summary of {summary["bag"]} ({summary["duration_s"]:.2f} s recorded)']
    estimates = summary.get('estimates')
    if estimates is not None:
        lines[0] += ', estimates only'
        rejected = estimates['rejected']
        said = 'unknown (no /diagnostics of the observer)' if rejected is None else \
            f'{sum(rejected.values())}' + (f' {rejected}' if rejected else '')
        lines.append(f'  estimates: {estimates["count"]} on {estimates["topic"]} for '
                     f'{estimates["samples"]} samples on {estimates["samples_topic"]}; rejected '
                     f'{said}')
    else:
        lines += _tracking_lines(summary)
    _nodes_and_topics(summary, lines)
    return '\n'.join(lines)


def _tracking_lines(summary: Dict) -> List[str]:
    """Return the tracking and estimation lines of the summary."""
    def row(values):
        return '  '.join(f'{v:10.4f}' for v in values)

    joints = summary['joints']
    lines = []
    lines.append('  ' + ' ' * 38 + '  '.join(f'{j:>10}' for j in joints))
    tracking, estimation = summary['tracking'], summary['estimation']
    label = 'tracking RMS, measured q - q_d (deg)' if tracking.get('position') == 'measured' \
        else 'tracking error RMS, true q - q_d (deg)'
    lines.append(f'  {label:<38}'
                 f'{row(tracking["pos_err_rms_deg"])}   ({tracking["samples"]} samples)')
    lines.append(f'  {"tracking error max (deg)":<38}{row(tracking["pos_err_max_deg"])}')
    if 'final_err_deg' in tracking:
        lines.append(f'  {"final error, last 0.5 s (deg)":<38}{row(tracking["final_err_deg"])}')
    if summary.get('saturated_commands') is not None:
        lines.append(f'  commands within 1 % of an effort limit: {summary["saturated_commands"]}')
    lines.append(f'  {"estimation error RMS, v^ - v (rad/s)":<38}'
                 f'{row(estimation["est_err_rms"])}   ({estimation["matched"]} matched)')
    lines.append(f'  {"estimation error max (rad/s)":<38}{row(estimation["est_err_max"])}')
    return lines


def _nodes_and_topics(summary: Dict, lines: List[str]) -> None:
    """Append the nodes' and the topics' lines of the summary to ``lines``."""
    if summary.get('nodes'):
        lines.append('  nodes (/diagnostics):')
        for name, node in sorted(summary['nodes'].items()):
            last = node['last']
            counters = ', '.join(f'{k} {last[k]}' for k in ('mode', 'commands', 'estimates',
                                                            'rejected', 'events', 'transitions',
                                                            'locked') if k in last)
            lines.append(f'    {name:<12} worst {node["worst"]:<5} rate '
                         f'{node["mean_rate_hz"]:.1f} Hz of {node["nominal_rate_hz"]:g} (lowest '
                         f'second {node["lowest_rate_hz"]:.1f}); {counters}')
    lines.append('  topics:')
    for topic, info in summary['topics'].items():
        lines.append(f'    {topic:<30} {info["count"]:>7} messages  {info["rate_hz"]:8.1f} Hz'
                     f'  {info["type"]}')
