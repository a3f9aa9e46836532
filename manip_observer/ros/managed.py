"""
What the package's managed (lifecycle) nodes share.

The entities configure creates (destroyed by cleanup), and a ``~/change_state`` that answers
an impossible transition with ``success: false``.

rclpy's ``~/change_state`` raises out of the executor on a transition the present state does
not have (``activate`` while unconfigured): the node would die of an operator's typo. Here the
request is refused and logged, and the node goes on in its state.
"""

from typing import Dict, List, Optional

from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.node import Node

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
