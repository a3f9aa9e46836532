"""
The ``main()`` of every node: nodes built in one process, spun until a stop signal.

The package's exit codes (0 ok, 2 bad input, 1 failure), the executors to spin on, and a
teardown that cannot hang the process.
"""

import faulthandler
import os
import signal
import sys
from typing import Callable, List, Optional, Sequence

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.signals import install_signal_handlers, SignalHandlerOptions

from .executor import LeanExecutor
from .parameters import usage
from ..config.params import ConfigError
from ..config.paths import use_package_dds_profile
from ..config.tables import Param, ParamError
from ..core.model import ModelError
from ..exits import BadInput, die_with_parent, EXIT_OK, first_line, run


def _sighup_stops(_signum, _frame) -> None:
    # a closed terminal stops a node as SIGTERM does: through rclpy's own handler
    os.kill(os.getpid(), signal.SIGTERM)


#: the executors a process of nodes can spin on (``run_composed --executor``)
EXECUTORS = ('lean', 'single', 'multi', 'events')


def make_executor(kind: str):
    """
    Return a new executor of ``kind`` (one of :data:`EXECUTORS`) on the default context.

    ``lean`` is the package's :class:`~manip_observer.ros.executor.LeanExecutor` (one
    thread, one wait per wake-up: the nodes' default), ``single`` rclpy's
    SingleThreadedExecutor (what ``rclpy.spin`` uses), ``multi`` its
    MultiThreadedExecutor (a thread per core; the callbacks of a node's default group still
    run one at a time) and ``events`` Jazzy's ``rclpy.experimental.EventsExecutor`` (for
    measurements only: in rclpy 7.1.6 its spin outlives a context shut down by a stop signal,
    so the process needs SIGKILL).

    :param kind: the executor's name
    :raises BadInput: on an unknown name
    """
    from rclpy.executors import MultiThreadedExecutor, SingleThreadedExecutor
    if kind == 'lean':
        return LeanExecutor()
    if kind == 'single':
        return SingleThreadedExecutor()
    if kind == 'multi':
        return MultiThreadedExecutor()
    if kind == 'events':
        from rclpy.experimental import EventsExecutor
        return EventsExecutor()
    raise BadInput(f'--executor {kind}: not one of {", ".join(EXECUTORS)}')


class StopSignals:
    """
    Python-level SIGINT and SIGTERM handlers that only note the signal.

    rclpy's own handlers shut the context down from a thread of their own, which ends
    ``spin``; they are installed only once the nodes are built (:func:`run_nodes`). During the
    start-up these note a stop signal, and the process stops once the nodes are built: rclpy's
    handlers then would shut the context down while the main thread creates entities on it, a
    race inside the middleware (a segfault on a loaded machine). Python's default SIGINT
    handler raised a KeyboardInterrupt at the main thread's next bytecode: often only once the
    teardown (``destroy_node``, ``try_shutdown``) had begun, which it then broke off (exit 130,
    or pybind11's "Unable to convert call argument" from inside rclpy). rclpy's handlers chain
    to these.
    """

    #: the stop signals noted in this process
    received: List[int] = []

    def __init__(self):
        """Install the handlers (main thread only)."""
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, self._note)

    @staticmethod
    def _note(signum, _frame) -> None:
        StopSignals.received.append(signum)

    @staticmethod
    def noted() -> bool:
        """Return whether a stop signal has come (a start-up's long waits end on it)."""
        return bool(StopSignals.received)


def run_node(prog: str, node_factory: Callable[[], Node], summary: str,
             specs: Sequence[Param], args: Optional[List[str]] = None) -> int:
    """
    Run a node the Jazzy way with the package's exit codes (0 ok, 2 bad input, 1 failure).

    ``-h``/``--help`` before ``--ros-args`` prints the usage and returns 0; any other
    argument outside ``--ros-args`` is bad usage. A bad parameter or URDF gives one line on
    stderr and exit 2. SIGINT, SIGTERM and SIGHUP stop the node: exit 0. SIGUSR1 writes every
    thread's traceback to stderr, and the node runs on.

    :param prog: the executable's name, the prefix of every message
    :param node_factory: builds the node (after ``rclpy.init``)
    :param summary: what the node does, for ``--help``
    :param specs: its parameters, for ``--help``
    :param args: the command line without the program name; default ``sys.argv[1:]``
    """
    argv = list(sys.argv[1:] if args is None else args)
    return run(prog, lambda a: run_nodes(prog, [node_factory], usage(prog, summary, specs), a),
               argv, bad_input=(ModelError, ConfigError, ParamError))


#: s a node's teardown (executor, nodes, context) may take after its spin ended; below
#: launch.sh's NODE_STOP_WAIT (5 s), so that the tracebacks reach the node's log
TEARDOWN_TIMEOUT = 4.0


