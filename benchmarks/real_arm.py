#!/usr/bin/env python3
"""
A real arm's log, simulated: the Panda with its published friction, judged as a user would.

The plant is example-robot-data's Panda (its link inertias are those Gaz et al. identified)
with the friction Gaz et al. identified on the real arm (a shifted sigmoid per joint, slope
1.3-1.5 N m s/rad at rest on joints 6-7: ``offline.mismatch.PUBLISHED_FRICTION``). The
estimators and the controller hold the stock URDF (0.003 N m s/rad of viscous friction). The
arm tracks the excitation trajectory for ``--duration`` s under eq. (6) with filtered_diff in
the loop, sampled at ``--rate`` Hz with the paper's potentiometer noise; the log is written as a
bag and cut in two: the first ``--split`` of the time to identify and tune on, the rest to
judge on. Then, with the package's tools:

1. ``identify_model`` on the first part (held-out residual per joint, URDF -> identified);
2. ``tune_estimator`` on the same part with the identified model (no ground truth used);
3. every estimator at its tuned gains replayed over the second part, against the truth;
   filtered_diff swept per joint on the truth of the second part (the bar); model_kf with the
   identified model at its tuned gains and at its default S (from the identified residual).

Usage: benchmarks/real_arm.py [--duration S] [--rate HZ] [--split F] [--seed N] [--out DIR]
"""

import argparse
from dataclasses import replace
import json
from pathlib import Path
import subprocess
import sys
import time

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from benchmarks.common import erd_robots  # noqa: E402, I100
from manip_observer.config.params import load_params, node_params  # noqa: E402
from manip_observer.offline.closed_loop import Setup, simulate  # noqa: E402
from manip_observer.offline.mismatch import plant_for  # noqa: E402
from manip_observer.offline.replay import (  # noqa: E402
    make_pipeline, read_events, ReplaySettings, truth_rms)
from manip_observer.offline.runs import cached_arm  # noqa: E402
from manip_observer.studies import arms, identified  # noqa: E402

JOINTS = [f'panda_joint{i}' for i in range(1, 8)]
BIN = Path(sys.executable).parent


def tool(*args) -> str:
    """Run a package tool; return its stdout (exit on failure, with its stderr)."""
    res = subprocess.run([str(BIN / args[0]), *map(str, args[1:])], capture_output=True,
                         text=True, timeout=3600)
    if res.returncode != 0:
        sys.exit(f'{args[0]} failed: {res.stderr.strip()}')
    return res.stdout + res.stderr


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('--duration', type=float, default=21.0, help='s, the log (default 21)')
    p.add_argument('--rate', type=float, default=125.0,
                   help='Hz, the sampling: a divisor of the 1500 Hz physics (default 125)')
    p.add_argument('--split', type=float, default=0.6, help='identify/tune share (0.6)')
    p.add_argument('--seed', type=int, default=0)
    p.add_argument('--out', default='/tmp/real_arm', help='folder for the bags and files')
    args = p.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    urdf = erd_robots() / 'panda_description' / 'urdf' / 'panda.urdf'
    base = Setup.from_params(None)
    base = replace(base, urdf_path=str(urdf), joints=JOINTS, rotor_inertia=None,
                   publish_rate=args.rate, sample_period=1.0 / args.rate)
    stock = cached_arm(base)
    base, rule = arms.arm_base_setup(base, stock, ['filtered_diff'])
    exc = identified.identification_setup(base, args.duration, 'task')
    exc = arms.set_gain(exc, 'filtered_diff', rule['estimator_gains']['filtered_diff'])
    plant = plant_for('gaz_friction', stock)
    t0 = time.perf_counter()
    run = simulate(exc, 'filtered_diff', args.seed, stock, plant.arm)
    if run.diverged:
        sys.exit('the recording diverged')
    t_split = run.t_sample[0] + args.split * (run.t_sample[-1] - run.t_sample[0])
    train, test = out / 'train_bag', out / 'test_bag'
    for path in (train, test):
        if path.exists():
            sys.exit(f'{path}: exists (choose another --out)')
    identified.write_bag(run, stock, train, t1=t_split)
    identified.write_bag(run, stock, test, t0=t_split)
    print(f'# recorded {args.duration:g} s at {args.rate:g} Hz in {time.perf_counter() - t0:.1f}'
          f' s; train < {t_split:.2f} s <= test; truth |v| max '
          f'{np.round(np.abs(run.v_true_s).max(axis=0), 2).tolist()} rad/s')
    model = out / 'MODEL.yaml'
    t0 = time.perf_counter()
    text = tool('identify_model', train, '-o', model, '--urdf', urdf, '--joints', *JOINTS)
    print(f'# identify_model ({time.perf_counter() - t0:.1f} s):')
    # the residual and friction tables, not the base parameters

    def shown(line: str) -> bool:
        head = line.split()[0] if line.split() else ''
        return not line.startswith('    ') or head == 'joint' or head in JOINTS

    print('\n'.join('  ' + line for line in text.strip().splitlines() if shown(line)))
    tuned = out / 'tuned.yaml'
    t0 = time.perf_counter()
    text = tool('tune_estimator', train, '-o', tuned, '--urdf', urdf, '--joints', *JOINTS,
                '--model-params', model, '--report', tuned.with_suffix('.json'))
    print(f'# tune_estimator ({time.perf_counter() - t0:.1f} s):')
    print('\n'.join('  ' + line for line in text.strip().splitlines()))
    # judge on the second part, against its truth
    ns = ReplaySettings(input=str(test), urdf=str(urdf), joints=JOINTS, model_params=str(model))
    events, truth, _ = read_events(ns)
    observer = node_params(load_params(tuned), 'observer')
    header = [line for line in tuned.read_text().splitlines() if line.startswith('# ranking')]

    package = node_params(load_params(None), 'observer')   # no tuned gains: the defaults

    def err(name, gains, model_params=str(model), params=observer):
        one = replace(ns, estimator=name, gains=gains, model_params=model_params)
        return np.array(truth_rms(events, make_pipeline(one, params), truth))

    grid = np.geomspace(2.0, 0.95 * args.rate, 25)
    sweep = np.array([err('filtered_diff', [float(a)], '') for a in grid])
    bar = sweep.min(axis=0)
    rows = {'filtered_diff swept on the truth': bar}
    report = json.loads(tuned.with_suffix('.json').read_text())
    for name in report['ranking']:
        gains = report['estimators'][name]['gains']
        rows[f'{name} (tuned)'] = err(name, gains)
    rows['model_kf (default S)'] = err('model_kf', None,
                                       params={**package, 'sample_period': 1.0 / args.rate})
    print(f'# est_err_rms on the test part (rad/s), joints 1-7; {header[0][2:] if header else ""}')
    for label, e in rows.items():
        within = np.all(e <= 1.05 * bar)
        print(f'  {label:34s} {np.round(e, 4).tolist()}  mean {np.mean(e):.4f}  '
              f'mean/bar {np.mean(e) / np.mean(bar):.3f}  every joint within 5 %: {within}')
    print(f'  swept a per joint: {np.round(grid[sweep.argmin(axis=0)], 1).tolist()}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
