"""
The nodes' messages and stamps: JointState built and read from its CDR, time as ROS's.

The loop's streams are taken raw (:func:`raw_subscription`) and read by
:mod:`manip_observer.bag.cdr`; stamps convert to float seconds as the bag tools do.
"""

from typing import Any, Callable, List, NamedTuple, Optional, Sequence

from builtin_interfaces.msg import Time
from rclpy.node import Node
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from ..bag.bagfile import stamp_to_ns
from ..bag.cdr import decode_float64_multi_array, decode_joint_state
from ..core.clock import ns_to_seconds

#: ns, where a lockstep run's simulated time starts (a zero stamp is refused downstream);
#: its first sample is one sample period later
LOCKSTEP_ORIGIN_NS = 1_000_000_000


def stamp_to_seconds(stamp: Time) -> float:
    """Return a ``builtin_interfaces/Time`` as float seconds (the bag tools' conversion)."""
    return ns_to_seconds(stamp_to_ns(stamp))


def ns_to_stamp(nanoseconds: int) -> Time:
    """Return integer nanoseconds as a ``builtin_interfaces/Time``."""
    sec, nanosec = divmod(int(nanoseconds), 1_000_000_000)
    return Time(sec=sec, nanosec=nanosec)


def now_ns(node: Node) -> int:
    """Return the node's ROS clock time in integer nanoseconds."""
    return node.get_clock().now().nanoseconds


def joint_state(names: Sequence[str], stamp: Time, position: Sequence[float] = (),
                velocity: Sequence[float] = (), effort: Sequence[float] = ()) -> JointState:
    """
    Build a JointState message from arrays in ``names`` order.

    :param names: joint names
    :param stamp: header stamp
    :param position: rad (or m), empty for none
    :param velocity: rad/s, empty for none
    :param effort: N m, empty for none
    """
    msg = JointState()
    msg.header.stamp = stamp
    msg.name = list(names)
    msg.position = [float(x) for x in position]
    msg.velocity = [float(x) for x in velocity]
    msg.effort = [float(x) for x in effort]
    return msg


class Stamp(NamedTuple):
    """A received header stamp (the fields of ``builtin_interfaces/Time``)."""

    sec: int
    nanosec: int


class Header(NamedTuple):
    """A received header (the fields of ``std_msgs/Header``)."""

    stamp: Stamp
    frame_id: str


class ReceivedJointState(NamedTuple):
    """
    A JointState read from its CDR: the fields of the message the nodes use, arrays as numpy.

    The loop's streams are taken raw and read by :mod:`manip_observer.bag.cdr` (a third of the
    cost of rclpy's conversion to a message object); the nodes' callbacks read it as they
    would the message.
    """

    header: Header
    name: List[str]
    position: Any   # np.ndarray, read-only
    velocity: Any
    effort: Any


def read_joint_state(raw: bytes) -> Optional[ReceivedJointState]:
    """
    Return the JointState serialized in ``raw``; None when no reader can read it.

    Little-endian CDR goes through the package's decoder; anything else it declines (big
    endian, say) through rclpy's deserializer.
    """
    data = decode_joint_state(raw)
    if data is not None:
        return ReceivedJointState(Header(Stamp(data.sec, data.nanosec), data.frame_id),
                                  data.name, data.position, data.velocity, data.effort)
    try:
        msg = deserialize_message(raw, JointState)
    except Exception:  # noqa: B902 - rclpy raises plain exceptions on bad CDR
        return None
    stamp = msg.header.stamp
    return ReceivedJointState(Header(Stamp(stamp.sec, stamp.nanosec), msg.header.frame_id),
                              list(msg.name), msg.position, msg.velocity, msg.effort)


def read_float64_array(raw: bytes) -> Optional[Any]:
    """Return the data (float64 array) of the Float64MultiArray in ``raw``; None if unreadable."""
    data = decode_float64_multi_array(raw)
    if data is not None:
        return data
    try:
        return deserialize_message(raw, Float64MultiArray).data
    except Exception:  # noqa: B902 - rclpy raises plain exceptions on bad CDR
        return None


def raw_subscription(node: Node, msg_type: type, topic: str, callback: Callable, qos: Any,
                     on_unreadable: Callable[[str], None], with_info: bool = False):
    """
    Subscribe ``topic`` raw and hand ``callback`` the message read from its bytes.

    :param node: the subscribing node
    :param msg_type: ``JointState`` or ``Float64MultiArray``
    :param topic: the topic
    :param callback: takes the message (:class:`ReceivedJointState` or the float64 data), and
        the message info when ``with_info``
    :param qos: the subscription's QoS
    :param on_unreadable: called with the topic for bytes no reader can read (counted there)
    :param with_info: pass the message info (publication sequence numbers) on
    """
    read = read_joint_state if msg_type is JointState else read_float64_array

    if with_info:
        def on_raw(raw: bytes, info: dict) -> None:
            msg = read(raw)
            if msg is None:
                on_unreadable(topic)
            else:
                callback(msg, info)
    else:
        def on_raw(raw: bytes) -> None:
            msg = read(raw)
            if msg is None:
                on_unreadable(topic)
            else:
                callback(msg)
    return node.create_subscription(msg_type, topic, on_raw, qos, raw=True)


__all__ = ['Header', 'LOCKSTEP_ORIGIN_NS', 'ReceivedJointState', 'Stamp', 'joint_state',
           'now_ns', 'ns_to_stamp', 'raw_subscription', 'read_float64_array',
           'read_joint_state', 'stamp_to_seconds']
