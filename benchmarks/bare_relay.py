#!/usr/bin/env python3
"""
The messaging floor of an observer: a bare rclpy node that relays every joint state.

Subscribes ``joint_states`` and publishes, for each sample, the message it received on
``relay_joint_states`` (same stamp, same size), with the nodes' executor (rclpy's
SingleThreadedExecutor), QoS (``ros.qos.stream_qos``) and FastDDS profile. Nothing else: no
parameters, no timer, no /diagnostics. ``benchmarks/suite_cpu.py`` runs it beside the live suite
and reads its CPU time as the unit a node's cost is measured in. Runs until SIGINT.

Usage: ``bare_relay.py [--in TOPIC] [--out TOPIC]``
"""

import argparse
import sys
from typing import Optional, Sequence

from common import ROOT  # noqa: F401 - puts the checkout on sys.path


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Relay until SIGINT; return 0."""
    p = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    p.add_argument('--in', dest='topic_in', default='joint_states', help='(%(default)s)')
    p.add_argument('--out', dest='topic_out', default='relay_joint_states', help='(%(default)s)')
    args = p.parse_args(argv)

    from manip_observer.config.paths import use_package_dds_profile
    use_package_dds_profile()  # before rclpy.init, as the nodes do
    import rclpy
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
    from sensor_msgs.msg import JointState
    from manip_observer.ros.qos import stream_qos

    rclpy.init()
    node = rclpy.create_node('bare_relay')
    pub = node.create_publisher(JointState, args.topic_out, stream_qos())
    node.create_subscription(JointState, args.topic_in, pub.publish, stream_qos())
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    try:
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == '__main__':
    sys.exit(main())
