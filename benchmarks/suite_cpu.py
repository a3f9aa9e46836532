#!/usr/bin/env python3
"""
The live suite's CPU, in units of a bare relay's, and its latency beside the relay's.

Runs ``scripts/launch.sh --duration D`` (the three nodes and the recorder, or ``--composed``)
and, in the same ROS domain, ``bare_relay.py``: a bare rclpy node that takes every
``joint_states`` sample and publishes it again, the messaging floor of an observer. A probe in
this process subscribes ``joint_states_estimated`` and ``relay_joint_states`` with their
message info. Over a window of ``--window`` s that starts ``--settle`` s after the first
estimate, it reads each process's user + system time from /proc and prints:

* each process's CPU as % of one core and as a multiple of the relay's (the ratio is what
  carries over between machines; the absolute figures move with the load);
* the suite's total (nodes and recorder, not the relay);
* measurement -> estimate: an estimate's publication time (the middleware's source timestamp)
  less its stamp (= its measurement's stamp), p50 / p99 / max, beside the same for the relay's
  copy of the same samples (measurement -> relay publish): what the observer adds to a bare
  node's receipt and publish.

Usage: ``benchmarks/suite_cpu.py [--composed] [--params FILE] [--window S] [--settle S]
[--runs N] [--quick]``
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
from typing import Dict, List, Optional, Sequence

from common import machine_line, ROOT, table
from live_latency import close_probe, cpu_seconds, percentiles, probe_node, spin_until

RELAY = 'bare_relay'
#: launch.sh's processes, by the program their command line runs
PROGRAMS = ('sim_arm_node', 'observer_node', 'controller_node', 'record_bag', 'run_composed')
START_TIMEOUT = 40.0  # s, the longest wait for the first estimate


def children(pid: int) -> List[int]:
    """Return the PIDs whose parent is ``pid``."""
    found = []
    for entry in Path('/proc').iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / 'stat').read_text()
        except OSError:
            continue
        if int(stat.rsplit(')', 1)[1].split()[1]) == pid:
            found.append(int(entry.name))
    return found


def program(pid: int) -> Optional[str]:
    """Return which of :data:`PROGRAMS` process ``pid`` runs (None: none of them)."""
    try:
        argv = Path(f'/proc/{pid}/cmdline').read_bytes().split(b'\0')
    except OSError:
        return None
    for arg in argv[:3]:
        name = os.path.basename(arg.decode(errors='replace'))
        if name in PROGRAMS:
            return name
    return None


def one_run(args, env: Dict[str, str], run_dir: Path) -> dict:
    """Run the suite and the relay once; return CPU seconds per process and the latencies."""
    from sensor_msgs.msg import JointState
    from manip_observer.ros.qos import stream_qos

    duration = args.settle + args.window + 8.0  # s: the nodes' start-up and a margin
    launch = [str(ROOT / 'scripts' / 'launch.sh'), '--duration', f'{duration:g}',
              '--record', str(run_dir / 'bag')]
    if args.composed:
        launch.append('--composed')
    if args.params:
        launch += ['--params', args.params]
    log = open(run_dir / 'launch.log', 'w')
    procs = {'launch': subprocess.Popen(launch, env=env, stdout=log, stderr=subprocess.STDOUT,
                                        start_new_session=True),
             RELAY: subprocess.Popen([sys.executable, str(Path(__file__).with_name(
                 'bare_relay.py'))], env=env, stdout=log, stderr=subprocess.STDOUT,
                 start_new_session=True)}
    got: Dict[str, list] = {'est': [], 'relay': []}
    context, node, executor = probe_node('cpu_probe')

    def keep(key):
        def on_msg(msg, info) -> None:
            stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
            got[key].append((time.monotonic(), stamp, info['source_timestamp']))
        return on_msg

    node.create_subscription(JointState, 'joint_states_estimated', keep('est'), stream_qos())
    node.create_subscription(JointState, 'relay_joint_states', keep('relay'), stream_qos())
    state: dict = {'t0': None, 'cpu0': None, 'pids': {}, 'end': time.monotonic() + START_TIMEOUT}

    def cpu_now() -> Dict[str, float]:
        return {name: cpu_seconds(pid) for name, pid in state['pids'].items()}

    def check() -> bool:
        now = time.monotonic()
        if state['t0'] is None and got['est']:
            state['t0'] = now + args.settle
            state['end'] = state['t0'] + args.window
        if state['t0'] is not None and state['cpu0'] is None and now >= state['t0']:
            pids = {program(p): p for p in children(procs['launch'].pid)}
            state['pids'] = {k: v for k, v in pids.items() if k is not None}
            state['pids'][RELAY] = procs[RELAY].pid
            state['cpu0'] = cpu_now()
        return now >= state['end'] or procs['launch'].poll() is not None

    try:
        spin_until(executor, node, check)
        cpu1 = cpu_now() if state['cpu0'] is not None else {}
        span = time.monotonic() - state['t0'] if state['t0'] is not None else 0.0
    finally:
        close_probe(context, node, executor)
        for name in (RELAY, 'launch'):
            if procs[name].poll() is None:
                os.killpg(procs[name].pid, signal.SIGINT)
        for proc in procs.values():
            try:
                proc.wait(timeout=60)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
        log.close()
    if not cpu1 or span < 0.5 * args.window:
        tail = (run_dir / 'launch.log').read_text()[-2000:]
        raise RuntimeError(f'the run ended before its window was measured; its log:\n{tail}')
    t0, t1 = state['t0'], state['t0'] + span

    def latency(key: str) -> List[float]:
        return [(src - stamp) * 1e-9 for t, stamp, src in got[key] if t0 <= t <= t1]

    return {'cpu': {name: (cpu1[name] - state['cpu0'][name]) / span for name in cpu1},
            'est': latency('est'), 'relay': latency('relay')}


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Run ``--runs`` times; print the CPU table and the latency table of each; return 0."""
    p = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    p.add_argument('--composed', action='store_true', help='the nodes in one process')
    p.add_argument('--params', help="launch.sh's parameter file (default: the package's)")
    p.add_argument('--window', type=float, default=6.0, help='s measured (%(default)s)')
    p.add_argument('--settle', type=float, default=2.0,
                   help='s after the first estimate before the window (%(default)s)')
    p.add_argument('--runs', type=int, default=1, help='(%(default)s)')
    p.add_argument('--quick', action='store_true', help='a 1 s window 0.5 s in (a smoke run)')
    args = p.parse_args(argv)
    if args.quick:
        args.window, args.settle = 1.0, 0.5
    if args.window <= 0 or args.settle < 0 or args.runs < 1:
        p.error('--window must be > 0, --settle >= 0, --runs >= 1')
    env = dict(os.environ)
    env.setdefault('ROS_DOMAIN_ID', str(random.randint(0, 101)))
    env.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    os.environ.update({k: env[k] for k in ('ROS_DOMAIN_ID', 'ROS_AUTOMATIC_DISCOVERY_RANGE')})
    from manip_observer.config.paths import use_package_dds_profile
    use_package_dds_profile()
    print(f'# suite CPU{" (composed)" if args.composed else ""}: window {args.window:g} s, '
          f'{args.settle:g} s after the first estimate; domain {env["ROS_DOMAIN_ID"]}; '
          f'{machine_line()}')
    for run in range(args.runs):
        with tempfile.TemporaryDirectory(prefix='suite_cpu.') as tmp:
            res = one_run(args, env, Path(tmp))
        cpu = res['cpu']
        relay = cpu[RELAY]
        rows = [[name, f'{100 * c:.1f}', f'{c / relay:.2f}']
                for name, c in sorted(cpu.items(), key=lambda kv: kv[0] != RELAY)]
        suite = sum(c for name, c in cpu.items() if name != RELAY)
        rows.append(['the suite', f'{100 * suite:.1f}', f'{suite / relay:.2f}'])
        print(f'\nrun {run + 1}: CPU over the window')
        print(table(['process', '% of one core', 'x the bare relay'], rows))
        print('\nmeasurement -> publish (ms), same samples, same window')
        print(table(['path', 'n', 'p50', 'p99', 'max'],
                    [['measurement -> estimate (observer)', *percentiles(res['est'])],
                     ['measurement -> relay publish', *percentiles(res['relay'])]]))
    return 0


if __name__ == '__main__':
    sys.exit(main())
