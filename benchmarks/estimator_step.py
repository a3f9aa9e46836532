#!/usr/bin/env python3
"""
Estimator step: microseconds per ``update`` and per pipeline sample, against one ``pin.aba``.

For the PUMA (shipped URDF, 2 joints), example-robot-data's UR5 (6) and Panda (7, fingers
locked) and every estimator of :data:`manip_observer.estimators.ESTIMATORS` (plus the Kalman
filter on its steady-state-gain path), on a 150 Hz sampled sinusoidal motion of every joint
with white position noise and the exact inverse-dynamics effort, commanded at 250 Hz:

* ``aba``: one ``pin.aba(model, data, q, v, tau)`` call on a state of that motion, the floor;
* ``op``: one numpy ``a + b`` of two arrays of the arm's size, the cost of any one small-array
  numpy call (the call, not the arithmetic); ``pipeline/op`` is what a pipeline sample costs in
  such calls;
* ``update``: :meth:`VelocityEstimator.update` per sample;
* ``pipeline``: one :meth:`EstimationPipeline.add_joint_state` sample plus the 250 Hz
  :meth:`~EstimationPipeline.add_effort` calls that fall between two samples (5 per 3 samples),
  i.e. what a 150 Hz observer pays per sample; ``add_joint_state`` alone is its own column.

Each figure is the fastest chunk of ``--chunk`` consecutive samples (or aba calls) over
``--repeat`` passes of ``--samples`` samples, all in this one process: on a shared, loaded
machine a short chunk is the one measure that some chunks escape the other load (timeit's
"best of" idea); the ratios compare figures taken the same way, minutes apart at most. Then the
top entries of a pyinstrument profile of the pipeline running the observer on the PUMA and
on the Panda.

Usage: ``benchmarks/estimator_step.py [--samples N] [--repeat R] [--chunk C] [--quick]``
"""

import argparse
import sys
import time
from typing import List, Optional, Sequence

from common import (arms, best_of, CONTROL_PERIOD, machine_line, profile_top, SAMPLE_PERIOD,
                    table)
from manip_observer.bag.bagfile import ns_to_sec
from manip_observer.core.model import ArmModel
from manip_observer.estimators import ESTIMATORS, make_estimator
from manip_observer.runtime.pipeline import EstimationPipeline
import numpy as np
import pinocchio as pin

#: the rows: (label, estimator name, options)
VARIANTS = [(name, name, {}) for name in ESTIMATORS]
VARIANTS.insert(VARIANTS.index(('kalman', 'kalman', {})) + 1,
                ('kalman (steady state)', 'kalman', {'steady_state': True}))
NOISE = np.deg2rad(0.0818)  # rad, the potentiometer's sigma


