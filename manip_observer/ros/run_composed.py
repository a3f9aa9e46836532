"""
The simulated arm, the observer and the controller in one process, on one executor.

The same node classes as ``sim_arm_node``, ``observer_node`` and ``controller_node``, built
in that process with one ``--ros-args`` (one ``--params-file``, node-qualified ``-p
observer:key:=value`` overrides) and spun together on one executor: their messages go through
the middleware still (the topics and the graph are those of the separate nodes: a recorder or
a probe in another process sees them), but without a process switch between the nodes. A stop
signal (SIGINT, SIGTERM, SIGHUP) stops them all (exit 0). With ``--no-sim`` (a real arm) it
refuses the shipped PUMA URDF (exit 2) unless ``--allow-shipped-urdf``.

With ``--handoff memory`` the observer hands each estimate to the controller in the process
(:meth:`ControllerNode.take_estimates_in_memory`) as it publishes it: the controller's command
follows within the observer's callback, one middleware hop and one executor wake-up sooner.
The estimates are still published (a recorder sees them); the controller no longer subscribes
to them. Single-threaded executors only (the controller's own callbacks and the handed-over
estimate must not run at once).
"""

from typing import Callable, List, Optional

from rclpy.node import Node
import yaml

from . import controller_node, observer_node, sim_arm_node
from .run import EXECUTORS, run_nodes
from ..config.params import ConfigError, is_shipped_urdf
from ..config.ros_args import parameter, parse_ros_args
from ..config.tables import ParamError
from ..core.model import ModelError
from ..exits import BadInput, EXIT_OK, Parser, run

PROG = 'run_composed'


#: the executor of the composed process: the nodes' own (docs/performance.md)
DEFAULT_EXECUTOR = 'lean'
#: how the estimates reach the controller: by default in memory on a single-threaded
#: executor (a command 0.2 ms sooner at the median, 0.4 ms at the 99th percentile than over the
#: topic, docs/performance.md), over the topic on the others
HANDOFFS = ('topic', 'memory')
#: the executors that run one callback at a time, which the memory handoff needs
SINGLE_THREADED = ('lean', 'single')


#: (module, node class) in the order they are built: the arm last, as launch.sh starts it
NODES = ((observer_node, observer_node.ObserverNode),
         (controller_node, controller_node.ControllerNode),
         (sim_arm_node, sim_arm_node.SimArmNode))
SUMMARY = f"""\
Run the nodes sim_arm, observer and controller in one process on one executor (the same
nodes, parameters and topics as sim_arm_node, observer_node and controller_node).

options:
  -h, --help         this text
  --executor E       {' | '.join(EXECUTORS)}: the package's LeanExecutor (one thread, one
                     wait per wake-up), rclpy's SingleThreadedExecutor,
                     MultiThreadedExecutor or the experimental EventsExecutor (default
                     {DEFAULT_EXECUTOR}; events is for measurements only: with rclpy 7.1.6
                     it does not stop on a signal, the process needs SIGKILL)
  --no-sim           observer and controller only (against a real arm's joint_states);
                     refuses the shipped PUMA URDF (urdf_path ''): write a parameter file
                     for your arm with configure_arm --urdf FILE -o FILE
  --allow-shipped-urdf
                     with --no-sim: accept the shipped URDF (a simulated PUMA run apart)
  --handoff H        topic | memory: the estimates reach the controller over the topic, or
                     in the process as the observer publishes them (lean and single
                     executors only; default memory on those, topic on the others)"""


def help_text() -> str:
    """Return the ``--help`` text: the options, then each node's parameters."""
    lines = [f'usage: {PROG} [-h] [--executor E] [--no-sim [--allow-shipped-urdf]] '
             '[--handoff H] [--ros-args [-p NODE:NAME:=VALUE ...] [--params-file FILE]]', '',
             SUMMARY, '']
    for module, _ in NODES:
        lines += [f'parameters of {module.PROG} (as in its -h):']
        lines += [spec.help_line() for spec in module.PARAMS]
        lines += ['']
    return '\n'.join(lines)


