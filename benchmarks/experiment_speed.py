#!/usr/bin/env python3
"""
Experiment speed: the closed-loop ``simulate`` run as a multiple of real time.

The paper's 11 s run (the package's parameters: PUMA, RK4 plant, 150 Hz sensor, 250 Hz
controller) timed

* the floor: the run's physics steps alone (``Plant.step`` under a constant effort);
* per run: one :func:`~manip_observer.offline.closed_loop.simulate` in this process, best of
  ``--repeat``, for the observer and the filtered differentiator;
* per batch: ``--seeds`` seeds of each estimator through
  :func:`manip_observer.offline.runs.run_many` on ``--jobs`` processes (what ``run_experiment`` does),
  wall time (best of ``--repeat // 2`` batches), as (runs x 11 s) / wall;

at ``physics_rate`` 1500 Hz (the default, one RK4 step per physics period), 750 Hz (a common
multiple of 150 and 250) and 750 Hz with ``max_physics_step`` 4 ms (the package's
run_experiment section: one RK4 step from event to event, 7 per 20 ms instead of 15). Then
whether the paper metrics of the last two stay within their seed spread at 1500 Hz: per metric
and joint, the difference of the seed means in units of the 1500 Hz seed standard deviation
(``within`` when it is at most 1). Then the top entries of a pyinstrument profile of one run.

Usage: ``benchmarks/experiment_speed.py [--seeds N] [--jobs J] [--repeat R] [--quick]``
"""

import argparse
from dataclasses import replace
import resource
import sys
import time
from typing import Dict, List, Optional, Sequence

from common import machine_line, profile_top, table
from manip_observer.config.params import load_arm
from manip_observer.core.plant import Plant
from manip_observer.offline import runs
from manip_observer.offline.closed_loop import ESTIMATOR_NAMES, METRIC_KEYS, Setup, simulate
import numpy as np

#: (physics_rate Hz, max_physics_step s); the first is the reference of the seed spread
CONFIGS = ((1500.0, 0.0), (750.0, 0.0), (750.0, 0.004))


def label(config: tuple) -> str:
    """Return the table's name of a (physics_rate, max_physics_step) pair."""
    rate, most = config
    return f'{rate:g}' + (f' (steps <= {most * 1e3:g} ms)' if most > 0 else '')


def best_times(fn, repeat: int) -> tuple:
    """Return the best wall time and the best CPU time of this process (s) of ``fn()``."""
    wall = cpu = float('inf')
    for _ in range(max(1, repeat)):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        wall = min(wall, time.perf_counter() - t0)
        cpu = min(cpu, time.process_time() - c0)
    return wall, cpu


def per_run(setup: Setup, estimator: str, repeat: int) -> tuple:
    """Return the best (wall, CPU) time (s) of one run, seed 0, in this process."""
    arm = load_arm(setup.urdf_path, setup.joints, setup.rotor_inertia)
    return best_times(lambda: simulate(setup, estimator, 0, arm), repeat)


def plant_alone(setup: Setup, repeat: int) -> tuple:
    """
    Return the best (wall, CPU) time (s) of the run's physics steps alone: its floor.

    The same RK4 steps as the run takes: one per physics period, or (``max_physics_step``)
    from event to event, cut at sample and command times.
    """
    arm = load_arm(setup.urdf_path, setup.joints, setup.rotor_inertia)
    steps = int(round(setup.duration * setup.physics_rate))
    every = {setup.steps_per(setup.publish_rate, 'publish_rate'),
             setup.steps_per(setup.control_rate, 'control_rate')}
    events = sorted({k for e in every for k in range(0, steps + 1, e)} | {steps})
    most = setup.steps_per_advance()
    spans = [min(most, b - a) for a, b in zip(events, events[1:])] if most > 1 else [1] * steps
    q0 = np.asarray(setup.initial_position, dtype=float)

    def body() -> None:
        plant = Plant(arm, q0, None, setup.physics_rate)
        tau = plant.holding_torque()
        for m in spans:
            plant.advance(tau, m)
    return best_times(body, repeat)


