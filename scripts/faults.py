#!/usr/bin/env python3
"""
Inject each fault of docs/faults.md's table and measure the outcome.

Run: ``.venv/bin/python scripts/faults.py [--out FILE.md]`` (a minute or two). The two
kills run the three nodes as processes on config/manip_observer.yaml, as launch.sh does; the
other faults run the nodes in one executor and feed them the fault through their topics or
their own callbacks. Every outcome is measured on ``joint_states_true`` (the simulated truth)
and the commands sent.
"""

import argparse
import os
from pathlib import Path
import random
import signal
import subprocess
import sys
import tempfile
import time

os.environ.setdefault('ROS_DOMAIN_ID', str(random.randint(0, 101)))
os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / 'test'))

from builtin_interfaces.msg import Time  # noqa: E402
from manip_observer.ros.messages import joint_state  # noqa: E402, I100
from manip_observer.ros.controller_node import ControllerNode  # noqa: E402, I100
from manip_observer.ros.observer_node import ObserverNode  # noqa: E402, I100
from manip_observer.ros.sim_arm_node import SimArmNode  # noqa: E402, I100
import numpy as np  # noqa: E402
from ros_helpers import Harness  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402
from std_msgs.msg import Float64MultiArray  # noqa: E402
from test_faults import Loop, PARAMS  # noqa: E402

LIMIT = np.array([186.4, 89.4])  # N m, the PUMA URDF's effort limits
NAMES = ['shoulder', 'elbow']


def saturated(cmds) -> int:
    return sum(bool(np.any(np.abs(tau) >= 0.99 * LIMIT)) for _, tau in cmds)


def kill(exe: str) -> dict:
    ros = Harness()
    with tempfile.TemporaryDirectory() as tmp:
        loop = Loop(ros, Path(tmp))
        try:
            loop.wait_moving()
            n, n_cmd = len(loop.true), len(loop.cmds)
            q_kill = np.array(loop.true[-1].position)
            loop.kill(exe)
            t_kill = time.monotonic()
            ros.spin_for(3.0)
            after = np.array([m.position for m in loop.true[n:]])
            speed = np.array([np.max(np.abs(m.velocity)) for m in loop.true[n:]])
            cmds = loop.cmds[n_cmd:]
            out = {'saturated': saturated(cmds), 'commands after': len(cmds),
                   'peak tau / limit': float(np.max(np.abs([c for _, c in cmds]) / LIMIT))
                   if cmds else 0.0}
            if exe == 'observer_node':
                held = np.array(loop.desired[-1].position)
                still = np.flatnonzero(speed > 0.05)
                out.update({
                    'moved after the kill (deg)': np.degrees(np.max(np.abs(after - q_kill),
                                                                    axis=0)).round(2).tolist(),
                    'rest vs held position (deg)': np.degrees(np.abs(after[-1] - held))
                    .round(3).tolist(),
                    'time to rest (s)': round((still[-1] + 1) / 150.0, 2) if still.size else 0})
            else:
                out['last command after the kill (s)'] = round(
                    max(t for t, _ in loop.cmds) - t_kill, 3)
            return out
        finally:
            loop.close()
            ros.close()


def three_nodes(ros):
    args = ['--ros-args', '--params-file', PARAMS]
    sim = ros.add(SimArmNode(context=ros.context, cli_args=args))
    obs = ros.add(ObserverNode(context=ros.context, cli_args=args))
    ctl = ros.add(ControllerNode(context=ros.context, cli_args=args + [
        '-p', 'controller:move_start:=0.2']))
    return sim, obs, ctl


