#!/usr/bin/env python3
"""
Lockstep runs beside busy processes, each compared with the first: the same run or not.

Runs ``scripts/launch.sh --lockstep --duration S --record BAG`` ``--runs`` times for each
number of busy processes in ``--busy`` (each busy process a ``while True: pass`` loop, started
before the run and killed after it), and compares every bag with the first run's
(:func:`manip_observer.bag.same_run.differences`: header stamps and payloads of the joint-state
topics, every command in order). Prints one line per run and exits 1 when any run differs or
fails. Extra arguments after ``--`` go to launch.sh.

Usage: ``scripts/lockstep_runs.py [--runs N] [--busy 0,1,2] [--duration S] [--out DIR]``
(default 5 runs each beside 0, 1 and 2 busy processes, 8 s, a new temporary folder).
"""

import argparse
from pathlib import Path
import subprocess
import sys
import tempfile
import time

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from manip_observer.bag.same_run import differences, run_content  # noqa: E402

LAUNCH = ROOT / 'scripts' / 'launch.sh'
RUN_TIMEOUT = 600.0   # s of wall time one run may take (a loaded machine runs it slower)


def launch(bag: Path, duration: float, extra: list) -> subprocess.CompletedProcess:
    """Run one lockstep launch into ``bag``; return the finished process."""
    return subprocess.run(['bash', str(LAUNCH), '--lockstep', '--duration', f'{duration:g}',
                           '--record', str(bag), *extra], capture_output=True, text=True,
                          timeout=RUN_TIMEOUT)


def busy(count: int) -> list:
    """Start ``count`` busy loops; return their processes."""
    return [subprocess.Popen([sys.executable, '-c', 'while True: pass']) for _ in range(count)]


def stop(procs: list) -> None:
    """Kill the busy loops started by :func:`busy`, each by its own process."""
    for proc in procs:
        proc.kill()
    for proc in procs:
        proc.wait(timeout=10)


def main() -> int:
    """Run the lockstep runs and compare them; return the exit code."""
    argv = sys.argv[1:]
    extra = argv[argv.index('--') + 1:] if '--' in argv else []
    own = argv[:argv.index('--')] if '--' in argv else argv
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    parser.add_argument('--runs', type=int, default=5, help='runs per busy count (default 5)')
    parser.add_argument('--busy', default='0,1,2',
                        help='comma-separated numbers of busy processes (default 0,1,2)')
    parser.add_argument('--duration', type=float, default=8.0,
                        help='s of simulated time per run (default 8)')
    parser.add_argument('--out', type=Path, default=None,
                        help='folder for the bags (default: a new temporary folder)')
    args = parser.parse_args(own)
    try:
        counts = [int(x) for x in args.busy.split(',') if x.strip()]
    except ValueError:
        parser.error(f'--busy {args.busy}: not a comma-separated list of integers')
    if args.runs < 1 or not counts or min(counts) < 0:
        parser.error('--runs and --busy: at least one run, no negative count')
    out = args.out or Path(tempfile.mkdtemp(prefix='lockstep-runs-'))
    out.mkdir(parents=True, exist_ok=True)
    print(f'bags in {out}', flush=True)
    reference = None
    failed = equal = 0
    for count in counts:
        for k in range(args.runs):
            bag = out / f'busy{count}-run{k}'
            loops = busy(count)
            t0 = time.monotonic()
            try:
                res = launch(bag, args.duration, extra)
            finally:
                stop(loops)
            wall = time.monotonic() - t0
            if res.returncode != 0:
                failed += 1
                print(f'busy {count} run {k}: launch.sh exited {res.returncode} after '
                      f'{wall:.0f} s\n{res.stderr[-2000:]}', flush=True)
                continue
            content = run_content(bag)
            counts_line = ', '.join(f'{t} {len(v)}' for t, v in sorted(content.items()))
            if reference is None:
                reference = (bag, content)
                print(f'busy {count} run {k}: the reference ({wall:.0f} s; {counts_line})',
                      flush=True)
                continue
            lines = differences(reference[1], content)
            failed += bool(lines)
            equal += not lines
            verdict = 'equal to the reference' if not lines else 'DIFFERS: ' + '; '.join(lines)
            print(f'busy {count} run {k}: {verdict} ({wall:.0f} s)', flush=True)
    print(f'{equal} of {equal + failed} runs equal to the reference '
          f'{reference[0] if reference else "(none: every run failed)"}')
    return 1 if failed or reference is None else 0


if __name__ == '__main__':
    sys.exit(main())
