#!/usr/bin/env python3
"""
The floor of a live hop: a bare rclpy node that publishes a JointState on a timer.

Started by ``live_latency.py --floor`` as a process of its own, as the sim arm is: the same
executor (rclpy's SingleThreadedExecutor), the same QoS (``ros.qos.stream_qos``), the same
FastDDS profile (config/fastdds.xml) and a message of the same size as the arm's
``joint_states`` (the arm's joint names, one position each, velocity and effort empty). Nothing
else: no physics, no parameters read, no other timer. It waits until ``TOPIC`` has a subscriber
(at most 10 s), then for ``--duration`` s publishes on a fixed time grid in phase with its timer
(the arm's scheme): each tick notes its wake-up latency (the clock time at the callback's start
less the grid time it is for) and publishes a message stamped with the clock read just before
``publish``. At the end it prints one JSON line: ``{"timer_latency": [s, ...], "published": N,
"missed": M}`` (``missed``: grid times skipped because a tick came more than a period late).

Usage: ``floor_publisher.py [--rate HZ] [--duration S] [--topic TOPIC]``
"""

import argparse
import json
import sys
from typing import List, Optional, Sequence

from common import ROOT  # noqa: F401 - puts the checkout on sys.path

SUBSCRIBER_TIMEOUT = 10.0  # s, the longest wait for the probe's subscription


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Publish for ``--duration`` s after a subscriber matched; print the JSON line; return 0."""
    p = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    p.add_argument('--rate', type=float, default=150.0, help='Hz (%(default)s)')
    p.add_argument('--duration', type=float, default=10.0,
                   help='seconds of publishing (%(default)s)')
    p.add_argument('--topic', default='floor_joint_states', help='(%(default)s)')
    args = p.parse_args(argv)
    if args.rate <= 0 or args.duration <= 0:
        p.error('--rate and --duration must be > 0')

    from manip_observer.config.paths import use_package_dds_profile
    use_package_dds_profile()  # before rclpy.init, as the nodes do
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.task import Future
    from sensor_msgs.msg import JointState
    from manip_observer.ros.messages import joint_state, now_ns, ns_to_stamp
    from manip_observer.ros.qos import stream_qos

    rclpy.init()
    node = rclpy.create_node('floor_publisher')
    pub = node.create_publisher(JointState, args.topic, stream_qos())
    names = ('shoulder', 'elbow')
    position = (0.1, -0.2)  # rad, any values: only the size matters
    period_ns = int(round(1e9 / args.rate))
    latencies: List[float] = []
    state = {'origin': now_ns(node), 'k': 0, 'started': False, 'missed': 0, 'end': 0}
    done = Future()

    def on_tick() -> None:
        now = now_ns(node)
        if not state['started']:
            waited = (now - state['origin']) * 1e-9
            if pub.get_subscription_count() < 1 and waited < SUBSCRIBER_TIMEOUT:
                return
            # in phase with the timer: a whole number of periods after the first grid time
            state['origin'] += (now - state['origin']) // period_ns * period_ns
            state['end'] = state['origin'] + int(args.duration * 1e9)
            state['started'] = True
        k = (now - state['origin']) // period_ns  # the latest grid time due
        if k <= state['k']:
            return  # an early wake-up: nothing due yet
        state['missed'] += k - state['k'] - 1
        state['k'] = k
        latencies.append((now - (state['origin'] + k * period_ns)) * 1e-9)
        pub.publish(joint_state(names, ns_to_stamp(now_ns(node)), position))
        if now >= state['end']:
            done.set_result(True)

    timer_period = period_ns * 1e-9  # seconds
    node.create_timer(timer_period, on_tick)
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    watchdog_period = args.duration + SUBSCRIBER_TIMEOUT + 5.0  # seconds, the longest run
    node.create_timer(watchdog_period, lambda: done.done() or done.set_result(False))
    try:
        executor.spin_until_future_complete(done)  # no timeout: the nodes' spin() path
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()
    print(json.dumps({'timer_latency': latencies, 'published': len(latencies),
                      'missed': state['missed']}))
    return 0


if __name__ == '__main__':
    sys.exit(main())
