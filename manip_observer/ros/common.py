"""
ROS-side helpers shared by the nodes: parameters, the arm model, JointState and time.

The math lives in the rest of the package and never imports rclpy; this module is the thin
layer between it and ROS: typed parameters with descriptors (and the ``--help`` text made from
the same table), the :class:`~manip_observer.core.model.ArmModel` built from the shared parameters,
stamps as float seconds, and the common ``main()`` of every node.
"""

import array
import faulthandler
import os
import signal
import sys
from typing import Any, Callable, Dict, List, NamedTuple, Optional, Sequence

from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
import rclpy
from rclpy.exceptions import (InvalidParameterTypeException, ParameterException,
                              ParameterUninitializedException)
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from .executor import LeanExecutor
from ..bag.bagfile import stamp_to_ns
from ..bag.cdr import decode_float64_multi_array, decode_joint_state
from ..config.params import ConfigError, load_arm
from ..config.paths import use_package_dds_profile
from ..config.tables import check, GUARDS, Param, ParamError, SHARED
from ..core.clock import ns_to_seconds
from ..core.model import ArmModel, ModelError
from ..exits import BadInput, die_with_parent, EXIT_BAD_INPUT, EXIT_OK, first_line, run
from ..runtime.pipeline import Guards


#: depth of every publisher and subscription (the ros2/examples default)
QOS_DEPTH = 10

#: ns, where a lockstep run's simulated time starts (a zero stamp is refused downstream);
#: its first sample is one sample period later
LOCKSTEP_ORIGIN_NS = 1_000_000_000


#: s between two /diagnostics statuses of a node
DIAGNOSTICS_PERIOD = 1.0


#: an achieved rate below this share of the nominal one is a WARN
RATE_WARN_SHARE = 0.9


#: diagnostic levels as ints (the message field is a byte)
OK, WARN, ERROR = (ord(x) for x in (DiagnosticStatus.OK, DiagnosticStatus.WARN,
                                    DiagnosticStatus.ERROR))
#: the parameter types of the tables as rclpy's
ROS_TYPES = {
    'bool': Parameter.Type.BOOL,
    'integer': Parameter.Type.INTEGER,
    'double': Parameter.Type.DOUBLE,
    'string': Parameter.Type.STRING,
    'double[]': Parameter.Type.DOUBLE_ARRAY,
    'string[]': Parameter.Type.STRING_ARRAY,
    'integer[]': Parameter.Type.INTEGER_ARRAY,
}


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


def descriptor(param: Param) -> ParameterDescriptor:
    """Return the ParameterDescriptor of a table's parameter (range and choices included)."""
    desc = ParameterDescriptor(description=param.description, read_only=param.read_only)
    if param.low is not None and param.high is not None:
        if param.kind == 'double':
            desc.floating_point_range = [FloatingPointRange(
                from_value=float(param.low), to_value=float(param.high), step=0.0)]
        elif param.kind == 'integer':
            desc.integer_range = [IntegerRange(
                from_value=int(param.low), to_value=int(param.high), step=1)]
    if param.choices:
        desc.additional_constraints = f'one of: {", ".join(param.choices)}'
    return desc


def declare_guard_values(node: Node, arm: ArmModel) -> Dict[str, Any]:
    """
    Declare :data:`~manip_observer.config.tables.GUARDS` and return their values by name.

    :param node: the node
    :param arm: the model (``max_velocity`` defaults to its URDF velocity limits)
    """
    spec = {s.name: s for s in GUARDS}
    defaults = {'max_velocity': arm.velocity_limit.tolist()}
    return {name: declare(node, spec[name], defaults.get(name)) for name in spec}


def declare_guards(node: Node, arm: ArmModel, noise_stddev: float, **extra: Any) -> Guards:
    """
    Declare :data:`~manip_observer.config.tables.GUARDS`; return the pipeline's guards of them.

    :param node: the node
    :param arm: the model (``max_velocity`` defaults to its URDF velocity limits)
    :param noise_stddev: rad, the sensor's sigma
    :param extra: further :class:`~manip_observer.runtime.pipeline.Guards` fields (e.g. time-outs)
    """
    return Guards(noise_stddev=noise_stddev, **declare_guard_values(node, arm), **extra)


