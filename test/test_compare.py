"""replay_bag --compare: decimation cross-validation ranks estimators as the ground truth does."""

import itertools
import json
from pathlib import Path

from manip_observer.bag.bagfile import BagWriter, float64_multi_array, joint_state
from manip_observer.cli import replay_bag
from manip_observer.offline.closed_loop import Setup, simulate
from manip_observer.offline.compare import reference_velocity
from manip_observer.offline.replay import compare_bag, ReplaySettings
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
SAMPLE = ROOT / 'bags' / 'puma_paper_sqlite3'
JS = 'sensor_msgs/msg/JointState'
F64 = 'std_msgs/msg/Float64MultiArray'
NAMES = ['observer', 'filtered_diff', 'kalman', 'model_kf']


def run(argv, capsys):
    code = replay_bag.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def write_run_bag(path: Path, run) -> Path:
    """Write a closed-loop run as the nodes would record it (log time = stamp)."""
    names = run.joint_names
    with BagWriter(path, storage='sqlite3') as bag:
        for topic, typ in (('/joint_states', JS), ('/joint_states_true', JS),
                           ('/effort_controller/commands', F64)):
            bag.add_topic(topic, typ)
        events = [(t, 0, i) for i, t in enumerate(run.t_sample)]
        events += [(t, 1, i) for i, t in enumerate(run.t_ctrl)]
        for t, kind, i in sorted(events):
            ns = int(round(t * 1e9))
            if kind == 0:
                bag.write_message('/joint_states', ns, joint_state(ns, names, run.q_meas[i]))
                bag.write_message('/joint_states_true', ns, joint_state(
                    ns, names, run.q_true_s[i], run.v_true_s[i]))
            else:
                bag.write_message('/effort_controller/commands', ns,
                                  float64_multi_array(run.tau[i]))
    return path


def compare(bag: Path, tmp_path: Path, capsys, names=NAMES, extra=()) -> dict:
    report = tmp_path / 'compare.json'
    code, out, err = run([bag, '--compare', *names, '--report', report, *extra], capsys)
    assert code == 0, err
    assert 'rank' in out and all(name in out for name in names)
    return json.loads(report.read_text())['compare']


def assert_agrees_where_separated(c: dict, factor: float = 1.5) -> int:
    """Check the cv ranking of every pair whose ground-truth errors differ by > ``factor``."""
    est = c['estimators']
    truth = {n: float(np.mean(est[n]['est_err_rms'])) for n in est}
    checked = 0
    for a, b in itertools.permutations(est, 2):
        if truth[a] * factor < truth[b]:
            assert est[a]['score'] < est[b]['score'], (a, b, truth, est[a], est[b])
            checked += 1
    return checked


def test_reference_is_exact_on_a_cubic_and_its_noise_is_the_stated_one():
    t = np.arange(0.0, 2.0, 2.0 / 150.0)          # the hidden samples at 75 Hz
    q = np.stack([1.0 + 0.5 * t - 2.0 * t**2 + 0.7 * t**3, np.sin(t)], axis=1)
    t_eval = np.array([0.5, 1.0, 1.5])
    v_ref, w2, _, _ = reference_velocity(t, q, t_eval, 0.1)
    np.testing.assert_allclose(v_ref[:, 0], 0.5 - 4.0 * t_eval + 2.1 * t_eval**2, atol=1e-9)
    # noise: the fit's variance sigma^2 |w|^2 against 4000 noisy draws (3 % is 2.5 standard
    # errors of a variance from 4000 samples)
    rng = np.random.default_rng(2)
    sigma = 1e-3
    draws = [reference_velocity(t, q + sigma * rng.standard_normal(q.shape), t_eval, 0.1)[0]
             for _ in range(4000)]
    measured = np.var(np.array(draws)[:, :, 0], axis=0)
    np.testing.assert_allclose(measured, sigma**2 * w2, rtol=0.06)


def test_ranking_on_the_paper_bag_agrees_with_the_ground_truth(tmp_path, capsys):
    # the paper's run (exact model) with the paper's parameter file (kalman at S = 3000, the
    # worst here): measured cv / truth (rad/s, mean of the joints): model_kf 0.011 / 0.008,
    # filtered_diff 0.042 / 0.040, observer 0.042 / 0.037, kalman 0.099 / 0.093. (At the
    # package's S = 1 the kalman estimate is as smooth as the criterion's reference, and both
    # miss the same fast motion of the closed loop at rest: cv 0.018 against a truth of 0.025)
    paper = ['--params', ROOT / 'config' / 'paper.yaml']
    c = compare(SAMPLE, tmp_path, capsys, extra=paper)
    assert c['ranking'][0] == 'model_kf' and c['ranking'][-1] == 'kalman'
    assert assert_agrees_where_separated(c) >= 4
    # the ground truth beside it is the ordinary replay's est_err_rms
    code, _, err = run([SAMPLE, '-o', tmp_path / 'out', '--estimator', 'kalman', '--report',
                        tmp_path / 'r.json', *paper], capsys)
    assert code == 0, err
    full = json.loads((tmp_path / 'r.json').read_text())['est_err_rms']
    np.testing.assert_allclose(c['estimators']['kalman']['est_err_rms'], full, rtol=1e-12)


def test_ranking_with_a_wrong_model_agrees_with_the_ground_truth(tmp_path, capsys):
    # the forearm twice as heavy as the model: the observer's advantage is gone (truth: observer
    # 0.09 / 0.17 rad/s, filtered_diff 0.03 / 0.05), and the cross-validation says so
    setup = Setup.from_params()
    setup.plant_mass_scale, setup.duration = 2.0, 8.0
    bag = write_run_bag(tmp_path / 'heavy', simulate(setup, 'filtered_diff', 0))
    c = compare(bag, tmp_path, capsys, ['observer', 'filtered_diff'])
    est = c['estimators']
    assert np.mean(est['observer']['est_err_rms']) > 1.5 * np.mean(
        est['filtered_diff']['est_err_rms'])
    assert c['ranking'] == ['filtered_diff', 'observer']
    assert assert_agrees_where_separated(c) == 1


@pytest.mark.parametrize('argv, match', [
    (['--compare', 'observer', '-o', 'x'], 'no bag is written'),
    (['--compare', 'nope'], 'invalid choice'),
    (['--compare', 'observer', '--compare-window', '0'], 'compare-window'),
    ([], 'required'),
])
def test_bad_compare_usage_exits_2_with_one_line(tmp_path, capsys, argv, match):
    code, _, err = run([SAMPLE, *argv], capsys)
    assert code == 2 and match in err
    assert len(err.strip().splitlines()) <= 3    # argparse: usage and the error


def test_compare_bag_takes_settings_and_gives_the_command_lines_ranking(tmp_path, capsys):
    names = ['observer', 'filtered_diff']
    report = tmp_path / 'r.json'
    code, _, err = run([SAMPLE, '--compare', *names, '--report', report], capsys)
    assert code == 0, err
    ranking = compare_bag(ReplaySettings(input=str(SAMPLE), compare=names))
    assert json.loads(json.dumps(ranking)) == json.loads(report.read_text())['compare']
    with pytest.raises(ValueError, match='^compare window: must be > 0 s'):
        compare_bag(ReplaySettings(input=str(SAMPLE), compare=names, compare_window=0.0))
