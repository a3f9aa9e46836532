"""Shared fixtures of the node tests: a fresh Context per test and bounded waits."""

import time
from typing import Callable, List

from manip_observer.ros.executor import LeanExecutor
import rclpy
from rclpy.context import Context
from rclpy.node import Node
from rclpy.parameter import Parameter


class Harness:
    """A context, an executor bound to it, a tester node, and bounded waits."""

    def __init__(self):
        """Initialise a fresh context with its own executor and a tester node."""
        self.context = Context()
        # the nodes take the shipped PUMA at once with no urdf_path (its wait's own tests set
        # robot_description_wait on the node)
        rclpy.init(args=['test', '--ros-args', '-p', 'robot_description_wait:=0.0'],
                   context=self.context)
        self.executor = LeanExecutor(context=self.context)   # the nodes' own executor
        self.tester = Node('tester', context=self.context)
        self.executor.add_node(self.tester)
        self.nodes: List[Node] = [self.tester]

    def add(self, node: Node) -> Node:
        """Spin ``node`` in this harness's executor; it is destroyed at teardown."""
        self.nodes.append(node)
        self.executor.add_node(node)
        return node

    def remove(self, node: Node) -> None:
        """Stop spinning ``node`` and destroy it now (its publishers and subscriptions go)."""
        self.nodes.remove(node)
        self.executor.remove_node(node)
        node.destroy_node()

    def spin_until(self, condition: Callable[[], bool], timeout: float) -> bool:
        """
        Spin until ``condition()`` holds or ``timeout`` seconds have passed.

        :param condition: checked between callbacks
        :param timeout: s
        :returns: the last value of ``condition()``
        """
        deadline = time.monotonic() + timeout
        while not condition():
            if time.monotonic() > deadline:
                return False
            self.executor.spin_once(timeout_sec=0.01)
        return True

    def spin_for(self, duration: float) -> None:
        """Spin for ``duration`` seconds (the system under test runs on its own timers)."""
        self.spin_until(lambda: False, duration)

    def collect(self, msg_type, topic: str) -> list:
        """Subscribe the tester to ``topic`` and return the list its messages go into."""
        received: list = []
        self.tester.create_subscription(msg_type, topic, received.append, 10)
        return received

    def publisher(self, msg_type, topic: str, subscribers: int = 1):
        """Create a tester publisher and wait (bounded) until it has ``subscribers``."""
        pub = self.tester.create_publisher(msg_type, topic, 10)
        assert self.spin_until(lambda: pub.get_subscription_count() >= subscribers, 5.0), \
            f'no subscriber on {topic}'
        return pub

    def close(self) -> None:
        """Destroy every node, the executor and the context."""
        for node in reversed(self.nodes):
            self.executor.remove_node(node)
            node.destroy_node()
        self.executor.shutdown()
        rclpy.try_shutdown(context=self.context)


def params(**values) -> list:
    """Return parameter overrides from keyword arguments."""
    return [Parameter(name, value=value) for name, value in values.items()]
