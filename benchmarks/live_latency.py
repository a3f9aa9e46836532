#!/usr/bin/env python3
"""
Live latency: the three nodes in separate processes or composed, timed from a probe node.

Starts ``sim_arm_node``, ``observer_node`` and ``controller_node`` -- or, with ``--composed``,
the three in one ``run_composed`` process on the ``--executor`` given (the package's parameter
file, a random ROS domain, discovery on this host only), subscribes from this process to
``joint_states``, ``joint_states_estimated``, ``effort_controller/commands`` and
``joint_states_true``, runs ``--duration`` s, stops the nodes (SIGINT) and prints, as p50 / p99 /
max over the run:

* ``measurement -> probe``: a joint state's receipt here less its stamp (one middleware hop, the
  floor of the next line);
* ``measurement -> estimate``: an estimate's receipt here less its stamp (= the measurement's):
  the sim arm's publication, the observer's pipeline and two hops;
* ``estimate age at a command``: a command's receipt less the receipt of the newest estimate
  before it (the controller runs on its own 250 Hz timer: this is how old the estimate it used
  was at most, plus one hop);
* ``command -> seen applied``: a command's receipt less the stamp of the first
  ``joint_states_true`` sample whose effort is that command (the arm applies a command from its
  next physics step; it is seen at the next 150 Hz sample, so this holds up to 6.7 ms of
  sampling);

then the rates and interval jitter of the 150 Hz joint states (their stamps) and the 250 Hz
commands (receipt times), and each node's CPU (its process's user + system time from the first
estimate on, % of one core). Receipt times are this probe's: one more hop than the nodes see.
ROS_DOMAIN_ID and ROS_AUTOMATIC_DISCOVERY_RANGE are kept when set (default: a random domain,
LOCALHOST).

``--qos RELIABILITY:DEPTH`` (e.g. ``best_effort:1``) sets the QoS of joint_states,
joint_states_estimated and effort_controller/commands in the nodes and the probe (through
MANIP_OBSERVER_STREAM_QOS); default reliable, depth 10.

``--floor`` measures, before the nodes start, the floor of each part: ``floor_publisher.py``, a
bare rclpy node in a process of its own publishing a JointState of the arm's size at 150 Hz
(same executor, QoS and FastDDS profile as the nodes), to a probe here for ``--duration`` s (its
timer's wake-up latency after its grid time, and the hop from a stamp read just before
``publish`` to the probe's callback, split at the middleware's source and reception times);
and the observer node's joint-state callback (pipeline and publish) timed in this process.
Then ``measurement -> estimate`` of the live run is broken down per sample with the same message
info: the sim arm's stamp -> its publish, the hop to the probe, the observer (the arm's publish
-> the observer's publish: its hop in, executor and callback) and the hop of the estimate to the
probe, each with its floor and the ratio at p50 and p99 (a chain's floor is the sum of
independent draws from its stages' floors). ``--rt-priority N`` runs this process and all it
starts under SCHED_FIFO priority N (needs CAP_SYS_NICE): what the figures are without the
machine's other load ahead of the loop.

Usage: ``benchmarks/live_latency.py [--duration S] [--rate HZ] [--composed [--executor E]
[--handoff H]]
[--qos Q] [--floor] [--rt-priority N] [--quick]``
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
from typing import Callable, Dict, List, Optional, Sequence

from common import machine_line, ROOT, table
import numpy as np

NODES = ('sim_arm_node', 'observer_node', 'controller_node')
CLOCK_TICKS = os.sysconf('SC_CLK_TCK')  # /proc's CPU time unit (1/s)


def cpu_seconds(pid: int) -> float:
    """Return the user + system CPU time (s) of process ``pid`` so far (0 when it is gone)."""
    try:
        fields = Path(f'/proc/{pid}/stat').read_text().rsplit(')', 1)[1].split()
    except OSError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) / CLOCK_TICKS  # utime, stime


def percentiles(values: List[float]) -> List[str]:
    """Return count, p50, p99 and max of ``values`` (s) as ms strings."""
    if not values:
        return ['0', '-', '-', '-']
    arr = np.asarray(values) * 1e3
    return [str(arr.size), f'{np.percentile(arr, 50):.2f}', f'{np.percentile(arr, 99):.2f}',
            f'{arr.max():.2f}']


def rate_row(what: str, times_s: List[float]) -> List[str]:
    """Return the mean rate (Hz) and the intervals' std and max (ms) of ``times_s``."""
    if len(times_s) < 3:
        return [what, '-', '-', '-', '-']
    dt = np.diff(np.asarray(times_s))
    return [what, str(len(times_s)), f'{1.0 / dt.mean():.1f}', f'{dt.std() * 1e3:.2f}',
            f'{dt.max() * 1e3:.2f}']


