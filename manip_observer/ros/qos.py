"""The QoS of the nodes' publishers and subscriptions."""

import os

from ..exits import BadInput

#: depth of every publisher and subscription (the ros2/examples default)
QOS_DEPTH = 10

#: the environment variable that sets the QoS of the loop's streams (benchmarks only)
STREAM_QOS_ENV = 'MANIP_OBSERVER_STREAM_QOS'


def stream_qos():
    """
    Return the QoS of joint_states, joint_states_estimated and effort_controller/commands.

    Depth :data:`QOS_DEPTH`, reliable (the ros2/examples default) unless the environment
    variable :data:`STREAM_QOS_ENV` says ``RELIABILITY:DEPTH`` (``best_effort:1``,
    ``reliable:1``): the knob of ``benchmarks/live_latency.py --qos``, not a parameter (a
    reliable subscriber, e.g. the recorder, gets nothing from a best-effort publisher).

    :raises BadInput: on a value that is not ``reliable|best_effort:DEPTH``
    """
    text = os.environ.get(STREAM_QOS_ENV, '')
    if not text:
        return QOS_DEPTH
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    kind, _, depth = text.partition(':')
    policies = {'reliable': ReliabilityPolicy.RELIABLE,
                'best_effort': ReliabilityPolicy.BEST_EFFORT}
    if kind not in policies or not depth.isdigit() or int(depth) < 1:
        raise BadInput(f'{STREAM_QOS_ENV}={text}: expected reliable|best_effort:DEPTH')
    return QoSProfile(depth=int(depth), reliability=policies[kind])


__all__ = ['QOS_DEPTH', 'STREAM_QOS_ENV', 'stream_qos']
