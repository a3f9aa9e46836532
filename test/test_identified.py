"""run_experiment --study identified (manip_observer.studies.identified): verdicts, a smoke run."""

from pathlib import Path

from manip_observer.cli.run_experiment import main
from manip_observer.config.params import load_arm
from manip_observer.offline.closed_loop import Setup
from manip_observer.studies import identified
import numpy as np
import pytest


def test_compare_joint_uses_the_larger_of_five_percent_and_two_standard_errors():
    other = np.array([1.0, 1.1, 0.9, 1.0, 1.0])
    # 4 % worse on every seed: no spread of the difference, inside the 5 % margin
    assert identified.compare_joint(other * 1.04, other)['as_good']
    # 6 % worse on every seed: outside it, and the standard error is zero
    v = identified.compare_joint(other * 1.06, other)
    assert not v['as_good'] and v['relative'] == pytest.approx(0.06)
    # 10 % worse on the mean but with a paired difference of spread 0.2: 2 SE = 0.179 > 0.1
    diff = np.array([0.3, -0.1, 0.3, -0.1, 0.1])
    v = identified.compare_joint(other + diff, other)
    se = np.std(diff, ddof=1) / np.sqrt(5)
    assert v['margin'] == pytest.approx(2 * se) and v['as_good']
    # better is always as good
    assert identified.compare_joint(other * 0.5, other)['as_good']


def test_judge_takes_the_best_other_estimator_per_joint():
    seeds = 4
    errors = {'model_kf': np.tile([1.0, 1.0], (seeds, 1)),
              'observer': np.tile([0.5, 2.0], (seeds, 1)),
              'filtered_diff': np.tile([2.0, 0.99], (seeds, 1))}
    v = identified.judge(errors, ['a', 'b'])
    assert v['a']['best_other'] == 'observer' and not v['a']['as_good']
    assert v['b']['best_other'] == 'filtered_diff' and v['b']['as_good']
    assert v['all'] is False


def test_per_joint_points_take_each_joints_best_of_the_usable_points_per_t():
    def point(gains, err, t=None, **kw):
        return dict({'gains': gains, 'correlation_time': t, 'pos_err_rms_deg': err,
                     'diverged_runs': 0, 'refused': '', 'saturated_fraction': 0.0}, **kw)
    pts = [point([1.0], [0.3, 0.1]), point([2.0], [0.2, 0.2]), point([4.0], [0.1, 0.5]),
           point([8.0], [0.05, 0.05], diverged_runs=1)]          # diverged: not usable
    assert identified.per_joint_points(pts, 2) == [{'gains': [4.0, 1.0],
                                                    'correlation_time': None}]
    # one point best on every joint: nothing new
    assert identified.per_joint_points(pts[1:3] + [point([3.0], [0.09, 0.1])], 2) == []
    # model_kf: per-joint gains from the points of one T at a time (T is one for all joints)
    mk = [point([1.0, 1.0], [0.2, 0.2], 1.0), point([5.0, 5.0], [0.1, 0.4], 1.0),
          point([9.0, 9.0], [0.01, 0.01], 10.0, saturated_fraction=1.0),
          point([7.0, 7.0], [0.3, 0.15], 10.0), point([3.0, 3.0], [0.25, 0.3], 10.0)]
    assert identified.per_joint_points(mk, 2) == [
        {'gains': [5.0, 1.0], 'correlation_time': 1.0},
        {'gains': [3.0, 7.0], 'correlation_time': 10.0}]


def test_tuning_grid_is_around_the_documented_best_and_the_residual(tmp_path):
    from manip_observer.estimators.model_kf import disturbance_density
    from manip_observer.studies.sweeps import documented_best
    arm = load_arm()
    arm.torque_residual_rms = np.array([1.0, 0.2])
    grid = identified.tuning_grid('observer', arm)
    gains = [p['gains'][0] for p in grid]
    mid = len(identified.GRID_STEPS) // 2
    assert len(grid) == len(identified.GRID_STEPS)
    assert gains[mid] == pytest.approx(documented_best()['observer'])
    assert gains == sorted(gains) and len(set(gains)) == len(gains)
    mk = identified.tuning_grid('model_kf', arm)
    default = [p for p in mk if p['correlation_time'] == 1.0
               and np.allclose(p['gains'], disturbance_density([1.0, 0.2], 1.0))]
    assert len(mk) == len(identified.MODEL_KF_POINTS) and len(default) == 1


