"""
What the package's managed (lifecycle) nodes share: :class:`ManagedNode`.

Configure builds what the node's parameters say (the entities it creates are destroyed by
cleanup, or at once when configure fails); ``autostart`` goes to active from the constructor,
which raises a configure error as a plain node's constructor would (one line, exit 2). The URDF
may come as text: the ``robot_description`` parameter, or the latched ``/robot_description``
topic (``robot_description_topic``), whose latest message configure reads; with ``autostart``
such a node configures and activates once the first message has arrived. With neither and no
``urdf_path``, configure waits up to ``robot_description_wait`` s for that topic, as
robot_state_publisher publishes it, and takes it as the arm; nothing by then: the shipped PUMA,
with a WARN.

rclpy's ``~/change_state`` raises out of the executor on a transition the present state does
not have (``activate`` while unconfigured): the node would die of an operator's typo. Here the
request is refused and logged, and the node goes on in its state.
"""

import time
from typing import Dict, List, Optional

from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerGuardCondition
from std_msgs.msg import String

from .parameters import declare
from .run import StopSignals
from ..config.tables import AUTOSTART, DESCRIPTION, SHARED
from ..core.model import ModelError
from ..exits import first_line

#: s: the longest single wait for /robot_description while a process starts (a noted stop
#: signal is seen within it)
STOP_POLL = 0.1
#: robot_state_publisher's robot_description: latched (transient local), reliable, depth 1
DESCRIPTION_QOS = QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL,
                             reliability=ReliabilityPolicy.RELIABLE)

#: the kinds of entity a node creates, with the method that destroys one
_KINDS = (('publishers', 'destroy_publisher'), ('subscriptions', 'destroy_subscription'),
          ('timers', 'destroy_timer'), ('services', 'destroy_service'),
          ('clients', 'destroy_client'))


def entities(node: Node, but: Optional[Dict[str, List]] = None) -> Dict[str, List]:
    """
    Return the node's publishers, subscriptions, timers, services and clients by kind.

    :param node: the node
    :param but: leave out these (e.g. what the node had before configure)
    """
    out = {}
    for kind, _ in _KINDS:
        skip = {id(e) for e in (but or {}).get(kind, [])}
        out[kind] = [e for e in getattr(node, kind) if id(e) not in skip]
    return out


def destroy_entities(node: Node, found: Dict[str, List]) -> None:
    """
    Destroy the entities of :func:`entities` (cleanup, a configure that failed).

    :param node: the node that created them
    :param found: by kind
    """
    for kind, destroy in _KINDS:
        for entity in found.get(kind, []):
            getattr(node, destroy)(entity)


def lifecycle_service(node) -> None:
    """
    Make the managed node's ``~/change_state`` refuse an impossible transition in one line.

    :param node: a ``rclpy.lifecycle.LifecycleNode``
    """
    service = node._service_change_state
    answer = service.callback

    def change_state(request, response):
        try:
            return answer(request, response)
        except _rclpy.RCLError:
            state = node._state_machine.current_state[1]
            what = request.transition.label or f'transition {request.transition.id}'
            node.get_logger().warn(f'~/change_state: {what} is not a transition of the '
                                   f'{state} state; refused')
            response.success = False
            return response

    service.callback = change_state