def in_loop(inject) -> dict:
    """
    Run the loop, inject the fault mid-move, and measure the 1.5 s after it.

    The tracking error is the true position against the desired one the controller sent
    (interpolated at the true samples), the estimation error the estimate against the true
    velocity; ``no_fault`` runs the same window without a fault, for comparison.
    """
    ros = Harness()
    try:
        sim, obs, ctl = three_nodes(ros)
        true = ros.collect(JointState, 'joint_states_true')
        est = ros.collect(JointState, 'joint_states_estimated')
        desired = ros.collect(JointState, 'desired_joint_states')
        cmds = []
        ros.tester.create_subscription(Float64MultiArray, 'effort_controller/commands',
                                       lambda m: cmds.append((0.0, list(m.data))), 100)
        # mid-move: the elbow's q_d' near its peak
        assert ros.spin_until(lambda: desired and desired[-1].velocity[1] > 0.5, 30.0)
        n_true, n_est, n_cmd = len(true), len(est), len(cmds)
        inject(ros, sim, obs, ctl)
        ros.spin_for(1.5)
        t_des = np.array([_t(m) for m in desired])
        q_des = np.array([m.position for m in desired])
        window = true[n_true:]
        t = np.array([_t(m) for m in window])
        q = np.array([m.position for m in window])
        q_d = np.stack([np.interp(t, t_des, q_des[:, j]) for j in range(2)], axis=1)
        truth = {_t(m): np.array(m.velocity) for m in true}
        errs = [np.abs(np.array(m.velocity) - truth[_t(m)]) for m in est[n_est:]
                if _t(m) in truth]
        return {'rejected': dict(obs.pipeline.rejected), 'events': dict(obs.pipeline.events),
                'largest tracking error (deg)':
                    np.degrees(np.max(np.abs(q - q_d), axis=0)).round(2).tolist(),
                'largest estimation error (rad/s)':
                    np.max(errs, axis=0).round(3).tolist() if errs else 'none',
                'saturated commands': saturated(cmds[n_cmd:]),
                'controller': ctl.supervisor.mode}
    finally:
        ros.close()


def _t(msg) -> float:
    return msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9


def no_fault(ros, sim, obs, ctl):
    """Inject nothing: the reference for the in-loop rows."""


def absurd_effort(ros, sim, obs, ctl):
    obs._on_command([1e6, 1e6])


def glitches(ros, sim, obs, ctl):
    pub = ros.tester.create_publisher(JointState, 'joint_states', 10)
    ros.spin_until(lambda: pub.get_subscription_count() >= 2, 5.0)
    q = np.array(sim.plant.q)
    for bad in ([q[0] + 0.3, q[1]], [1e10, q[1]]):
        pub.publish(joint_state(NAMES, ros.tester.get_clock().now().to_msg(), bad))
        ros.spin_for(0.05)


