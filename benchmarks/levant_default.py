#!/usr/bin/env python3
"""
Levant's differentiator's error against its L, replaying the package's sample bags.

Each bag is replayed (``replay_bag --estimator levant --gains L``) at every L of a log grid;
the error is the replay's ``est_err_rms`` against the bag's ``/joint_states_true``. Prints a
Markdown table per bag: L, the per-joint errors, their mean and the mean over the best mean
(docs/estimators.md quotes it; the package's default L is marked).

usage: benchmarks/levant_default.py [--grid L ...] [--quick]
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
from manip_observer.config.params import load_arm
from manip_observer.estimators import LevantDifferentiator
import numpy as np

GRID = (1.0, 2.0, 3.0, 5.0, 10.0, 15.0, 30.0, 50.0, 100.0, 300.0, 600.0, 1000.0)


def bags() -> list:
    """Return (label, bag, extra replay_bag arguments) of the sample bags with truth."""
    ur5 = erd_robots() / 'ur_description' / 'urdf' / 'ur5_robot.urdf'
    return [('PUMA (paper run)', ROOT / 'bags' / 'puma_paper_sqlite3', []),
            ('UR5 (PD + gravity)', ROOT / 'bags' / 'ur5_pd_gravity_sqlite3',
             ['--urdf', str(ur5)])]


def errors(bag: Path, extra: list, lip: float, scratch: Path) -> np.ndarray:
    """Return the replay's est_err_rms per joint (rad/s) at L = ``lip``."""
    out, report = scratch / f'out_{lip:g}', scratch / f'r_{lip:g}.json'
    with contextlib.redirect_stdout(io.StringIO()):
        code = replay_bag.main([str(bag), '-o', str(out), '--estimator', 'levant', '--gains',
                                repr(lip), '--report', str(report), *extra])
    if code != 0:
        raise SystemExit(f'replay_bag {bag} at L = {lip:g}: exit {code}')
    return np.asarray(json.loads(report.read_text())['est_err_rms'], dtype=float)


def main() -> None:
    """Print the tables."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    parser.add_argument('--grid', nargs='+', type=float, default=list(GRID))
    parser.add_argument('--quick', action='store_true', help='three L on the PUMA bag only')
    args = parser.parse_args()
    default = float(LevantDifferentiator(load_arm()).default_gains()[0])   # rad/s^3
    grid = sorted(set(args.grid) | {default})
    todo = bags()
    if args.quick:
        grid, todo = [default / 3.0, default, 3.0 * default], todo[:1]
    for label, bag, extra in todo:
        with tempfile.TemporaryDirectory() as scratch:
            rows = {lip: errors(bag, extra, lip, Path(scratch)) for lip in grid}
        best = min(float(np.mean(e)) for e in rows.values())
        print(f'\n{label}: `{bag.relative_to(ROOT)}`\n')
        print('| L (rad/s³) | est_err_rms per joint (rad/s) | mean | × best |')
        print('|---|---|---|---|')
        for lip, e in rows.items():
            mark = ' (default)' if lip == default else ''
            print(f'| {lip:g}{mark} | {" ".join(f"{x:.4f}" for x in e)} | {np.mean(e):.4f} '
                  f'| {np.mean(e) / best:.2f} |')
    sys.stdout.flush()


if __name__ == '__main__':
    main()
