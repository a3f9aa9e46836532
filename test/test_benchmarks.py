"""Smoke test of benchmarks/: each script runs with ``--quick``, exits 0 and prints its table."""

from pathlib import Path
import subprocess
import sys

import pytest

BENCH = Path(__file__).resolve().parent.parent / 'benchmarks'


@pytest.mark.timeout(60)
@pytest.mark.parametrize('script, expected', [
    ('estimator_step.py', ['| arm (joints) | estimator', '| panda (7)', '## profile:']),
    ('replay_throughput.py', ['| run ', '| replay ', '| floor ', '## profile:']),
    ('experiment_speed.py', ['| physics Hz', '| 750 ', 'diff/std', '## profile:']),
    # with its floor step (a bare publisher process, the observer callback) and the breakdown
    pytest.param('live_latency.py --floor', ['| measurement -> estimate', '| commands (receipt)',
                                             '| observer_node', '| bare hop (stamp',
                                             '| observer callback',
                                             '| observer: arm publish -> its publish'],
                 marks=pytest.mark.live),
    pytest.param('suite_cpu.py', ['| bare_relay ', '| observer_node ', '| record_bag ',
                                  '| the suite ', '| measurement -> relay publish'],
                 marks=pytest.mark.live),
    ('kalman_default.py', ['| S (rad²/s⁵) |', '| 1 (default) |', '| 3000 |']),
    ('levant_default.py', ['| L (rad/s³) |', '| 20 (default) |', '| 60 |']),
])
def test_benchmark_runs(script, expected, tmp_path):
    script, *extra = script.split()
    proc = subprocess.run([sys.executable, str(BENCH / script), '--quick', *extra], cwd=BENCH,
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr[-2000:]
    for text in expected:
        assert text in proc.stdout, f'{script}: {text!r} missing from\n{proc.stdout}'