def declare(node: Node, spec: Param, default: Any = None) -> Any:
    """
    Declare one parameter with its descriptor and return its value (None when unset).

    A parameter the node has already declared (a managed node configured again) is read.

    :param node: the node
    :param spec: the parameter
    :param default: overrides ``spec.default`` (e.g. a default worked out from the arm)
    :raises ParamError: on a value of the wrong type or out of range
    """
    value = spec.default if default is None else default
    if isinstance(value, (list, tuple)):
        value = list(value)
        if spec.kind == 'double[]':
            value = [float(v) for v in value]
        if not value:
            value = None  # an empty list would be typed as a byte array
    elif spec.kind == 'double' and value is not None:
        value = float(value)
    try:
        if not node.has_parameter(spec.name):
            node.declare_parameter(spec.name, ROS_TYPES[spec.kind] if value is None else value,
                                   descriptor(spec))
        result = node.get_parameter(spec.name).value
    except ParameterUninitializedException:
        return None
    except InvalidParameterTypeException:
        kind = spec.kind
        hint = ' (write 1.0, not 1)' if 'double' in kind else ''
        raise ParamError(f'parameter {spec.name}: expected a {kind} value{hint}') from None
    except ParameterException as exc:
        raise ParamError(f'parameter {spec.name}: {first_line(exc)}') from None
    if isinstance(result, (list, tuple, array.array)):
        result = list(result)
    if spec.choices:
        check(spec, result)
    return result


def declare_shared(node: Node, name: str) -> Any:
    """
    Declare one of :data:`~manip_observer.config.tables.SHARED` by name and return its value.

    :param node: the node
    :param name: the parameter's name, e.g. ``sample_period``
    :raises ParamError: on a value of the wrong type or out of range
    """
    spec = {s.name: s for s in SHARED}[name]
    return declare(node, spec)


def load_arm_from_params(node: Node, use_model_params: bool = True,
                         description: str = '') -> ArmModel:
    """
    Declare the shared parameters and build the arm model from them.

    :param node: the node
    :param use_model_params: apply ``model_params`` (declared either way)
    :param description: URDF text used instead of ``urdf_path``'s file (a robot_description)
    :raises ModelError: on an unusable URDF, joint list, rotor inertia or model file (one line)
    """
    joints = declare(node, SHARED[0])
    urdf_path = declare(node, SHARED[1])
    rotor_inertia = declare(node, SHARED[2])
    model_params = declare_shared(node, 'model_params') or ''
    return load_arm(urdf_path or '', joints or None, rotor_inertia,
                    model_params if use_model_params else '', description)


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


def _sighup_stops(_signum, _frame) -> None:
    # a closed terminal stops a node as SIGTERM does: through rclpy's own handler
    os.kill(os.getpid(), signal.SIGTERM)


def usage(prog: str, summary: str, specs: Sequence[Param]) -> str:
    """
    Return the ``--help`` text of a node: what it does and every parameter.

    :param prog: the executable's name
    :param summary: what the node does, a few lines
    :param specs: its parameters, shared ones included
    """
    lines = [f'usage: {prog} [-h] [--ros-args [-p NAME:=VALUE ...] [--params-file FILE]]', '',
             summary.strip(), '', 'parameters:']
    lines += [spec.help_line() for spec in specs]
    return '\n'.join(lines) + '\n'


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

    rclpy's own handlers (installed by ``rclpy.init``, chained to these) shut the context down
    from a thread of their own, which ends ``spin``. Python's default SIGINT handler raised a
    KeyboardInterrupt on top of that, at the main thread's next bytecode: often only once the
    teardown (``destroy_node``, ``try_shutdown``) had begun, which it then broke off (exit 130,
    or pybind11's "Unable to convert call argument" from inside rclpy). Installed before
    ``rclpy.init``, these leave the stop to rclpy alone; a signal that comes before rclpy's
    handlers are in place is seen in :attr:`received`.
    """

    def __init__(self):
        """Install the handlers (main thread only)."""
        self.received: List[int] = []
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, self._note)

    def _note(self, signum, _frame) -> None:
        self.received.append(signum)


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
    try:
        use_package_dds_profile()  # before rclpy.init: FastDDS reads it then
        rclpy.init(args=[prog] + ros_args)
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
                if not rclpy.ok():
                    return EXIT_OK
                raise
            except ValueError as exc:
                if not rclpy.ok():
                    return EXIT_OK
                raise BadInput(str(exc)) from None
            except Exception as exc:  # noqa: B902 - e.g. RCLError on an unreadable params file
                if not rclpy.ok():
                    return EXIT_OK  # a stop signal while starting shut the context down
                if type(exc).__name__ == 'RCLError':
                    raise BadInput(first_line(exc)) from None
                raise
        if not rclpy.ok():
            return EXIT_OK  # a stop signal while starting: no executor on a dead context
        if connect is not None:
            connect(nodes)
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


__all__ = ['ERROR', 'EXECUTORS', 'EXIT_BAD_INPUT', 'Health', 'OK', 'QOS_DEPTH', 'ParamError',
           'WARN', 'die_with_parent',
           'declare_guard_values', 'declare_guards', 'declare', 'declare_shared',
           'load_arm_from_params', 'log_final',
           'ns_to_seconds', 'stamp_to_ns', 'stamp_to_seconds', 'ns_to_stamp', 'now_ns',
           'joint_state', 'raw_subscription', 'read_float64_array', 'read_joint_state',
           'ReceivedJointState', 'usage', 'make_executor', 'run_node', 'run_nodes', 'StopSignals',
           'stream_qos']
