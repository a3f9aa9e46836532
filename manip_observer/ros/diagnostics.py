"""A node's health on ``/diagnostics`` and its closing line."""

import sys
from typing import Callable

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.node import Node

from .messages import now_ns, ns_to_stamp
from .qos import QOS_DEPTH

#: s between two /diagnostics statuses of a node
DIAGNOSTICS_PERIOD = 1.0


#: an achieved rate below this share of the nominal one is a WARN
RATE_WARN_SHARE = 0.9


#: diagnostic levels as ints (the message field is a byte)
OK, WARN, ERROR = (ord(x) for x in (DiagnosticStatus.OK, DiagnosticStatus.WARN,
                                    DiagnosticStatus.ERROR))


def log_final(node: Node, text: str) -> None:
    """
    Log a closing line (e.g. statistics at shutdown) through the node's logger.

    After Ctrl-C rclpy has already shut the context down and ``/rosout`` is gone: the line then
    goes to stderr in the logger's format instead.

    :param node: the node
    :param text: the message
    """
    if node.context.ok():
        node.get_logger().info(text)
    else:
        sys.stderr.write(f'[INFO] [{node.get_name()}]: {text}\n')


class Health:
    """
    A node's status on ``/diagnostics`` every second: level, message, counters, rate, ages.

    The node calls :meth:`tick` for each output it produces (the rate is counted from those)
    and gives a ``report`` callable returning ``(level, message, values)``; a rate below
    :data:`RATE_WARN_SHARE` of ``nominal_rate`` raises an OK to WARN. The worst level and
    lowest rate seen are kept for the node's closing line.
    """

    def __init__(self, node: Node, nominal_rate: float,
                 report: Callable[[], 'tuple[int, str, dict]']):
        """
        Start publishing.

        :param node: the node
        :param nominal_rate: Hz of the output counted by :meth:`tick` (0: not checked)
        :param report: returns (level, message, {key: value}) of the node's own state
        """
        self.node = node
        self.nominal_rate = float(nominal_rate)
        self.report = report
        self.outputs = 0
        self._last_outputs = 0
        self._last_ns = now_ns(node)
        self.rate = float('nan')        # Hz over the last period
        self.min_rate = float('inf')    # Hz, the lowest full-period rate while running
        self.worst_level = OK
        self.pub = node.create_publisher(DiagnosticArray, '/diagnostics', QOS_DEPTH)
        self.timer = node.create_timer(DIAGNOSTICS_PERIOD, self.publish)

    def tick(self, count: int = 1) -> None:
        """Count ``count`` outputs."""
        self.outputs += count

    def expect(self, nominal_rate: float) -> None:
        """
        Expect outputs at ``nominal_rate`` Hz from now on (0: none); the rate window restarts.

        :param nominal_rate: Hz (a managed node: its loop rate when active, 0 when inactive)
        """
        self.nominal_rate = float(nominal_rate)
        self._last_ns, self._last_outputs = now_ns(self.node), self.outputs

    def publish(self) -> None:
        """Publish the status now (the timer's callback)."""
        t = now_ns(self.node)
        span = (t - self._last_ns) * 1e-9
        produced = self.outputs - self._last_outputs
        self._last_ns, self._last_outputs = t, self.outputs
        level, message, values = self.report()
        if span > 0 and self.outputs > produced:  # a full period after the first output
            self.rate = produced / span
            if self.nominal_rate > 0:   # 0: no output expected (an inactive managed node)
                self.min_rate = min(self.min_rate, self.rate)
            if self.nominal_rate > 0 and self.rate < RATE_WARN_SHARE * self.nominal_rate:
                if level == OK:
                    level = WARN
                    message = f'rate {self.rate:.1f} Hz < 90 % of {self.nominal_rate:g} Hz'
        self.worst_level = max(self.worst_level, level)
        status = DiagnosticStatus(level=bytes([level]), name=self.node.get_fully_qualified_name(),
                                  message=message, hardware_id='manip_observer')
        values = dict(values, rate_hz=f'{self.rate:.2f}',
                      nominal_rate_hz=f'{self.nominal_rate:g}', outputs=str(self.outputs))
        status.values = [KeyValue(key=str(k), value=str(v)) for k, v in values.items()]
        msg = DiagnosticArray(status=[status])
        msg.header.stamp = ns_to_stamp(t)
        self.pub.publish(msg)

    def closing(self) -> str:
        """Return the closing words: worst level and lowest rate."""
        names = {OK: 'OK', WARN: 'WARN', ERROR: 'ERROR'}
        low = f'{self.min_rate:.1f}' if self.min_rate != float('inf') else 'n/a'
        level = names.get(self.worst_level, self.worst_level)
        return f'worst status {level}, lowest rate {low} Hz'


__all__ = ['DIAGNOSTICS_PERIOD', 'ERROR', 'Health', 'OK', 'RATE_WARN_SHARE', 'WARN', 'log_final']
