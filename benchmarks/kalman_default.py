#!/usr/bin/env python3
"""
The kalman filter's error against its S, replaying the package's sample bags.

Each bag is replayed (``replay_bag --estimator kalman --gains S``) at every S of a log grid;
the error is the replay's ``est_err_rms`` against the bag's ``/joint_states_true``. Prints a
Markdown table per bag: S, the per-joint errors, their mean and the mean over the best mean
(docs/estimators.md quotes it; the package's default S is marked).

usage: benchmarks/kalman_default.py [--grid S ...] [--quick]
"""

import argparse
import contextlib
import io
import json
from pathlib import Path
import sys
import tempfile

from common import erd_robots, ROOT
from manip_observer.cli import replay_bag
from manip_observer.estimators.kalman import DEFAULT_JERK_DENSITY
import numpy as np

GRID = (0.01, 0.03, 0.1, 0.3, 1.0, 3.0, 10.0, 100.0, 1000.0, 3000.0)


def bags() -> list:
    """Return (label, bag, extra replay_bag arguments) of the sample bags with truth."""
    ur5 = erd_robots() / 'ur_description' / 'urdf' / 'ur5_robot.urdf'
    return [('PUMA (paper run)', ROOT / 'bags' / 'puma_paper_sqlite3', []),
            ('UR5 (PD + gravity)', ROOT / 'bags' / 'ur5_pd_gravity_sqlite3',
             ['--urdf', str(ur5)])]


def errors(bag: Path, extra: list, jerk: float, scratch: Path) -> np.ndarray:
    """Return the replay's est_err_rms per joint (rad/s) at S = ``jerk``."""
    out, report = scratch / f'out_{jerk:g}', scratch / f'r_{jerk:g}.json'
    with contextlib.redirect_stdout(io.StringIO()):
        code = replay_bag.main([str(bag), '-o', str(out), '--estimator', 'kalman', '--gains',
                                repr(jerk), '--report', str(report), *extra])
    if code != 0:
        raise SystemExit(f'replay_bag {bag} at S = {jerk:g}: exit {code}')
    return np.asarray(json.loads(report.read_text())['est_err_rms'], dtype=float)


def main() -> None:
    """Print the tables."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    parser.add_argument('--grid', nargs='+', type=float, default=list(GRID))
    parser.add_argument('--quick', action='store_true', help='three S on the PUMA bag only')
    args = parser.parse_args()
    grid = sorted(set(args.grid) | {DEFAULT_JERK_DENSITY})
    todo = bags()
    if args.quick:
        grid, todo = [0.1, DEFAULT_JERK_DENSITY, 3000.0], todo[:1]
    for label, bag, extra in todo:
        with tempfile.TemporaryDirectory() as scratch:
            rows = {s: errors(bag, extra, s, Path(scratch)) for s in grid}
        best = min(float(np.mean(e)) for e in rows.values())
        print(f'\n{label}: `{bag.relative_to(ROOT)}`\n')
        print('| S (rad²/s⁵) | est_err_rms per joint (rad/s) | mean | × best |')
        print('|---|---|---|---|')
        for s, e in rows.items():
            mark = ' (default)' if s == DEFAULT_JERK_DENSITY else ''
            print(f'| {s:g}{mark} | {" ".join(f"{x:.4f}" for x in e)} | {np.mean(e):.4f} '
                  f'| {np.mean(e) / best:.2f} |')
    sys.stdout.flush()


if __name__ == '__main__':
    main()
