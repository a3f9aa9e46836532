"""
Whether two recorded runs are the same run: what a lockstep run must repeat bit for bit.

The content of a run is every stamped joint-state topic's (stamp, position, velocity, effort),
sorted by stamp, and every effort command in the order recorded; the receipt times of the bag
and ``/diagnostics`` are not part of it (they are the wall clock's).
"""

from pathlib import Path
from typing import Dict, List, Union

from .bagfile import BagReader

#: the stamped topics of a run, compared by header stamp and payload
STAMPED = ('/joint_states', '/joint_states_true', '/joint_states_estimated',
           '/desired_joint_states')
#: the command topic, compared in the order recorded
COMMANDS = '/effort_controller/commands'


def run_content(bag: Union[str, Path]) -> Dict[str, list]:
    """
    Return a bag's content: per stamped topic (sec, nanosec, position, velocity, effort).

    :param bag: the bag folder (or file)
    :returns: topic -> list; the stamped topics sorted, the commands' data in order
    """
    out: Dict[str, list] = {}
    with BagReader(bag) as reader:
        for m in reader.messages():
            if m.topic in STAMPED:
                msg = reader.deserialize(m.rawdata, m.msgtype)
                out.setdefault(m.topic, []).append(
                    (msg.header.stamp.sec, msg.header.stamp.nanosec, tuple(msg.position),
                     tuple(msg.velocity), tuple(msg.effort)))
            elif m.topic == COMMANDS:
                out.setdefault(m.topic, []).append(
                    tuple(reader.deserialize(m.rawdata, m.msgtype).data))
    return {k: sorted(v) if k in STAMPED else v for k, v in out.items()}


def _gap(a: tuple, b: tuple) -> float:
    """Return the largest |difference| of two records' numbers (inf when their shapes differ)."""
    flat_a = [x for part in a for x in (part if isinstance(part, tuple) else (part,))]
    flat_b = [x for part in b for x in (part if isinstance(part, tuple) else (part,))]
    if len(flat_a) != len(flat_b):
        return float('inf')
    return max((abs(x - y) for x, y in zip(flat_a, flat_b)), default=0.0)


def differences(a: Dict[str, list], b: Dict[str, list]) -> List[str]:
    """
    Return one line per topic on which two runs' contents differ (none: the same run).

    :param a: :func:`run_content` of the first run
    :param b: :func:`run_content` of the second
    """
    lines = []
    for topic in sorted(set(a) | set(b)):
        x, y = a.get(topic, []), b.get(topic, [])
        if x == y:
            continue
        first = next((i for i, (p, q) in enumerate(zip(x, y)) if p != q), min(len(x), len(y)))
        where = ''
        if first < min(len(x), len(y)):
            record = x[first]
            stamp = (f' (stamp {record[0] + record[1] * 1e-9:.4f} s)' if topic in STAMPED
                     else '')
            where = f', first at #{first}{stamp}, by {_gap(x[first], y[first]):.3g}'
        lines.append(f'{topic}: {len(x)} against {len(y)} messages{where}')
    return lines


__all__ = ['COMMANDS', 'differences', 'run_content', 'STAMPED']