def bad_stamps(ros, sim, obs, ctl):
    pub = ros.tester.create_publisher(JointState, 'joint_states', 10)
    ros.spin_until(lambda: pub.get_subscription_count() >= 2, 5.0)
    old = ros.tester.get_clock().now().nanoseconds - 5 * 10**9
    for stamp in (Time(sec=0, nanosec=0), Time(sec=old // 10**9, nanosec=old % 10**9)):
        pub.publish(joint_state(NAMES, stamp, list(sim.plant.q)))
        ros.spin_for(0.05)


def second_controller(ros, sim, obs, ctl):
    ros.add(ControllerNode(context=ros.context,
                           cli_args=['--ros-args', '--params-file', PARAMS]))
    t0 = time.monotonic()
    ros.spin_until(lambda: sim.locked, 5.0)
    second_controller.time_to_lock = time.monotonic() - t0


def stuck_sensor() -> dict:
    ros = Harness()
    try:
        ros.add(ObserverNode(context=ros.context))
        ctl = ros.add(ControllerNode(context=ros.context, cli_args=[
            '--ros-args', '-p', 'move_start:=0.1']))
        pub = ros.publisher(JointState, 'joint_states', subscribers=2)
        cmds = []
        ros.tester.create_subscription(Float64MultiArray, 'effort_controller/commands',
                                       lambda m: cmds.append((0.0, list(m.data))), 100)
        timer = ros.tester.create_timer(1.0 / 150.0, lambda: pub.publish(joint_state(
            NAMES, ros.tester.get_clock().now().to_msg(), [0.0, 0.0])))
        t0 = time.monotonic()
        ros.spin_until(lambda: ctl.supervisor.mode == 'fault', 10.0)
        ros.tester.destroy_timer(timer)
        why = [w for *_, w in ctl.supervisor.log if 'stuck' in w]
        return {'controller': ctl.supervisor.mode, 'detected': why[:1],
                'time to fault (s)': round(time.monotonic() - t0, 2),
                'saturated': saturated(cmds), 'commands': len(cmds)}
    finally:
        ros.close()


def refused() -> dict:
    ros = Harness()
    out = {}
    try:
        for node, overrides in ((ObserverNode, {'gains': [296.0, 30.0]}),
                                (ControllerNode, {'kp': [1e12, 500.0]}),
                                (ControllerNode, {'kd': [1e308, 48.0]}),
                                (ControllerNode, {'goal_position': [5.0, 4.0]})):
            from rclpy.parameter import Parameter
            try:
                node(context=ros.context, parameter_overrides=[
                    Parameter(k, value=v) for k, v in overrides.items()])
                out[str(overrides)] = 'ACCEPTED'
            except ValueError as exc:
                out[str(overrides)] = str(exc)
    finally:
        ros.close()
    return out


def launch_killed() -> dict:
    mark = f'faults-{os.getpid()}-{time.time_ns()}'
    with tempfile.TemporaryDirectory() as tmp:
        env = dict(os.environ, MANIP_OBSERVER_LAUNCH_ID=mark)
        proc = subprocess.Popen(['bash', str(ROOT / 'scripts' / 'launch.sh'), '--duration',
                                 '30', '--record', str(Path(tmp) / 'bag')],
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env,
                                start_new_session=True)
        time.sleep(12.0)
        before = marked(mark)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
        t0 = time.monotonic()
        while marked(mark) and time.monotonic() - t0 < 20.0:
            time.sleep(0.1)
        left = marked(mark)
        for pid in left:
            os.kill(pid, signal.SIGKILL)
        return {'processes before the kill': len(before), 'left after': len(left),
                'all gone within (s)': round(time.monotonic() - t0, 2)}


def marked(mark: str) -> list:
    needle = f'MANIP_OBSERVER_LAUNCH_ID={mark}'.encode()
    found = []
    for entry in Path('/proc').iterdir():
        if entry.name.isdigit():
            try:
                if needle in (entry / 'environ').read_bytes().split(b'\0'):
                    found.append(int(entry.name))
            except OSError:
                pass
    return found


def _fmt(value) -> str:
    if isinstance(value, float):
        return f'{value:.3g}'
    return str(value).replace('|', '/')


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    parser.add_argument('--out', type=Path, help='also write the table to this markdown file')
    parser.add_argument('--repeat', type=int, default=3, metavar='N',
                        help='runs of each row (default 3); the table shows every run')
    args = parser.parse_args()
    rows = [
        ('none (reference for the in-loop rows)', in_loop, (no_fault,)),
        ('observer SIGKILLed mid-move', kill, ('observer_node',)),
        ('sim arm SIGKILLed mid-move', kill, ('sim_arm_node',)),
        ('one effort command of 1e6 N m into the observer', in_loop, (absurd_effort,)),
        ('position glitches: +0.3 rad, then 1e10 rad', in_loop, (glitches,)),
        ('stamps: zero, then 5 s old', in_loop, (bad_stamps,)),
        ('a second controller on the same arm', in_loop, (second_controller,)),
        ('stuck sensor (frozen joint_states)', stuck_sensor, ()),
        ('unsafe gains and goals at start', refused, ()),
        ('launch.sh SIGKILLed', launch_killed, ()),
    ]
    lines = ['| fault | measured outcome |', '|---|---|']
    once = (refused, launch_killed)   # deterministic, or slow: one run
    for name, fn, fargs in rows:
        texts = []
        for _ in range(1 if fn in once else args.repeat):
            # a ROS domain per run: nothing of one run's nodes can reach the next one's
            os.environ['ROS_DOMAIN_ID'] = str(random.randint(0, 101))
            t0 = time.monotonic()
            result = fn(*fargs)
            if fn is in_loop and fargs[0] is second_controller:
                result['time to lock (s)'] = round(second_controller.time_to_lock, 2)
            text = '; '.join(f'{k}: {_fmt(v)}' for k, v in result.items())
            texts.append(text)
            print(f'{name} ({time.monotonic() - t0:.1f} s): {text}', file=sys.stderr)
        lines.append(f'| {name} | {"<br>".join(texts)} |')
    table = '\n'.join(lines) + '\n'
    print(table)
    if args.out:
        args.out.write_text(f'Measured by `python scripts/faults.py` on {time.ctime()}.\n\n'
                            + table)
    return 0


if __name__ == '__main__':
    sys.exit(main())
