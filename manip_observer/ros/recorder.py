"""
record_bag: record ROS 2 topics to a rosbag2 bag (sqlite3 or mcap) without deserializing them.

There is no ``ros2 bag`` in a pip install of ROS 2; this is the package's own recorder. A topic
given as ``TOPIC:TYPE`` is subscribed at once, before any publisher exists, so that nothing it
publishes is missed; the type of any other topic is discovered from its publishers (polled on
a timer, so topics that appear late are picked up). Subscriptions are raw (the CDR bytes go to
the bag untouched) and the log time of a message is its receive time on the node's clock (ns).

The bag is written in place under BAG and committed every ``--commit-period`` seconds
(:class:`manip_observer.bag.recording.RecordingBag`), so a SIGKILL loses at most that last period;
``metadata.yaml`` is written when the bag is closed, on SIGINT, SIGTERM, SIGHUP and at
``--duration``. ``reindex_bag BAG`` recovers a bag whose recorder was killed.
"""

import importlib
from pathlib import Path
import sys
import time
from typing import Dict, List, Optional, Sequence, Tuple

from ..bag.bagfile import BagError, typestore
from ..bag.recording import RecordingBag
from ..exits import BadInput

PROG = 'record_bag'


# messages per topic: reliable KEEP_LAST drops the oldest beyond the depth, so the queue must
# hold every message while a commit (fsync) or a busy CPU stalls the writer (10 s at 100 Hz)
QOS_DEPTH = 1000
DISCOVERY_PERIOD = 0.1  # seconds between polls of the ROS graph for the requested topics
READY_LINE = 'record_bag: ready'  # printed (stdout) once every topic to wait for is subscribed
DISCOVERY_WARN_AFTER = 5.0  # seconds: warn once about a topic that has no publisher yet
SPIN_PERIOD = 0.05  # seconds: longest wait before a stop request or the deadline is seen
# seconds: the recorder takes its messages in batches at most this often (each wake-up of an
# executor costs about what a message does; the queues hold QOS_DEPTH messages per topic)
BATCH_PERIOD = 0.02


def split_topic(arg: str) -> Tuple[str, Optional[str]]:
    """
    Split a ``TOPIC[:TYPE]`` argument.

    :raises BadInput: on an invalid topic name or a type that is not ``pkg/msg/Name``
    """
    topic, sep, msgtype = arg.partition(':')
    if not topic or topic.endswith('/') or ' ' in topic:
        raise BadInput(f'{arg!r}: not a valid topic name')
    if sep and len(msgtype.split('/')) != 3:
        raise BadInput(f'{arg!r}: the type must be pkg/msg/Name')
    return topic, (msgtype or None)


def message_class(msgtype: str):
    """
    Return the Python class of a ROS message type.

    :param msgtype: the type as the graph reports it, e.g. ``'sensor_msgs/msg/JointState'``
    :raises KeyError: when the message package is not importable here
    """
    parts = msgtype.split('/')
    if len(parts) != 3:
        raise KeyError(f'{msgtype}: not a pkg/msg/Name type')
    try:
        return getattr(importlib.import_module(f'{parts[0]}.{parts[1]}'), parts[2])
    except (ImportError, AttributeError) as exc:
        raise KeyError(f'{msgtype}: message type not installed here ({exc})') from None