def test_study_smoke_identifies_replays_and_judges(tmp_path):
    # tiny durations: a 10 s identification run (6 s leave too little held out to fit the
    # water), 2 s closed loops; structure, not the figures
    setup = Setup.from_params()
    setup.duration = 2.0
    res = identified.identified_study(setup, ['water'], tmp_path, seeds=2, jobs=2, quiet=True,
                                      ident_duration=10.0, feedforward=True)
    d = res['data']['water']
    ident = d['identification']
    arm = load_arm(model_params=ident['model'])
    assert arm.net_weight is not None          # the arm in water: the net weight was fitted
    assert np.all(np.isfinite(arm.torque_residual_rms))
    # buoyancy is about 25 N m RMS at the shoulder: a fit with the net weight at least halves
    # the dry URDF's residual there on the held-out part (measured: 2.4 against 27 N m)
    assert ident['residual_rms_identified'][0] < 0.5 * ident['residual_rms_urdf'][0]
    assert len(ident['bags']) == identified.SEEDS and all(Path(b).is_dir() for b in ident['bags'])
    for model in ('identified', 'urdf'):
        for name in identified.ESTIMATORS:
            e = d[model][name]
            assert len(e['replay_per_bag']) == identified.SEEDS
            assert np.all(np.isfinite(e['replay_est_err_rms']))
            assert len(e['closed_loop']['per_seed']) == 2
        for metric in ('tracking', 'replay'):
            assert set(d[f'{model}_verdict'][metric]) == {'shoulder', 'elbow', 'all'}
    assert len(d['identified']['model_kf']['sweep']) == len(identified.MODEL_KF_POINTS)
    # the feed-forward variant: model_kf's grid in its own closed loops, judged against the
    # others without model_kf, and not replayed (replay has no loop to close)
    ff = d['identified'][identified.FEEDFORWARD]
    assert len(ff['sweep']) >= len(identified.MODEL_KF_POINTS)
    assert 'replay_gains' not in ff and identified.FEEDFORWARD not in d['urdf']
    assert ff['sweep'][0]['pos_err_rms_deg'] != d['identified']['model_kf']['sweep'][0][
        'pos_err_rms_deg']   # the same points, another controller
    verdict = d['identified_verdict']['tracking_feedforward']
    assert {verdict[j]['best_other'] for j in ('shoulder', 'elbow')} <= {
        'observer', 'filtered_diff', 'kalman'}
    text = identified.identified_markdown(res)
    assert '| water |' in text and 'model_kf vs the best other' in text
    assert 'model_kf + d^ feed-forward' in text and 'with the d^ feed-forward' in text
    # the true-velocity reference: run on the same seeds, beside the identified closed loop
    assert len(d['true_velocity']['per_seed']) == 2 and ' true velocity |' in text
    assert identified.identified_figure(res, tmp_path).is_file()


def test_cli_refuses_a_given_model_and_an_unknown_case(tmp_path, capsys):
    model = tmp_path / 'm.yaml'
    model.write_text('x')
    assert main(['--out', str(tmp_path / 'a'), '--study', 'identified', '--model-params',
                 str(model)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1
    assert main(['--out', str(tmp_path / 'b'), '--study', 'identified', '--cases',
                 'bogus']) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and 'bogus' in err[0]
    assert not (tmp_path / 'b' / 'metrics.json').exists()


def test_tuning_grid_centred_on_another_arms_rule_keeps_the_sweeps_ratios():
    from manip_observer.studies.sweeps import documented_best
    arm = load_arm()
    plain = [p['gains'][0] for p in identified.tuning_grid('kalman', arm)]
    centre = {'kalman': 3.0 * documented_best()['kalman']}
    scaled = [p['gains'][0] for p in identified.tuning_grid('kalman', arm, centre)]
    np.testing.assert_allclose(scaled, 3.0 * np.asarray(plain), rtol=1e-12)
    assert scaled[len(scaled) // 2] == pytest.approx(centre['kalman'])


def test_cli_urdf_only_with_the_paper_identified_and_mismatch_studies(tmp_path, capsys):
    from manip_observer.config.paths import default_urdf
    urdf = str(default_urdf())
    assert main(['--out', str(tmp_path / 'a'), '--study', 'noise', '--urdf', urdf]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and 'paper, identified or mismatch' in err[0]
    assert main(['--out', str(tmp_path / 'b'), '--study', 'identified', '--urdf', urdf,
                 '--cases', 'nominal', 'water']) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and 'water' in err[0]
    assert not (tmp_path / 'b' / 'metrics.json').exists()


def test_rotor_x05_identification_reaches_the_true_parameters_residual(tmp_path):
    # the study's rotor_x0.5 recording (hold-compensated loop): from the continuation's start
    # and from the linear optimum made physical the solver stops at 2.5 N m held-out on the
    # shoulder, 3.3x the true parameters'; the third start (links at the URDF's, the joint
    # terms at the linear optimum's) reaches them
    from dataclasses import replace
    from manip_observer.offline import runs
    from manip_observer.ident.identification import identify, residual_rms
    from manip_observer.ident.dataset import read_recording
    setup = replace(Setup.from_params(), hold_compensation=True)
    bag = tmp_path / 'ident'
    identified._record(identified.identification_setup(setup), 'rotor_x0.5',
                       identified.IDENT_SEED, bag)
    prior = load_arm()
    t, q, tau = read_recording(bag, prior.joint_names)
    res = identify(prior, t, q, tau, holdout=identified.HOLDOUT, offset=False)
    sm, n = res.smoothed, prior.nv
    W = res.regressor.matrix(sm.q, sm.v, sm.a)[res.train_samples * n:]
    truth = res.regressor.theta(runs.cached_plant(setup, 'rotor_x0.5').arm)
    best = residual_rms(W, sm.tau[res.train_samples:], truth)
    assert np.all(res.residual_rms <= 1.1 * best), (res.residual_rms, best)
