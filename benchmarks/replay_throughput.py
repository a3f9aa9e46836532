#!/usr/bin/env python3
"""
Replay throughput: ``replay_bag`` over a 60 000-sample bag, against its I/O floor.

Writes (with the package's :class:`~manip_observer.bag.bagfile.BagWriter`, as
``scripts/make_sample_bags.py`` does) a sqlite3 bag of the shipped PUMA: ``/joint_states`` at
150 Hz (sinusoidal motion plus the potentiometer's noise) and ``/effort_controller/commands``
at 250 Hz (the exact inverse-dynamics effort). Then, in this one process, alternately:

* ``replay``: :func:`manip_observer.offline.replay.replay` (observer, the package's parameters);
* ``floor``: what the replay contract asks of I/O and nothing else, on rosbags directly:
  read and deserialize every message, copy every input message raw to a new sqlite3 bag, and
  serialize and write one JointState per joint-state sample;
* ``replay I/O``: the same replay with the pipeline's two calls replaced by a constant
  estimate, i.e. the replay's own reading (the CDR fast path), copying and writing: what it
  pays against the floor for the same work.

Each is the best of ``--repeat`` runs; the ratio is replay / floor. Then the top entries of a
pyinstrument profile of one replay.

Usage: ``benchmarks/replay_throughput.py [--samples N] [--repeat R] [--keep DIR] [--quick]``
"""

import argparse
from contextlib import contextmanager
from pathlib import Path
import shutil
import sys
import tempfile
import time
from typing import Optional, Sequence

from common import arms, machine_line, profile_top, table
from estimator_step import Motion
from manip_observer.bag.bagfile import BagWriter, float64_multi_array, joint_state, typestore
from manip_observer.cli.replay_bag import build_parser
from manip_observer.offline import replay as replay_engine
from manip_observer.runtime import pipeline
import numpy as np
from rosbags.rosbag2 import Reader, StoragePlugin, Writer

JS = 'sensor_msgs/msg/JointState'
F64 = 'std_msgs/msg/Float64MultiArray'


def make_bag(path: Path, samples: int) -> dict:
    """Write the benchmark bag; return messages per topic."""
    arm = arms(['puma'])['puma']
    motion = Motion(arm, samples)
    with BagWriter(path, storage='sqlite3') as bag:
        bag.add_topic('/joint_states', JS)
        bag.add_topic('/effort_controller/commands', F64)
        for t, kind, i in motion.events:
            ns = int(round(t * 1e9))
            if kind == 0:
                bag.write_message('/joint_states', ns,
                                  joint_state(motion.stamps_ns[i], motion.names, motion.q[i]))
            else:
                bag.write_message('/effort_controller/commands', ns,
                                  float64_multi_array(motion.tau_ctrl[i]))
        return dict(bag.counts)


def floor(inp: Path, out: Path) -> int:
    """Read + deserialize all, copy all raw, write one JointState per sample; return count."""
    store = typestore()
    deserialize, serialize = store.deserialize_cdr, store.serialize_cdr
    written = 0
    with Reader(inp) as reader:
        writer = Writer(out, version=9, storage_plugin=StoragePlugin.SQLITE3)
        writer.open()
        try:
            copy = {c.id: writer.add_connection(c.topic, c.msgtype, typestore=store)
                    for c in reader.connections}
            est = writer.add_connection('/joint_states_estimated', JS, typestore=store)
            for conn, timestamp, raw in reader.messages():
                msg = deserialize(raw, conn.msgtype)
                writer.write(copy[conn.id], timestamp, raw)
                if conn.msgtype == JS:
                    writer.write(est, timestamp, serialize(msg, JS))
                    written += 1
        finally:
            writer.close()
    return written


def replay(inp: Path, out: Path) -> dict:
    """Run the package's replay as ``replay_bag INPUT -o OUTPUT`` does; return its summary."""
    args = build_parser().parse_args([str(inp), '-o', str(out)])
    # INPUT_BAG... parses to a list: one bag here
    return replay_engine.replay(replay_engine.ReplaySettings.from_options(args,
                                                                          input=args.input[0]))


@contextmanager
def pipeline_stubbed():
    """Make every EstimationPipeline return one constant estimate (the replay's I/O alone)."""
    cls = pipeline.EstimationPipeline
    saved = cls.add_joint_state, cls.add_effort
    est = pipeline.Estimate(0.0, np.zeros(2), np.zeros(2))
    cls.add_joint_state = lambda self, stamp, names, positions, received=None, effort=None: est
    cls.add_effort = lambda self, t, values: True
    try:
        yield
    finally:
        cls.add_joint_state, cls.add_effort = saved


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Print the table and the profile; return 0."""
    p = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    p.add_argument('--samples', type=int, default=60000,
                   help='joint-state samples of the bag (%(default)s)')
    p.add_argument('--repeat', type=int, default=2, help='runs; the best counts (%(default)s)')
    p.add_argument('--keep', metavar='DIR', help='write the bags here and keep them')
    p.add_argument('--no-profile', action='store_true', help='skip the profiled replay')
    p.add_argument('--quick', action='store_true', help='tiny sizes (smoke test only)')
    args = p.parse_args(argv)
    if args.quick:
        args.samples, args.repeat = 300, 1
    work = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix='replay-bench-'))
    work.mkdir(parents=True, exist_ok=True)
    try:
        print(f'# replay_throughput: {args.samples} samples, best of {args.repeat}; '
              f'{machine_line()}')
        bag = work / 'bench_in'
        if not bag.exists():
            t0 = time.perf_counter()
            counts = make_bag(bag, args.samples)
            print(f'wrote {bag}: {counts} in {time.perf_counter() - t0:.1f} s')
        kinds = ('floor', 'replay', 'replay I/O')
        best = {kind: float('inf') for kind in kinds}
        summary = None
        for r in range(max(1, args.repeat)):
            for kind in kinds:
                out = work / f'out_{r}'
                t0 = time.perf_counter()
                if kind == 'floor':
                    floor(bag, out)
                elif kind == 'replay':
                    summary = replay(bag, out)
                else:
                    with pipeline_stubbed():
                        replay(bag, out)
                best[kind] = min(best[kind], time.perf_counter() - t0)
                shutil.rmtree(out)
        n = summary['joint_states']
        messages = summary['read']
        rows = []
        for kind in kinds:
            secs = best[kind]
            rows.append([kind, f'{secs:.2f}', f'{n / secs:,.0f}', f'{messages / secs:,.0f}',
                         f'{secs / n * 1e6:.1f}', f'{secs / best["floor"]:.2f}x'])
        print(table(['run', 's', 'samples/s', 'messages/s', 'µs/sample', 'ratio to floor'],
                    rows))
        print(f'({n} joint states, {messages} messages; estimated {summary["estimated"]}, '
              f'rejected {summary["rejected"] or "none"}; replay of 1 h at 150 Hz: '
              f'{540000 * best["replay"] / n:.0f} s)')
        if not args.no_profile:
            out = work / 'out_profiled'
            text, total = profile_top(lambda: replay(bag, out), top=20)
            shutil.rmtree(out)
            print(f'\n## profile: one replay ({total:.2f} s under the profiler), '
                  'top functions by own time')
            print(text)
    finally:
        if not args.keep:
            shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == '__main__':
    sys.exit(main())
