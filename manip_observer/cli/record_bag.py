"""``record_bag``: the command line of the recorder (:mod:`manip_observer.ros.recorder`)."""

from pathlib import Path
import signal
import sys
import time
from typing import Optional, Sequence

from ..bag.bagfile import BagError
from ..bag.recording import DEFAULT_COMMIT_PERIOD
from ..config.paths import use_package_dds_profile
from ..exits import BadInput, die_with_parent, EXIT_FAILURE, EXIT_OK, Parser, run
from ..ros.executor import LeanExecutor
from ..ros.recorder import (announce_ready, BagSink, BATCH_PERIOD, make_recorder_class,
                            message_class, PROG, SPIN_PERIOD, split_topic)

STORAGES = ('sqlite3', 'mcap')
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
    from rclpy.signals import SignalHandlerOptions

    context = rclpy.context.Context()
    use_package_dds_profile()  # before rclpy.init: FastDDS reads it then
    rclpy.init(args=['record_bag'] + argv, context=context,
               signal_handler_options=SignalHandlerOptions.NO)
    node = None
    sink = None
    try:
        try:
            sink = BagSink(bag, args.storage, commit_period=args.commit_period,
                           split_seconds=args.split_seconds, split_size_mb=args.split_size)
        except BagError as exc:  # the message names the bag and the problem
            raise BadInput(str(exc)) from None
        try:
            node = make_recorder_class()(topics, sink, wait_for=wait_for, context=context)
        except KeyError as exc:  # a given type without a definition
            raise BadInput(str(exc.args[0])) from None
        executor = LeanExecutor(context=context, drain=True)   # every queued message at once
        executor.add_node(node)
        start = time.monotonic()
        deadline = None if args.duration is None else start + args.duration
        announced = False
        while stop['signal'] is None and context.ok():
            if deadline is not None and time.monotonic() >= deadline:
                break
            if node.ready and not announced:
                announced = True
                announce_ready(args.ready_file)
            woke = time.monotonic()
            # never past the deadline: the bag holds what arrived within --duration
            until = woke + SPIN_PERIOD if deadline is None else min(woke + SPIN_PERIOD, deadline)
            executor.spin_once(timeout_sec=max(0.0, until - woke))
            sink.tick()
            if node.batched:
                batch_end = woke + BATCH_PERIOD
                if deadline is not None:
                    batch_end = min(batch_end, deadline)
                time.sleep(max(0.0, batch_end - time.monotonic()))
        if context.ok():
            # what arrived since the last batch is in the subscriptions' queues: take it
            executor.spin_once(timeout_sec=0.0)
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