def _cpu() -> float:
    """Return the CPU seconds of this process and its finished children (one job runs here)."""
    own = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def batch(setup: Setup, seeds: int, jobs: int) -> tuple:
    """
    Run ``seeds`` seeds of each estimator on ``jobs`` processes.

    :returns: (wall s, CPU s of this process and the workers, metrics per estimator)
    """
    tasks = [(name, setup, name, seed, False) for name in ESTIMATOR_NAMES
             for seed in range(seeds)]
    t0 = time.perf_counter()
    c0 = _cpu()
    results = runs.run_many(tasks, jobs, quiet=True)
    wall = time.perf_counter() - t0
    cpu = _cpu() - c0
    metrics: Dict[str, List[dict]] = {name: [] for name in ESTIMATOR_NAMES}
    for key, m, _ in results:
        metrics[key].append(m)
    return wall, cpu, metrics


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Print the tables and the profile; return 0."""
    p = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    p.add_argument('--seeds', type=int, default=10, help='seeds per batch (%(default)s)')
    p.add_argument('--jobs', type=int, default=2, help='batch processes (%(default)s)')
    p.add_argument('--repeat', type=int, default=5,
                   help='single runs (batches: half as many, at least 1); the best counts '
                        '(%(default)s)')
    p.add_argument('--quick', action='store_true', help='tiny sizes (smoke test only)')
    args = p.parse_args(argv)
    base = Setup.from_params()
    if args.quick:
        base = replace(base, duration=0.5, move_start=0.1, move_duration=0.3)
        args.seeds, args.repeat = 2, 1
    print(f'# experiment_speed: {base.duration:g} s runs, {args.seeds} seeds x '
          f'{len(ESTIMATOR_NAMES)} estimators per batch on {args.jobs} processes; '
          f'{machine_line()}')
    rows = []
    metrics = {}
    for config in CONFIGS:
        rate, most = config
        setup = replace(base, physics_rate=rate, max_physics_step=most)
        timed = [('the plant alone (its RK4 steps)', plant_alone(setup, args.repeat))]
        for name in ESTIMATOR_NAMES:
            timed.append((f'one run, {name}', per_run(setup, name, args.repeat)))
        for what, (wall, cpu) in timed:
            rows.append([label(config), what, f'{wall:.2f}', f'{base.duration / wall:.1f}x',
                         f'{cpu:.2f}', f'{base.duration / cpu:.1f}x'])
        wall = cpu = float('inf')
        for _ in range(max(1, args.repeat // 2)):
            secs, used, metrics[config] = batch(setup, args.seeds, args.jobs)
            wall, cpu = min(wall, secs), min(cpu, used)
        runs = args.seeds * len(ESTIMATOR_NAMES)
        rows.append([label(config), f'batch: {runs} runs on {args.jobs} processes',
                     f'{wall:.2f}', f'{runs * base.duration / wall:.1f}x', f'{cpu:.2f}',
                     f'{runs * base.duration / cpu:.1f}x'])
    print(table(['physics Hz', 'what', 'wall s', 'x real time', 'CPU s',
                 'x real time per CPU s'], rows))
    print('(CPU s: the process\'s own CPU time, the batch\'s summed over its workers: on a '
          'loaded machine the wall time also holds the waits for a core)')

    ref = CONFIGS[0]
    worst = 0.0
    for low in CONFIGS[1:]:
        print(f'\n## paper metrics: {label(low)} against the seed spread at {label(ref)} '
              f'({args.seeds} seeds; |mean {label(low)} - mean {label(ref)}| / std)')
        spread_rows = []
        for name in ESTIMATOR_NAMES:
            for key in METRIC_KEYS:
                a = np.array([m[key] for m in metrics[ref][name]], dtype=float)
                b = np.array([m[key] for m in metrics[low][name]], dtype=float)
                std = a.std(axis=0, ddof=1) if len(a) > 1 else np.full(a.shape[1], np.nan)
                diff = np.abs(b.mean(axis=0) - a.mean(axis=0))
                ratio = diff / std
                worst = max(worst, float(np.nanmax(ratio)))
                for j in range(a.shape[1]):
                    spread_rows.append([name, key, str(j + 1), f'{a[:, j].mean():.5g}',
                                        f'{std[j]:.3g}', f'{b[:, j].mean():.5g}',
                                        f'{diff[j]:.1e}', f'{ratio[j]:.1e}',
                                        'yes' if ratio[j] <= 1.0 else 'NO'])
        print(table(['estimator', 'metric', 'joint', 'mean ref', 'std ref', 'mean',
                     'abs diff', 'diff/std', 'within'], spread_rows))
    print(f'worst diff/std: {worst:.1e}')

    arm = load_arm(base.urdf_path, base.joints, base.rotor_inertia)
    text, total = profile_top(lambda: simulate(base, 'observer', 0, arm), top=16)
    print(f'\n## profile: one run, observer, {label((base.physics_rate, base.max_physics_step))} '
          f'({total:.2f} s under the profiler), top functions by own time')
    print(text)
    return 0


if __name__ == '__main__':
    sys.exit(main())