def info_times(info: dict) -> tuple:
    """Return the source (publish) and reception times (s) of a message's info."""
    return info['source_timestamp'] * 1e-9, info['received_timestamp'] * 1e-9


def spin_until(executor, node, done: Callable[[], bool]) -> None:
    """
    Spin ``executor`` until ``done()`` is true, checked every 0.1 s by a timer of ``node``.

    ``spin_until_future_complete`` without a time-out, the path of the nodes' ``spin()``:
    ``spin_once(timeout_sec=...)`` builds a new rcl timer for every wait, which costs the
    probe a few hundred microseconds per message.
    """
    from rclpy.task import Future
    finished = Future()
    check_period = 0.1  # seconds

    def check() -> None:
        if not finished.done() and done():
            finished.set_result(True)

    timer = node.create_timer(check_period, check)
    try:
        executor.spin_until_future_complete(finished)
    finally:
        node.destroy_timer(timer)


def probe(duration: float, procs: Dict[str, subprocess.Popen], qos) -> tuple:
    """
    Spin a probe node for ``duration`` s after the first estimate (at most twice that in all).

    :returns: what it received, with receipt times; each node's CPU seconds from the first
        estimate on (start-up excluded); the seconds from the first estimate to the end
    """
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray

    got: Dict[str, list] = {'js': [], 'est': [], 'cmd': [], 'true': []}
    context, node, executor = probe_node('latency_probe')
    clock = node.get_clock()

    def stamp(msg) -> float:
        return msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9

    def now() -> float:
        return clock.now().nanoseconds * 1e-9

    # with the message info: the middleware's source (publish) and reception times (ns)
    node.create_subscription(JointState, 'joint_states', lambda m, info: got['js'].append(
        (now(), stamp(m), *info_times(info))), qos)
    node.create_subscription(JointState, 'joint_states_estimated', lambda m, info: got[
        'est'].append((now(), stamp(m), *info_times(info))), qos)
    node.create_subscription(Float64MultiArray, 'effort_controller/commands',
                             lambda m: got['cmd'].append((now(), tuple(m.data))), qos)
    node.create_subscription(JointState, 'joint_states_true',
                             lambda m: got['true'].append((stamp(m), tuple(m.effort))), 10)
    cpu0: Dict[str, float] = {}
    start = time.monotonic()
    state = {'ready': None, 'end': start + 2.0 * duration}  # the nodes' start-up included

    def check() -> bool:
        now_s = time.monotonic()
        if state['ready'] is None and got['est']:
            state['ready'] = now_s
            cpu0.update({name: cpu_seconds(proc.pid) for name, proc in procs.items()})
            state['end'] = now_s + duration
        return now_s >= state['end']

    try:
        spin_until(executor, node, check)
        cpu = {name: cpu_seconds(proc.pid) - cpu0.get(name, 0.0) for name, proc in procs.items()}
        span = time.monotonic() - (state['ready'] if state['ready'] is not None else start)
    finally:
        close_probe(context, node, executor)
    return got, cpu, span


