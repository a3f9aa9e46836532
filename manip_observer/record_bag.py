"""
record_bag: record ROS 2 topics to a rosbag2 bag (sqlite3 or mcap) without deserializing them.

There is no ``ros2 bag`` in a pip install of ROS 2; this is the package's own recorder. A topic
given as ``TOPIC:TYPE`` is subscribed at once, before any publisher exists, so that nothing it
publishes is missed; the type of any other topic is discovered from its publishers (polled on
a timer, so topics that appear late are picked up). Subscriptions are raw (the CDR bytes go to
the bag untouched) and the log time of a message is its receive time on the node's clock (ns).

The bag is written in place under BAG and committed every ``--commit-period`` seconds
(:class:`manip_observer.bagrec.RecordingBag`), so a SIGKILL loses at most that last period;
``metadata.yaml`` is written when the bag is closed, on SIGINT, SIGTERM, SIGHUP and at
``--duration``. ``reindex_bag BAG`` recovers a bag whose recorder was killed.
"""

import importlib
from pathlib import Path
import signal
import sys
import time
from typing import Dict, List, Optional, Sequence, Tuple

from .bagrec import DEFAULT_COMMIT_PERIOD
from .cli import BadInput, die_with_parent, EXIT_FAILURE, EXIT_OK, Parser, run
from .paths import use_package_dds_profile

PROG = 'record_bag'
STORAGES = ('sqlite3', 'mcap')
# messages per topic: reliable KEEP_LAST drops the oldest beyond the depth, so the queue must
# hold every message while a commit (fsync) or a busy CPU stalls the writer (10 s at 100 Hz)
QOS_DEPTH = 1000
DISCOVERY_PERIOD = 0.1  # seconds between polls of the ROS graph for the requested topics
READY_LINE = 'record_bag: ready'  # printed (stdout) once every topic to wait for is subscribed
DISCOVERY_WARN_AFTER = 5.0  # seconds: warn once about a topic that has no publisher yet
SPIN_PERIOD = 0.05  # seconds: longest wait before a stop request or the deadline is seen

USAGE = """\
record_bag -o BAG [--storage sqlite3|mcap] [--duration S] [--commit-period S]
                  [--split-seconds S] [--split-size MB] [--wait-for TOPIC...]
                  [--ready-file PATH] TOPIC[:TYPE]... [--ros-args ...]"""

DESCRIPTION = """\
Record TOPICs (relative names are resolved against the node's namespace) to the rosbag2 bag
folder BAG, written in place and committed every --commit-period seconds, so that a killed
recorder loses at most that period (recover such a bag with reindex_bag BAG). A topic given as
TOPIC:TYPE (e.g. /joint_states:sensor_msgs/msg/JointState) is subscribed at once, before its
publishers exist; the others' types are discovered from their publishers. Prints
'record_bag: ready' (and creates --ready-file) once every typed topic is subscribed and every
--wait-for topic has a matched publisher. Stops on SIGINT, SIGTERM, SIGHUP or after --duration
seconds, always closing the bag with its metadata.yaml, and prints the messages received and
written per topic. Refuses an existing BAG. Exit 0 on success, 2 on bad usage, 1 on failure."""