def run_nodes(prog: str, factories: Sequence[Callable[[], Node]], help_text: str,
              argv: List[str], executor: str = 'lean',
              own_args: Optional[Callable[[List[str]], None]] = None,
              connect: Optional[Callable[[List[Node]], None]] = None) -> int:
    """
    Build nodes in one process and spin them on one executor until a stop signal.

    The body of :func:`run_node` and of ``run_composed``; meant to run inside
    :func:`~manip_observer.exits.run` (which turns the exceptions into exit codes).

    :param prog: the executable's name, the prefix of every message
    :param factories: build the nodes, in this order (after ``rclpy.init``)
    :param help_text: printed for ``-h``/``--help``
    :param argv: the command line without the program name
    :param executor: one of :data:`EXECUTORS`
    :param own_args: takes the arguments before ``--ros-args`` (none allowed when None)
    :param connect: called with the nodes once all are built, before they spin
    :raises BadInput: on bad usage, a bad ROS argument, parameter file or parameter value
    """
    own = argv[:argv.index('--ros-args')] if '--ros-args' in argv else argv
    own = [a for a in own if a != '--']
    if '-h' in own or '--help' in own:
        sys.stdout.write(help_text)
        return EXIT_OK
    if own_args is not None:
        own_args(own)
    elif own:
        raise BadInput(f'unrecognized arguments: {" ".join(own)} (see --help)')
    ros_args = argv[argv.index('--ros-args'):] if '--ros-args' in argv else []
    stops = StopSignals()  # before rclpy.init, which chains its handlers to these
    # SIGUSR1 writes every thread's traceback to stderr and the node runs on: a node that
    # hangs anywhere (start-up, spin, teardown) can say where (faulthandler's handler is C's,
    # so it answers while the main thread waits inside rcl)
    faulthandler.register(signal.SIGUSR1, all_threads=True, chain=False)
    # a crash (SIGSEGV, SIGABRT, ...) writes every thread's traceback to stderr
    faulthandler.enable(all_threads=True)
    try:
        use_package_dds_profile()  # before rclpy.init: FastDDS reads it then
        # rclpy's signal handlers once the nodes are built (StopSignals)
        rclpy.init(args=[prog] + ros_args, signal_handler_options=SignalHandlerOptions.NO)
    except Exception as exc:  # noqa: B902 - rcl raises RCLError on bad --ros-args
        raise BadInput(f'bad ROS arguments ({first_line(exc)})') from None
    signal.signal(signal.SIGHUP, _sighup_stops)
    die_with_parent()
    nodes: List[Node] = []
    spinner = None
    try:
        if stops.received:
            return EXIT_OK  # stopped before rclpy's handlers were in place
        for factory in factories:
            try:
                nodes.append(factory())
            except (ModelError, ConfigError, ParamError, BadInput):
                if stops.received or not rclpy.ok():
                    return EXIT_OK
                raise
            except ValueError as exc:
                if stops.received or not rclpy.ok():
                    return EXIT_OK
                raise BadInput(str(exc)) from None
            except Exception as exc:  # noqa: B902 - e.g. RCLError on an unreadable params file
                if stops.received or not rclpy.ok():
                    return EXIT_OK  # a stop signal while starting shut the context down
                if type(exc).__name__ == 'RCLError':
                    raise BadInput(first_line(exc)) from None
                raise
        if connect is not None:
            connect(nodes)
        install_signal_handlers(SignalHandlerOptions.ALL)
        if stops.received or not rclpy.ok():
            return EXIT_OK  # a stop signal while starting: the nodes torn down, no spin
        try:
            spinner = make_executor(executor)
            for node in nodes:
                spinner.add_node(node)
            spinner.spin()
        except ExternalShutdownException:
            pass
        except Exception:  # noqa: B902 - a stop signal before spin leaves a dead context
            if rclpy.ok():
                raise
    finally:
        # a teardown that hangs (seen once: sim_arm_node after its final log line, a DDS
        # shutdown hang) must not leave the process running: after TEARDOWN_TIMEOUT every
        # thread's traceback goes to stderr and the process exits 1 (faulthandler's watchdog
        # runs without the GIL, so a call that holds it cannot stop it)
        faulthandler.dump_traceback_later(TEARDOWN_TIMEOUT, exit=True)
        try:
            if spinner is not None:
                spinner.shutdown()
            for node in reversed(nodes):
                node.destroy_node()
            rclpy.try_shutdown()
        finally:
            faulthandler.cancel_dump_traceback_later()
    # the watchdog again for the interpreter's own exit, where the middleware's participant is
    # finalized: a hang there (seen once, after a node's closing line) then ends the process
    # within TEARDOWN_TIMEOUT with every thread's traceback instead of waiting for SIGTERM;
    # a normal exit takes the watchdog thread with it
    faulthandler.dump_traceback_later(TEARDOWN_TIMEOUT, exit=True)
    return EXIT_OK


__all__ = ['EXECUTORS', 'StopSignals', 'TEARDOWN_TIMEOUT', 'make_executor', 'run_node',
           'run_nodes']