class Motion:
    """A sampled motion of every joint: stamps, noisy positions, and the 250 Hz efforts."""

    def __init__(self, arm: ArmModel, samples: int, seed: int = 0):
        """
        Sample q(t) = q_mid + 0.2 sin(2 pi f_j t) rad at 150 Hz; the effort at 250 Hz.

        :param arm: the arm
        :param samples: how many joint-state samples
        :param seed: the noise seed
        """
        n = arm.nv
        low = np.where(np.isfinite(arm.lower_limit), arm.lower_limit, -np.pi)
        high = np.where(np.isfinite(arm.upper_limit), arm.upper_limit, np.pi)
        mid = 0.5 * (low + high)
        freq = 0.3 + 0.1 * np.arange(n)  # Hz
        w = 2.0 * np.pi * freq

        def state(t: float):
            q = mid + 0.2 * np.sin(w * t)
            v = 0.2 * w * np.cos(w * t)
            a = -0.2 * w**2 * np.sin(w * t)
            return q, v, a

        rng = np.random.default_rng(seed)
        self.names = list(arm.joint_names)
        self.stamps_ns = [int(round(i * SAMPLE_PERIOD * 1e9)) for i in range(samples)]
        self.t = [ns_to_sec(ns) for ns in self.stamps_ns]  # s, as the replay converts them
        self.q = [state(t)[0] + NOISE * rng.standard_normal(n) for t in self.t]
        self.tau_at_sample = [arm.inverse_dynamics(*state(t)) for t in self.t]
        end = self.t[-1]
        self.t_ctrl = [ns_to_sec(int(round(i * CONTROL_PERIOD * 1e9)))
                       for i in range(int(end / CONTROL_PERIOD) + 1)]
        self.tau_ctrl = [arm.inverse_dynamics(*state(t)) for t in self.t_ctrl]
        # one state of the motion for the aba floor (Pinocchio order is the joint order here)
        self.aba_state = (state(0.37)[0], state(0.37)[1], self.tau_ctrl[len(self.t_ctrl) // 3])
        # events in time order: a command at the same instant as a sample comes after it
        events = [(t, 0, i) for i, t in enumerate(self.t)]
        events += [(t, 1, i) for i, t in enumerate(self.t_ctrl)]
        self.events = sorted(events)


def time_aba(arm: ArmModel, motion: Motion, chunk: int, repeat: int) -> float:
    """Return µs per ``pin.aba`` call on the motion's state: the best of ``repeat`` chunks."""
    model, data = arm.model, arm.model.createData()
    q, v, tau = (np.ascontiguousarray(x) for x in motion.aba_state)
    assert arm.in_pin_order, 'the benchmark arms are in Pinocchio order'
    aba = pin.aba

    def body() -> None:
        for _ in range(chunk):
            aba(model, data, q, v, tau)
    return best_of(body, repeat) / chunk * 1e6


def time_op(n: int, chunk: int, repeat: int) -> float:
    """Return µs per numpy ``a + b`` on two ``n``-element arrays: the best of ``repeat`` chunks."""
    a, b = np.linspace(0.1, 0.7, n), np.linspace(0.2, 0.9, n)

    def body() -> None:
        for _ in range(chunk):
            a + b
    return best_of(body, repeat) / chunk * 1e6


def time_update(arm: ArmModel, motion: Motion, name: str, options: dict, chunk: int,
                repeat: int) -> float:
    """Return µs per :meth:`VelocityEstimator.update`: the best chunk of ``repeat`` passes."""
    best = float('inf')
    t, q, tau = motion.t, motion.q, motion.tau_at_sample
    clock = time.perf_counter
    for _ in range(max(1, repeat)):
        est = make_estimator(name, arm, unsafe=True, **options)
        est.update(t[0], q[0], None)   # the start, not timed
        update = est.update
        for first in range(1, len(t) - chunk + 1, chunk):
            t0 = clock()
            for i in range(first, first + chunk):
                update(t[i], q[i], tau[i - 1])
            best = min(best, clock() - t0)
    return best / chunk * 1e6


def run_pipeline(pipe: EstimationPipeline, motion: Motion, chunk: int = 0) -> tuple:
    """
    Feed ``motion`` through ``pipe``, timing it in chunks of ``chunk`` samples (0: whole).

    :returns: (best chunk s, best chunk's s in add_joint_state, estimates returned)
    """
    names, t, q = motion.names, motion.t, motion.q
    t_ctrl, tau_ctrl = motion.t_ctrl, motion.tau_ctrl
    add_js, add_effort = pipe.add_joint_state, pipe.add_effort
    clock = time.perf_counter
    best_total = best_js = float('inf')
    accepted = 0
    samples = in_js = 0.0
    start = clock()
    for _, kind, i in motion.events:
        if kind:
            add_effort(t_ctrl[i], tau_ctrl[i])
        else:
            t0 = clock()
            est = add_js(t[i], names, q[i])
            in_js += clock() - t0
            accepted += est is not None
            samples += 1
            if samples == chunk:
                now = clock()
                best_total, best_js = min(best_total, now - start), min(best_js, in_js)
                samples, in_js, start = 0, 0.0, now
    if not chunk:
        best_total, best_js = clock() - start, in_js
    return best_total, best_js, accepted


def time_pipeline(arm: ArmModel, motion: Motion, name: str, options: dict, chunk: int,
                  repeat: int) -> tuple:
    """
    Return µs per sample (efforts included), µs per add_joint_state, and the pipeline's counts.

    The best chunk of ``chunk`` samples over ``repeat`` fresh pipelines each fed the motion.
    """
    best_total = best_js = float('inf')
    pipe = None
    for _ in range(max(1, repeat)):
        pipe = EstimationPipeline(arm, name, unsafe=True, options=options)
        total, in_js, accepted = run_pipeline(pipe, motion, chunk)
        best_total, best_js = min(best_total, total), min(best_js, in_js)
    notes = dict(pipe.rejected)
    notes.update({k: v for k, v in pipe.events.items() if v})
    return best_total / chunk * 1e6, best_js / chunk * 1e6, accepted, notes


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Print the table and the profile; return 0."""
    p = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    p.add_argument('--samples', type=int, default=3000, help='samples per run (%(default)s)')
    p.add_argument('--repeat', type=int, default=3, help='passes (%(default)s)')
    p.add_argument('--chunk', type=int, default=50,
                   help='samples (or aba calls) per timed chunk; the best chunk counts '
                        '(%(default)s)')
    p.add_argument('--profile-samples', type=int, default=30000,
                   help='samples of the profiled pipeline runs (%(default)s; 0: none)')
    p.add_argument('--arms', nargs='+', choices=('puma', 'ur5', 'panda'),
                   help='only these arms (default: all)')
    p.add_argument('--estimators', nargs='+', choices=[v[0] for v in VARIANTS],
                   metavar='NAME', help='only these rows (default: all)')
    p.add_argument('--quick', action='store_true', help='tiny sizes (smoke test only)')
    args = p.parse_args(argv)
    if args.quick:
        args.samples, args.repeat, args.chunk, args.profile_samples = 60, 1, 20, 300
    period_us = SAMPLE_PERIOD * 1e6
    print(f'# estimator_step: {args.repeat} passes of {args.samples} samples, best chunk of '
          f'{args.chunk}; {machine_line()}')
    header = ['arm (joints)', 'estimator', 'aba µs', 'update µs', 'update/aba',
              'pipeline µs', 'pipeline/aba', 'add_joint_state µs', '% of 6.7 ms',
              'op µs', 'pipeline/op', 'accepted']
    rows: List[List[str]] = []
    notes: List[str] = []
    motions = {}
    for arm_name, arm in arms(args.arms).items():
        motion = motions[arm_name] = Motion(arm, args.samples)
        for label, name, options in VARIANTS:
            if args.estimators and label not in args.estimators:
                continue
            # aba beside each row, the same number of chunks: under the same load
            aba_us = time_aba(arm, motion, args.chunk, args.repeat * args.samples // args.chunk)
            op_us = time_op(arm.nv, args.chunk, args.repeat * args.samples // args.chunk)
            up_us = time_update(arm, motion, name, options, args.chunk, args.repeat)
            pipe_us, js_us, accepted, counts = time_pipeline(arm, motion, name, options,
                                                             args.chunk, args.repeat)
            rows.append([f'{arm_name} ({arm.nv})', label, f'{aba_us:.2f}', f'{up_us:.2f}',
                         f'{up_us / aba_us:.1f}x', f'{pipe_us:.2f}',
                         f'{pipe_us / aba_us:.1f}x', f'{js_us:.2f}',
                         f'{100.0 * pipe_us / period_us:.2f} %', f'{op_us:.2f}',
                         f'{pipe_us / op_us:.0f}',
                         f'{accepted}/{len(motion.t)}'])
            if counts:
                notes.append(f'{arm_name} {label}: {counts}')
    print(table(header, rows))
    for line in notes:
        print(f'  guards: {line}')
    print('\n(pipeline = add_joint_state + the 250 Hz add_effort calls between two samples; '
          '% of the 150 Hz sample period is of the pipeline figure)')

    for arm_name, arm in (arms(['puma', 'panda']) if args.profile_samples > 0 else {}).items():
        motion = Motion(arm, args.profile_samples, seed=1)
        pipe = EstimationPipeline(arm, 'observer', unsafe=True)
        text, total = profile_top(lambda: run_pipeline(pipe, motion), top=18)
        print(f'\n## profile: pipeline, observer, {arm_name}, {args.profile_samples} samples '
              f'({total * 1e6 / args.profile_samples:.1f} µs/sample under the profiler), '
              'top functions by own time')
        print(text)
    return 0


if __name__ == '__main__':
    sys.exit(main())