def parse_own(own: List[str]):
    """
    Parse the options before ``--ros-args``.

    :param own: the arguments
    :raises SystemExit: 2 with one line on stderr on bad usage
    """
    parser = Parser(prog=PROG, add_help=False)
    parser.add_argument('--executor', choices=EXECUTORS, default=DEFAULT_EXECUTOR)
    parser.add_argument('--no-sim', action='store_true')
    parser.add_argument('--allow-shipped-urdf', action='store_true')
    parser.add_argument('--handoff', choices=HANDOFFS, default=None)
    options = parser.parse_args(own)
    if options.handoff is None:
        options.handoff = 'memory' if options.executor in SINGLE_THREADED else 'topic'
    if options.handoff == 'memory' and options.executor not in SINGLE_THREADED:
        parser.error(f'--handoff memory: a single-threaded executor only '
                     f'({" or ".join(SINGLE_THREADED)}), not {options.executor}')
    if options.allow_shipped_urdf and not options.no_sim:
        parser.error('--allow-shipped-urdf: with --no-sim only')
    return options


#: why ``--no-sim`` refuses the shipped URDF: a real arm driven with the PUMA's model
SHIPPED_REFUSAL = ("--no-sim: urdf_path is the shipped PUMA-560 URDF, not your arm's; write a "
                   'parameter file for your arm with configure_arm --urdf FILE -o FILE (or '
                   '--allow-shipped-urdf for a simulated PUMA)')


def refuse_shipped_urdf(ros_args: List[str]) -> None:
    """
    Refuse the shipped URDF on a real arm: the observer's ``urdf_path`` '' or the PUMA's.

    Read from the ROS arguments as rcl ranks them (:mod:`manip_observer.config.ros_args`),
    before any node is built. Arguments it cannot read are left to rcl, which refuses them.

    :raises BadInput: with :data:`SHIPPED_REFUSAL`
    """
    try:
        urdf = parameter(parse_ros_args(ros_args), 'observer', 'urdf_path', '')
    except (OSError, ValueError, yaml.YAMLError):
        return
    if is_shipped_urdf(str(urdf or '')):
        raise BadInput(SHIPPED_REFUSAL)


def hand_over_in_memory(nodes: List[Node]) -> None:
    """Connect the observer's estimates to the controller in the process."""
    observer = next(n for n in nodes if isinstance(n, observer_node.ObserverNode))
    controller = next(n for n in nodes if isinstance(n, controller_node.ControllerNode))
    observer.estimate_sinks.append(controller.take_estimates_in_memory())


def factories(no_sim: bool) -> List[Callable[[], Node]]:
    """Return the node classes to build, the sim arm left out with ``no_sim``."""
    return [cls for module, cls in NODES if not (no_sim and module is sim_arm_node)]


def main(args: Optional[List[str]] = None) -> int:
    """Run the composed process; ``args`` is the command line without the program name."""
    import sys
    argv = list(sys.argv[1:] if args is None else args)

    def _main(argv: List[str]) -> int:
        own = argv[:argv.index('--ros-args')] if '--ros-args' in argv else argv
        own = [a for a in own if a != '--']
        if '-h' in own or '--help' in own:
            sys.stdout.write(help_text())
            return EXIT_OK
        options = parse_own(own)
        if options.no_sim and not options.allow_shipped_urdf:
            refuse_shipped_urdf(argv[argv.index('--ros-args'):] if '--ros-args' in argv else [])
        connect = hand_over_in_memory if options.handoff == 'memory' else None
        return run_nodes(PROG, factories(options.no_sim), help_text(), argv,
                         executor=options.executor, own_args=lambda _own: None,
                         connect=connect)

    return run(PROG, _main, argv, bad_input=(ModelError, ConfigError, ParamError, BadInput))


if __name__ == '__main__':
    import sys
    sys.exit(main())