class BagSink:
    """
    The bag being recorded, a :class:`~manip_observer.bag.recording.RecordingBag`.

    Topics are added on demand.
    Types outside the Jazzy typestore are defined from their ``.msg`` file under
    ``share/<pkg>/msg`` of ``sys.prefix`` or of the ament prefixes.
    """

    def __init__(self, path: Path, storage: str, **options):
        """
        Create the bag in place; it is committed every ``commit_period`` seconds.

        :param path: the bag folder (must not exist)
        :param storage: ``'sqlite3'`` or ``'mcap'``
        :param options: ``commit_period``, ``split_seconds``, ``split_size_mb`` of
            :class:`~manip_observer.bag.recording.RecordingBag`
        :raises manip_observer.bag.bagfile.BagError: when the bag cannot be created
        """
        self.path = path
        self.writer = RecordingBag(path, storage, custom_data={'recorder': PROG},
                                   **options).open()
        self._store = None  # a typestore of our own for types outside the Jazzy one

    def _definition(self, msgtype: str):
        import os

        from rosbags.typesys import get_types_from_msg, get_typestore, Stores

        if self._store is None:
            self._store = get_typestore(Stores.ROS2_JAZZY)
        prefixes = [sys.prefix] + [p for p in os.environ.get('AMENT_PREFIX_PATH', '').split(
            os.pathsep) if p]
        for _ in range(32):  # nested unknown types, one at a time
            try:
                msgdef, _ = self._store.generate_msgdef(msgtype, ros_version=2)
                return msgdef, self._store.hash_rihs01(msgtype)
            except KeyError as exc:
                missing = str(exc.args[0]) if exc.args else msgtype
            pkg, _, name = missing.partition('/msg/')
            files = [Path(p) / 'share' / pkg / 'msg' / f'{name}.msg' for p in prefixes]
            found = [f for f in files if f.is_file()]
            if not found or missing in self._store.fielddefs:
                raise KeyError(f'no message definition found for {missing}')
            self._store.register(get_types_from_msg(found[0].read_text(), missing))
        raise KeyError(f'{msgtype}: message definition nests too deeply')

    def add(self, topic: str, msgtype: str):
        """
        Add a topic to the bag and return its connection.

        :raises KeyError: when no message definition of ``msgtype`` can be found
        """
        msgdef = rihs01 = None
        if msgtype not in typestore().types:
            msgdef, rihs01 = self._definition(msgtype)
        try:
            return self.writer.add_topic(topic, msgtype, msgdef=msgdef, rihs01=rihs01)
        except BagError as exc:
            raise KeyError(str(exc)) from None

    def write(self, connection: int, stamp_ns: int, data: bytes):
        """Write one serialized message with its log time in ns."""
        self.writer.write(connection, stamp_ns, data)

    def tick(self):
        """Commit what was written if the commit period is over."""
        self.writer.tick()

    def close(self):
        """Finish the bag: commit, close the storage file, write ``metadata.yaml``."""
        self.writer.close()


