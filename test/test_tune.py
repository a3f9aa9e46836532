"""tune_estimator: per-joint gains from a bag without truth, checked against the bag's truth."""

from dataclasses import replace
from pathlib import Path
import subprocess
import sys

from manip_observer.cli import tune_estimator
from manip_observer.config.params import load_params, node_params
from manip_observer.offline import compare, tune
from manip_observer.offline.replay import (make_pipeline, read_events, ReplaySettings,
                                           truth_rms)
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / 'bags' / 'puma_paper_sqlite3'
BIN = Path(sys.executable).parent


def bag_args(**over) -> ReplaySettings:
    return ReplaySettings(input=str(SAMPLE), **over)


@pytest.mark.parametrize('name, fine', [('filtered_diff', np.geomspace(4.0, 40.0, 21)),
                                        ('kalman', np.geomspace(0.003, 30.0, 17))])
def test_half_rate_gains_carried_unchanged_are_near_the_truths_best(name, fine):
    # the rule: the gains chosen at half the rate, without truth, used as they are at the full
    # rate; against the bag's truth they must be within 5 % of the best on a fine grid
    args = bag_args()
    observer = node_params(load_params(None), 'observer')
    events, truth, _ = read_events(args)
    sigma = np.radians(observer['position_noise_stddev_deg'])

    def make(gains):
        return make_pipeline(replace(args, estimator=name, gains=gains), observer)

    chosen = tune.tune_one(events, make, ['shoulder', 'elbow'], sigma, compare.WINDOW,
                           1.0 / 150.0, name)
    tuned = np.array(truth_rms(events, make(chosen['gains']), truth))
    curve = np.array([truth_rms(events, make([float(g)]), truth) for g in fine])
    best = curve.min(axis=0)
    print(f'{name}: tuned {chosen["gains"]} -> {tuned}, truth best {fine[curve.argmin(axis=0)]}'
          f' -> {best}')
    assert np.all(tuned <= 1.05 * best)
    assert not any(chosen['at_end'])


def test_the_file_it_writes_is_a_parameter_file_the_tools_take(tmp_path, capsys):
    out = tmp_path / 'tuned.yaml'
    code = tune_estimator.main([str(SAMPLE), '-o', str(out), '--estimators', 'filtered_diff',
                                'levant'])
    text = capsys.readouterr().out
    assert code == 0
    assert 'filtered_diff' in text and 'levant' in text and f'wrote {out}' in text
    params = load_params(out)                        # as the nodes and replay_bag read it
    observer = node_params(params, 'observer')
    winner = observer['estimator']
    assert winner in ('filtered_diff', 'levant')
    key = 'gains' if winner == 'filtered_diff' else 'levant_gains'
    assert len(observer[key]) == 2 and all(g > 0.0 for g in observer[key])
    assert observer['sample_period'] == pytest.approx(1.0 / 150.0, rel=1e-6)
    head = out.read_text().splitlines()
    assert any(line.startswith('#   shoulder: gain') for line in head)
    assert any(line.startswith('#   elbow: gain') for line in head)
    # the rest of the start file is kept: the controller's section
    assert 'kp' in node_params(params, 'controller')
    replay = subprocess.run([str(BIN / 'replay_bag'), str(SAMPLE), '-o', str(tmp_path / 'r'),
                             '--params', str(out)], capture_output=True, text=True, timeout=120)
    assert replay.returncode == 0, replay.stderr
    assert winner in replay.stdout


def test_a_bag_without_efforts_tunes_the_model_free_ones_and_refuses_a_model(tmp_path, capsys):
    code = tune_estimator.main([str(SAMPLE), '-o', str(tmp_path / 'a.yaml'), '--effort-topic',
                                '/none', '--estimators', 'observer'])
    err = capsys.readouterr().err
    assert code == 2
    assert 'no /none topic; the observer estimator needs effort commands' in err
    assert err.count('\n') == 1