def probe_node(name: str) -> tuple:
    """Return (context, node, single-threaded executor) of a probe node in its own context."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    context = rclpy.Context()
    rclpy.init(context=context)
    node = rclpy.create_node(name, context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    return context, node, executor


def close_probe(context, node, executor) -> None:
    """Shut down what :func:`probe_node` made."""
    import rclpy
    executor.shutdown()
    node.destroy_node()
    rclpy.try_shutdown(context=context)


def floor_hop(duration: float, env: Dict[str, str], qos) -> dict:
    """
    Measure the floor: a bare publisher process (floor_publisher.py) to a probe here.

    :param duration: s of publishing
    :param env: the environment of the publisher (ROS domain, discovery range, QoS)
    :param qos: the probe's QoS (the nodes')
    :returns: lists (s) ``hop`` (receipt here less the stamp, read just before publish),
        ``dds`` (the middleware's reception less its source time), ``dispatch`` (receipt
        here less the middleware's reception: the executor's wake-up and callback dispatch),
        ``serialize`` (source time less the stamp: rclpy's publish up to the middleware),
        ``timer`` (the publisher's timer wake-up latency), and ``missed`` (grid times
        skipped)
    """
    import json
    from sensor_msgs.msg import JointState

    topic = 'floor_joint_states'
    proc = subprocess.Popen([sys.executable, str(Path(__file__).with_name('floor_publisher.py')),
                             '--duration', str(duration), '--topic', topic], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    got: list = []
    context, node, executor = probe_node('floor_probe')
    clock = node.get_clock()
    node.create_subscription(JointState, topic, lambda m, info: got.append(
        (clock.now().nanoseconds * 1e-9, m.header.stamp.sec + m.header.stamp.nanosec * 1e-9,
         *info_times(info))), qos)
    try:
        end = time.monotonic() + duration + 30.0  # its start-up and subscriber wait included
        spin_until(executor, node, lambda: proc.poll() is not None or time.monotonic() > end)
    finally:
        close_probe(context, node, executor)
        if proc.poll() is None:
            proc.kill()
        out, err = proc.communicate()
    if proc.returncode != 0:
        raise RuntimeError(f'floor_publisher.py: exit {proc.returncode}: {err.strip()[-500:]}')
    report = json.loads(out.strip().splitlines()[-1])
    return {'hop': [r - s for r, s, _, _ in got],
            'dds': [rec - src for _, _, src, rec in got],
            'dispatch': [r - rec for r, _, _, rec in got],
            'serialize': [src - s for _, s, src, _ in got],
            'timer': report['timer_latency'], 'missed': report['missed'],
            'published': report['published']}


def observer_callback_cost(samples: int, params: Path) -> List[float]:
    """
    Time the observer node's joint-state callback in this process (pipeline and publish).

    An ``ObserverNode`` built from the package's parameter file (``max_clock_skew`` 0: the
    samples come faster than their 150 Hz stamps) takes ``samples`` joint states of the
    shipped arm on a slow sine with the sensor's noise; no effort command (the arm taken as
    held), no subscriber to its estimates (the publish serialises and writes to no reader).

    :param samples: how many callbacks to time
    :param params: the parameter file
    :returns: s per callback
    """
    import rclpy
    from rclpy.parameter import Parameter
    from sensor_msgs.msg import JointState
    from manip_observer.ros.messages import now_ns, ns_to_stamp
    from manip_observer.ros.observer_node import ObserverNode

    context = rclpy.Context()
    rclpy.init(context=context, args=['--ros-args', '--params-file', str(params),
                                      '--log-level', 'observer:=warn'])
    node = ObserverNode(context=context, parameter_overrides=[
        Parameter('max_clock_skew', Parameter.Type.DOUBLE, 0.0)])
    rng = np.random.default_rng(0)
    sigma = np.radians(0.0818)  # rad, the sensor's noise
    period = 1.0 / 150.0  # s
    t0 = now_ns(node)
    costs: List[float] = []
    try:
        for i in range(samples):
            msg = JointState()
            msg.header.stamp = ns_to_stamp(t0 + int(i * period * 1e9))
            msg.name = list(node.arm.joint_names)
            q = 0.5 * np.sin(np.full(node.arm.nv, i * period))
            q += rng.normal(0.0, sigma, node.arm.nv)
            msg.position = q.tolist()
            start = time.perf_counter()
            node._on_joint_state(msg, {'publication_sequence_number': i + 1})
            costs.append(time.perf_counter() - start)
        if node.published < samples // 2:
            raise RuntimeError(f'observer callback: {node.published} estimates of {samples} '
                               f'({dict(node.pipeline.rejected)})')
    finally:
        node.destroy_node()
        rclpy.try_shutdown(context=context)
    return costs


def load_line() -> str:
    """Return the 1, 5 and 15 min load averages now."""
    return ', '.join(f'{x:.2f}' for x in os.getloadavg())


def pooled(*parts: List[float], draws: int = 20000) -> List[float]:
    """
    Return ``draws`` sums of one independent random draw from each of ``parts``.

    The floor of a chain of stages from each stage's own floor (independent stages: a sum's
    percentiles are not the sum of the percentiles). Seeded: the same lists give the same sums.
    """
    rng = np.random.default_rng(0)
    total = np.zeros(draws)
    for part in parts:
        total += rng.choice(np.asarray(part), draws)
    return total.tolist()


def breakdown(got: dict, floor: dict) -> str:
    """
    Return measurement -> estimate split into its parts, each with its floor and the ratio.

    Times come from the messages' info (the middleware's source time at the publisher and
    reception time here) and the probe's receipt: the parts of one sample add up to its total.
    The observer's part (the arm's publish to the observer's publish) holds its own hop in, its
    executor and its callback; its floor is a bare hop plus the callback in process.
    """
    by_stamp = {m[1]: m for m in got['js']}
    parts: Dict[str, List[float]] = {k: [] for k in ('arm', 'observer', 'hop2', 'total')}
    for recv, stamp, src, _ in got['est']:
        js = by_stamp.get(stamp)
        if js is None:
            continue
        parts['arm'].append(js[2] - stamp)
        parts['observer'].append(src - js[2])
        parts['hop2'].append(recv - src)
        parts['total'].append(recv - stamp)
    hop1 = [r - src for r, _, src, _ in got['js']]
    dds1 = [rec - src for _, _, src, rec in got['js']]
    dispatch1 = [r - rec for r, _, _, rec in got['js']]
    bare_hop = [d + x for d, x in zip(floor['dds'], floor['dispatch'])]  # source -> probe
    rows = [
        ('sim arm: stamp -> publish', parts['arm'], 'bare timer latency', floor['timer']),
        ('hop: arm -> probe (joint_states)', hop1, 'bare hop', bare_hop),
        ('  DDS (source -> reception)', dds1, 'bare DDS', floor['dds']),
        ('  dispatch (reception -> callback)', dispatch1, 'bare dispatch', floor['dispatch']),
        ('observer: arm publish -> its publish', parts['observer'], 'bare hop + callback',
         pooled(bare_hop, floor['callback'])),
        ('hop: observer -> probe (estimate)', parts['hop2'], 'bare hop', bare_hop),
        ('measurement -> estimate (sum)', parts['total'], 'timer + 2 hops + callback',
         pooled(floor['timer'], bare_hop, floor['callback'], bare_hop)),
    ]
    out = []
    for what, live, name, ref in rows:
        n, p50, p99, top = percentiles(live)
        _, f50, f99, _ = percentiles(ref)
        ratio = ['-', '-']
        if live and ref:
            ratio = [f'{np.percentile(live, q) / np.percentile(ref, q):.1f}' for q in (50, 99)]
        out.append([what, n, p50, p99, top, name, f50, f99, *ratio])
    return table(['part', 'count', 'p50 ms', 'p99 ms', 'max ms', 'floor', 'floor p50',
                  'floor p99', 'x p50', 'x p99'], out)


def stop(procs: Dict[str, subprocess.Popen]) -> None:
    """Stop the started nodes: SIGINT, then SIGTERM and SIGKILL to any that stays."""
    for proc in procs.values():
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
    for sig in (None, signal.SIGTERM, signal.SIGKILL):
        deadline = time.monotonic() + 5.0
        for proc in procs.values():
            if sig is not None and proc.poll() is None:
                proc.send_signal(sig)
            try:
                proc.wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                pass
        if all(p.poll() is not None for p in procs.values()):
            return


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Run the nodes and the probe; print the tables; return 0 (1 when a node died)."""
    p = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    p.add_argument('--duration', type=float, default=12.0,
                   help='seconds of probing after the nodes start (%(default)s)')
    p.add_argument('--rate', type=float, metavar='HZ',
                   help='stress: sensor and controller both at HZ (physics at 2 HZ, gains '
                        'checked at 1/HZ); default the parameter file\'s 150 / 250 Hz')
    p.add_argument('--composed', action='store_true',
                   help='the three nodes in one run_composed process')
    p.add_argument('--executor', default='single',
                   help="run_composed's executor: single | multi | events (%(default)s)")
    p.add_argument('--handoff', default='memory', choices=('topic', 'memory'),
                   help="run_composed's estimate handoff (%(default)s; topic on the multi "
                        'and events executors)')
    p.add_argument('--qos', default='',
                   help='RELIABILITY:DEPTH of the loop streams, e.g. best_effort:1 '
                        '(default reliable:10)')
    p.add_argument('--floor', action='store_true',
                   help='first measure the floor: a bare publisher process to this probe '
                        '(hop and timer latency) and the observer callback in process, for '
                        '--duration s each; then break measurement -> estimate down into '
                        'its parts, each against its floor')
    p.add_argument('--rt-priority', type=int, default=0, metavar='N',
                   help='run this process and every process it starts (nodes, floor '
                        'publisher) under SCHED_FIFO priority N (1-99; needs CAP_SYS_NICE); '
                        'default 0: the normal scheduler')
    p.add_argument('--quick', action='store_true', help='a short run (smoke test only)')
    args = p.parse_args(argv)
    if args.rt_priority:
        try:  # inherited by the processes started below
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(args.rt_priority))
        except (OSError, ValueError) as exc:
            sys.stderr.write(f'live_latency.py: --rt-priority {args.rt_priority}: {exc}\n')
            return 2
    if args.quick:
        args.duration = 4.0
    from manip_observer.config.paths import use_package_dds_profile
    use_package_dds_profile()  # the probe as the nodes (before any rclpy.init)
    bin_dir = Path(sys.executable).parent
    params = ROOT / 'config' / 'manip_observer.yaml'
    env = dict(os.environ)
    env.setdefault('ROS_DOMAIN_ID', str(random.randint(1, 101)))
    env.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    os.environ.update({k: env[k] for k in ('ROS_DOMAIN_ID', 'ROS_AUTOMATIC_DISCOVERY_RANGE')})
    from manip_observer.ros.qos import stream_qos, STREAM_QOS_ENV
    if args.qos:
        env[STREAM_QOS_ENV] = os.environ[STREAM_QOS_ENV] = args.qos
    qos = stream_qos()
    extra: List[str] = []
    if args.rate:
        hz = args.rate
        extra = ['-p', f'sim_arm:publish_rate:={hz}', '-p', f'sim_arm:physics_rate:={2 * hz}',
                 '-p', f'controller:control_rate:={hz}']
        for node in ('sim_arm', 'observer', 'controller'):
            extra += ['-p', f'{node}:sample_period:={1.0 / hz}']
    rates = f'sensor and controller at {args.rate:g} Hz' if args.rate else '150 / 250 Hz'
    handoff = args.handoff if args.executor in ('lean', 'single') else 'topic'
    layout = (f'one run_composed process ({args.executor} executor, {handoff} handoff)'
              if args.composed
              else 'three processes')
    sched = f'SCHED_FIFO {args.rt_priority}' if args.rt_priority else 'normal scheduling'
    print(f'# live_latency: {args.duration:g} s, {layout}, {rates}, QoS '
          f'{args.qos or "reliable:10"}, {sched}, ROS_DOMAIN_ID '
          f'{env["ROS_DOMAIN_ID"]}; {machine_line()}')
    floor = None
    if args.floor:
        floor = floor_hop(2.0 if args.quick else args.duration, env, qos)
        floor['callback'] = observer_callback_cost(300 if args.quick else 3000, params)
        print(f'## floor (load average {load_line()}): a bare publisher process at 150 Hz to '
              f'this probe, {floor["published"]} messages ({floor["missed"]} grid times '
              "missed); the observer node's joint-state callback in this process, "
              f'{len(floor["callback"])} calls')
        print(table(['floor', 'count', 'p50 ms', 'p99 ms', 'max ms'], [
            ['bare timer latency (wake-up - grid)', *percentiles(floor['timer'])],
            ['bare hop (stamp before publish -> probe)', *percentiles(floor['hop'])],
            ['  rclpy publish (stamp -> source time)', *percentiles(floor['serialize'])],
            ['  DDS (source -> reception)', *percentiles(floor['dds'])],
            ['  dispatch (reception -> callback)', *percentiles(floor['dispatch'])],
            ['observer callback (in process)', *percentiles(floor['callback'])]]))
        print()
    logs = Path(tempfile.mkdtemp(prefix='live-latency-'))
    procs: Dict[str, subprocess.Popen] = {}
    try:
        commands = {name: [name] for name in ('observer_node', 'controller_node',
                                              'sim_arm_node')}
        if args.composed:
            commands = {'run_composed': ['run_composed', '--executor', args.executor,
                                         '--handoff', handoff]}
        for name, command in commands.items():
            with open(logs / f'{name}.log', 'w') as log:
                procs[name] = subprocess.Popen(
                    [str(bin_dir / command[0]), *command[1:], '--ros-args', '--params-file',
                     str(params), *extra], env=env, stdout=log, stderr=subprocess.STDOUT)
        got, cpu, wall = probe(args.duration, procs, qos)
        died = [name for name, proc in procs.items() if proc.poll() is not None]
    finally:
        stop(procs)

    est = got['est']
    rows = [['measurement -> probe', *percentiles([m[0] - m[1] for m in got['js']])],
            ['measurement -> estimate', *percentiles([m[0] - m[1] for m in est])]]
    ages, k = [], 0
    for t_cmd, _ in got['cmd']:
        while k + 1 < len(est) and est[k + 1][0] <= t_cmd:
            k += 1
        if est and est[k][0] <= t_cmd:
            ages.append(t_cmd - est[k][0])
    rows.append(['estimate age at a command', *percentiles(ages)])
    applied, truth = [], got['true']
    first_seen: Dict[tuple, float] = {}
    for t_true, effort in truth:
        first_seen.setdefault(effort, t_true)
    for t_cmd, values in got['cmd']:
        seen = first_seen.get(values)
        if seen is not None and seen >= t_cmd:
            applied.append(seen - t_cmd)
    rows.append(['command -> seen applied', *percentiles(applied)])
    print(f'## live (load average {load_line()})')
    print(table(['hop', 'count', 'p50 ms', 'p99 ms', 'max ms'], rows))
    print()
    if floor is not None:
        print(breakdown(got, floor))
        print()
    print(table(['stream', 'messages', 'rate Hz', 'interval std ms', 'interval max ms'], [
        rate_row('joint_states (stamps)', [m[1] for m in got['js']]),
        rate_row('joint_states (receipt)', [m[0] for m in got['js']]),
        rate_row('commands (receipt)', [r for r, _ in got['cmd']]),
        rate_row('estimates (receipt)', [m[0] for m in est])]))
    print()
    # CPU from the first estimate to the end (start-up excluded), % of one core
    print(table(['node', 'CPU s', '% of one core'],
                [[name, f'{secs:.2f}', f'{100.0 * secs / wall:.1f}']
                 for name, secs in cpu.items()]))
    if died:
        print(f'nodes that died early: {", ".join(died)} (logs in {logs})')
        return 1
    return 0


if __name__ == '__main__':
    sys.exit(main())