def make_recorder_class():
    from rclpy.node import Node
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

    class RecordBag(Node):
        """Raw subscriptions to the requested topics, each message written to the bag."""

        def __init__(self, topics: Sequence[Tuple[str, Optional[str]]], sink: BagSink, *,
                     wait_for: Sequence[str] = (), context=None):
            """
            Subscribe to the typed topics, start polling the graph for the others' publishers.

            :param topics: ``(name, type or None)``; relative names are resolved against the
                node's namespace
            :param sink: the open bag
            :param wait_for: topics whose publisher must be matched before :attr:`ready`
            :raises KeyError: when a given type is not installed or has no definition
            """
            super().__init__('record_bag', context=context)
            self.sink = sink
            self.topics: List[str] = []
            given: Dict[str, str] = {}
            for name, msgtype in topics:
                resolved = self.resolve_topic_name(name)
                if resolved not in self.topics:
                    self.topics.append(resolved)
                if msgtype is not None:
                    given.setdefault(resolved, msgtype)
            self.wait_for = [self.resolve_topic_name(t) for t in wait_for]
            self.given = given
            self.types: Dict[str, str] = {}
            self.received: Dict[str, int] = dict.fromkeys(self.topics, 0)
            self.written: Dict[str, int] = dict.fromkeys(self.topics, 0)
            self.failed: Dict[str, str] = {}
            self._raw_subs = {}
            self._bag_connections = {}
            # On the system clock a message is logged at its reception by the middleware
            # (its message info's received_timestamp, as rosbag2 logs it): the same time
            # however late the recorder takes it, so that it may take its messages in batches.
            # On simulated time, at the clock's time when it is taken, one at a time.
            self.batched = not self.get_parameter('use_sim_time').value
            self._warned = set()
            self._started = time.monotonic()
            self.closed = False
            self.ready = False
            for topic, msgtype in given.items():
                self._subscribe(topic, msgtype, QoSProfile(depth=QOS_DEPTH), strict=True)
            self.discover()
            self.discovery_timer = self.create_timer(DISCOVERY_PERIOD, self.discover)

        def _qos(self, infos) -> QoSProfile:
            # Reliable and volatile, as ros2/examples do (depth: QOS_DEPTH); best effort only when
            # every publisher offers only that (a reliable subscription would get nothing from
            # them), transient local when every publisher keeps its latest messages for late
            # joiners.
            qos = QoSProfile(depth=QOS_DEPTH)
            offered = [i.qos_profile for i in infos]
            if offered and all(q.reliability == ReliabilityPolicy.BEST_EFFORT for q in offered):
                qos.reliability = ReliabilityPolicy.BEST_EFFORT
            if offered and all(q.durability == DurabilityPolicy.TRANSIENT_LOCAL
                               for q in offered):
                qos.durability = DurabilityPolicy.TRANSIENT_LOCAL
            return qos

        def discover(self):
            """Subscribe to every requested topic that has a publisher now."""
            if self.closed:
                return
            for topic in self.topics:
                if topic in self._raw_subs or topic in self.failed:
                    continue
                infos = self.get_publishers_info_by_topic(topic)
                if not infos:
                    waited = time.monotonic() - self._started
                    if waited > DISCOVERY_WARN_AFTER and topic not in self._warned:
                        self._warned.add(topic)
                        self.get_logger().warning(
                            f'{topic}: no publisher after {waited:.0f} s; still waiting')
                    continue
                types = sorted({i.topic_type for i in infos})
                msgtype = types[0]
                if len(types) > 1:
                    self.get_logger().warning(
                        f'{topic}: publishers of several types {types}; recording {msgtype}')
                self._subscribe(topic, msgtype, self._qos(infos))
            for topic, msgtype in self.given.items():
                others = sorted({i.topic_type for i in self.get_publishers_info_by_topic(topic)}
                                - {msgtype})
                if others and topic not in self._warned:
                    self._warned.add(topic)
                    self.get_logger().warning(f'{topic}: publishers of type {others}; only '
                                              f'{msgtype} is recorded')
            self._check_ready()

        def _subscribe(self, topic: str, msgtype: str, qos: QoSProfile, strict=False):
            try:
                cls = message_class(msgtype)
                connection = self.sink.add(topic, msgtype)
            except KeyError as exc:
                problem = str(exc.args[0]) if exc.args else msgtype
                if strict:
                    raise KeyError(f'{topic}:{msgtype}: {problem}') from None
                self.failed[topic] = problem
                self.get_logger().error(f'{topic}: not recorded: {problem}')
                return
            self.types[topic] = msgtype
            self._bag_connections[topic] = connection
            self._raw_subs[topic] = self.create_subscription(
                cls, topic, self._callback(topic), qos, raw=True)
            self.get_logger().info(f'recording {topic} [{msgtype}]')

        def _check_ready(self):
            if self.ready:
                return
            if any(t not in self._raw_subs for t in self.given):
                return
            for topic in self.wait_for:
                sub = self._raw_subs.get(topic)
                if sub is None or sub.get_publisher_count() == 0:
                    return
            self.ready = True

        def _callback(self, topic: str):
            def on_message(data: bytes, info: dict):
                stamp_ns = info.get('received_timestamp', 0) if self.batched else 0
                if stamp_ns <= 0:
                    stamp_ns = self.get_clock().now().nanoseconds
                self.received[topic] += 1
                if self.closed:
                    return
                self.sink.write(self._bag_connections[topic], stamp_ns, data)
                self.written[topic] += 1
            return on_message

        def close(self):
            """Stop recording and close the bag (writes ``metadata.yaml``)."""
            if self.closed:
                return
            self.closed = True
            self.destroy_timer(self.discovery_timer)
            for sub in self._raw_subs.values():
                self.destroy_subscription(sub)
            self.sink.close()

        def report(self) -> str:
            """Return the per-topic counts, one line per topic."""
            lines = []
            width = max(len(t) for t in self.topics)
            for topic in self.topics:
                msgtype = self.types.get(topic)
                if msgtype is None:
                    msgtype = ('not recorded: ' + self.failed[topic] if topic in self.failed
                               else 'no publisher seen')
                lines.append(f'  {topic:<{width}}  received {self.received[topic]:>7}  '
                             f'written {self.written[topic]:>7}  {msgtype}')
            return '\n'.join(lines)

    return RecordBag


def announce_ready(ready_file: Optional[str]) -> None:
    """Print the ready line and create ``ready_file`` (atomically) if one is given."""
    sys.stdout.write(READY_LINE + '\n')
    sys.stdout.flush()
    if ready_file:
        path = Path(ready_file)
        tmp = path.with_name(f'.{path.name}.tmp')
        try:
            tmp.write_text('ready\n')
            tmp.replace(path)
        except OSError as exc:
            sys.stderr.write(f'{PROG}: warning: --ready-file {path}: {exc.strerror}\n')