def build_parser() -> Parser:
    """Return the command-line parser of ``record_bag``."""
    parser = Parser(prog=PROG, usage=USAGE, description=DESCRIPTION)
    parser.add_argument('-o', '--output', required=True, metavar='BAG',
                        help='bag folder to create (must not exist)')
    parser.add_argument('--storage', choices=STORAGES, default='sqlite3',
                        help='storage plugin (default: sqlite3)')
    parser.add_argument('--duration', type=float, default=None, metavar='S',
                        help='stop after S seconds (default: run until SIGINT or SIGTERM)')
    parser.add_argument('--commit-period', type=float, default=DEFAULT_COMMIT_PERIOD,
                        metavar='S', help='seconds between commits to disk: a SIGKILL loses at '
                        'most this (default: %(default)s)')
    parser.add_argument('--split-seconds', type=float, default=None, metavar='S',
                        help='start a new storage file every S seconds of log time')
    parser.add_argument('--split-size', type=float, default=None, metavar='MB',
                        help='start a new storage file once one holds MB megabytes (checked at '
                        'each commit)')
    parser.add_argument('--wait-for', nargs='+', default=[], metavar='TOPIC',
                        help='report ready only once these topics (recorded too) have a '
                        'publisher matched to the recorder')
    parser.add_argument('--ready-file', default=None, metavar='PATH',
                        help='create PATH when ready (see above)')
    parser.add_argument('topics', nargs='*', metavar='TOPIC[:TYPE]', help='topics to record')
    return parser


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
    The bag being recorded, a :class:`~manip_observer.bagrec.RecordingBag`.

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
            :class:`~manip_observer.bagrec.RecordingBag`
        :raises manip_observer.bagio.BagError: when the bag cannot be created
        """
        from .bagrec import RecordingBag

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
        from .bagio import BagError, typestore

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


def _make_node_class():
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
            def on_message(data: bytes):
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


def _announce_ready(ready_file: Optional[str]) -> None:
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


def _main(argv: Optional[Sequence[str]]) -> int:
    from rclpy.utilities import remove_ros_args

    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(remove_ros_args([PROG] + argv)[1:])
    if args.duration is not None and not args.duration > 0:
        raise BadInput(f'--duration {args.duration}: must be a positive number of seconds')
    bag = Path(args.output)
    if bag.exists() or bag.is_symlink():
        raise BadInput(f'{bag}: already exists; record_bag writes new bags only')
    for name, value in (('--commit-period', args.commit_period),
                        ('--split-seconds', args.split_seconds),
                        ('--split-size', args.split_size)):
        if value is not None and not value > 0:
            raise BadInput(f'{name} {value}: must be a positive number')
    topics = [split_topic(arg) for arg in args.topics + args.wait_for]
    if not topics:
        raise BadInput('no TOPIC given (nothing to record)')
    for topic, msgtype in topics:
        if msgtype is not None:
            try:
                message_class(msgtype)
            except KeyError as exc:
                raise BadInput(f'{topic}:{exc.args[0]}') from None
    wait_for = [split_topic(arg)[0] for arg in args.wait_for]

    stop = {'signal': None}

    def request_stop(signum, _frame):
        stop['signal'] = signum

    # Our own handlers, installed before rclpy so that SIGINT and SIGTERM only ask the loop to
    # stop; the bag is then closed in order rather than from inside a signal handler.
    signal.signal(signal.SIGINT, request_stop)
    signal.signal(signal.SIGTERM, request_stop)
    signal.signal(signal.SIGHUP, request_stop)  # a closed terminal: close the bag as well
    die_with_parent()  # under launch.sh: SIGTERM (close the bag) when launch.sh dies

    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.signals import SignalHandlerOptions

    context = rclpy.context.Context()
    use_package_dds_profile()  # before rclpy.init: FastDDS reads it then
    rclpy.init(args=['record_bag'] + argv, context=context,
               signal_handler_options=SignalHandlerOptions.NO)
    node = None
    sink = None
    try:
        from .bagio import BagError
        try:
            sink = BagSink(bag, args.storage, commit_period=args.commit_period,
                           split_seconds=args.split_seconds, split_size_mb=args.split_size)
        except BagError as exc:  # the message names the bag and the problem
            raise BadInput(str(exc)) from None
        try:
            node = _make_node_class()(topics, sink, wait_for=wait_for, context=context)
        except KeyError as exc:  # a given type without a definition
            raise BadInput(str(exc.args[0])) from None
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        start = time.monotonic()
        deadline = None if args.duration is None else start + args.duration
        announced = False
        while stop['signal'] is None and context.ok():
            if deadline is not None and time.monotonic() >= deadline:
                break
            if node.ready and not announced:
                announced = True
                _announce_ready(args.ready_file)
            executor.spin_once(timeout_sec=SPIN_PERIOD)
            sink.tick()
        elapsed = time.monotonic() - start
        node.close()
        reason = ('duration' if stop['signal'] is None
                  else signal.Signals(stop['signal']).name)
        total = sum(node.written.values())
        sys.stdout.write(f'{PROG}: {bag} ({args.storage}): {total} messages in {elapsed:.1f} s,'
                         f' stopped by {reason}\n{node.report()}\n')
        sys.stdout.flush()
        missing = [t for t in node.topics if t not in node.types]
        if missing:
            sys.stderr.write(f'{PROG}: warning: nothing recorded on {", ".join(missing)}\n')
        return EXIT_OK
    except BaseException:
        if node is not None and not node.closed and sink is not None:
            try:
                node.close()  # keep what was recorded: metadata.yaml is written either way
            except Exception:  # noqa: B902 - already failing; report the first error
                pass
        elif node is None and sink is not None:
            sink.writer.abort()  # nothing recorded: no bag is left behind
        raise
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown(context=context)


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Run ``record_bag``; return its exit code (0 ok, 2 bad usage, 1 failure)."""
    code = run(PROG, _main, argv)
    return EXIT_FAILURE if code not in (0, 1, 2) else code


if __name__ == '__main__':
    sys.exit(main())