class ManagedNode(LifecycleNode):
    """
    A lifecycle node whose configure runs :meth:`_configure` and whose cleanup undoes it.

    A subclass implements :meth:`_configure` (declare and read its parameters, create its
    entities), sets what must outlive a cleanup up before calling :meth:`_start` at the end
    of its constructor, and overrides ``on_activate`` / ``on_deactivate`` (calling these) for
    what its states mean.
    """

    def __init__(self, node_name: str, **kwargs):
        """
        Create the node, unconfigured; declare ``autostart``.

        :param node_name: the node's name
        :param kwargs: passed to ``rclpy.node.Node`` (e.g. ``context``, ``parameter_overrides``)
        """
        super().__init__(node_name, **kwargs)
        self.active = False
        self.configured_once = False
        self._configuring = False
        self._starting = True   # a configure error is raised by the constructor, not logged
        self.configure_error: Optional[Exception] = None
        self._own: Dict[str, List] = {}   # the entities configure created
        self.autostart = declare(self, AUTOSTART)
        spec = {p.name: p for p in DESCRIPTION}
        self._description = declare(self, spec['robot_description']) or ''
        self._wait = declare(self, spec['robot_description_wait'])   # s
        #: where configure's URDF came from (its start-up line says it)
        self.urdf_from = ''
        #: the URDF text is the whole arm (the waited-for topic: no urdf_path to compare with)
        self.description_is_arm = False
        self._description_received: Optional[str] = None   # the latest /robot_description
        self._awaiting_description = False   # autostart once it has arrived
        if declare(self, spec['robot_description_topic']):
            self.sub_description = self.create_subscription(
                String, '/robot_description', self._on_description, DESCRIPTION_QOS)
        lifecycle_service(self)

    def _start(self) -> None:
        """With ``autostart``, configure and activate; raise what made configure fail."""
        if self.autostart and self._from_topic and self._description_received is None:
            self._awaiting_description = True
            self.get_logger().info('autostart: configuring once /robot_description arrives')
        elif self.autostart:
            self.trigger_configure()
            if self.configure_error is not None:
                raise self.configure_error   # the node cannot start: one line, exit 2
            self.trigger_activate()
        self._starting = False

    @property
    def _from_topic(self) -> bool:
        return hasattr(self, 'sub_description')

    def description(self) -> str:
        """
        Return the URDF text configure uses ('' = ``urdf_path``'s file).

        :raises ModelError: when it is to come from /robot_description and none has come
        """
        self.description_is_arm = False
        if self._from_topic:
            if self._description_received is None:
                raise ModelError('robot_description_topic: no /robot_description received yet')
            self.urdf_from = 'the /robot_description topic'
            return self._description_received
        if self._description:
            self.urdf_from = 'the robot_description parameter'
            return self._description
        urdf_path = declare(self, SHARED[1]) or ''
        if urdf_path:
            self.urdf_from = urdf_path
            return ''
        text = self._wait_for_description(self._wait) if self._wait > 0 else None
        if text:
            self.urdf_from = 'the /robot_description topic'
            self.description_is_arm = True
            return text
        if not self.context.ok() or StopSignals.noted():
            raise ModelError('stopped while waiting for /robot_description')
        self.urdf_from = 'the shipped PUMA-560 URDF'
        self.get_logger().warn(
            f'no urdf_path, robot_description or /robot_description (waited {self._wait:g} s): '
            "the shipped PUMA-560 links 2-3, the simulated demo's model, not a real arm's; "
            'for your arm write a parameter file with configure_arm --urdf FILE -o FILE')
        return ''

    def _wait_for_description(self, timeout: float) -> Optional[str]:
        """
        Return the latched /robot_description's text, waited for up to ``timeout`` s (None).

        The node need not spin: its own wait set takes the message, or an executor spinning
        the node meanwhile hands it over. A stop signal ends the wait: rclpy's (its guard
        condition) or, while a process starts, one noted by :class:`StopSignals` (a wait of
        at most ``STOP_POLL`` s at a time).
        """
        got: List[str] = []
        sub = self.create_subscription(String, '/robot_description',
                                       lambda msg: got.append(msg.data), DESCRIPTION_QOS)
        wait_set = _rclpy.WaitSet(1, 1, 0, 0, 0, 0, self.context.handle)
        sigint = SignalHandlerGuardCondition(context=self.context)   # Ctrl-C ends the wait
        end = time.monotonic() + timeout
        try:
            while not got and self.context.ok() and not StopSignals.noted():
                left = end - time.monotonic()
                if left <= 0:
                    break
                wait_set.clear_entities()
                wait_set.add_subscription(sub.handle)
                wait_set.add_guard_condition(sigint.handle)
                wait_set.wait(int(min(left, STOP_POLL) * 1e9))
                if sigint.handle.pointer in wait_set.get_ready_entities('guard_condition'):
                    break
                if sub.handle.pointer in wait_set.get_ready_entities('subscription'):
                    taken = sub.handle.take_message(sub.msg_type, sub.raw)
                    if taken is not None:
                        got.append(taken[0].data)
        finally:
            sigint.destroy()
            self.destroy_subscription(sub)
        return got[0] if got else None

    def _on_description(self, msg: String) -> None:
        self._description_received = msg.data
        if self._awaiting_description and self.state_label == 'unconfigured':
            self._awaiting_description = False
            self.trigger_configure()
            if self.configure_error is None:
                self.trigger_activate()

    def _configure(self) -> None:
        """Read the parameters and create the entities; raise on a bad value."""
        raise NotImplementedError

    def _cleanup(self) -> None:
        """Forget what :meth:`_configure` built (its entities are destroyed already)."""

    @property
    def state_label(self) -> str:
        """Return the lifecycle state: unconfigured, inactive, active or finalized."""
        return self._state_machine.current_state[1]

    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Build the node from its parameters; on a bad one, leave nothing behind."""
        before = entities(self)
        self._configuring = True
        self.configure_error = None
        try:
            self._configure()
        except Exception as exc:  # noqa: B902 - rclpy would swallow it: said in one line
            self.configure_error = exc
            destroy_entities(self, entities(self, but=before))
            self._cleanup()
            if not self._starting:
                self.get_logger().error(f'configure: {first_line(exc)}')
            return TransitionCallbackReturn.FAILURE
        finally:
            self._configuring = False
        self._own = entities(self, but=before)
        self.configured_once = True
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Mark the node active."""
        self.active = True
        return TransitionCallbackReturn.SUCCESS

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Mark the node inactive."""
        self.active = False
        return TransitionCallbackReturn.SUCCESS

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Destroy what configure created; configure reads the parameters again."""
        destroy_entities(self, self._own)
        self._own = {}
        self._cleanup()
        self.get_logger().info('cleaned up: unconfigured')
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Mark the node inactive for good."""
        self.active = False
        self.get_logger().info('shut down: finalized')
        return TransitionCallbackReturn.SUCCESS
