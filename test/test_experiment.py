"""run_experiment: determinism, the output files and the paper's headline at its gains."""

import json

from manip_observer.cli.run_experiment import main
from manip_observer.config.params import ConfigError
from manip_observer.offline.closed_loop import Setup, simulate
from manip_observer.offline.runs import run_experiment
import numpy as np
import pytest


@pytest.fixture(scope='module')
def paper():
    """Both estimators over the default 10 seeds at the paper's setup (about 20 s)."""
    return run_experiment(Setup.from_params(), seed=0, quiet=True)


def test_same_seed_same_numbers():
    setup = Setup.from_params()
    setup.duration = 2.0
    a = simulate(setup, 'observer', 7)
    b = simulate(setup, 'observer', 7)
    np.testing.assert_array_equal(a.tau, b.tau)
    np.testing.assert_array_equal(a.v_est, b.v_est)
    c = simulate(setup, 'filtered_diff', 7)
    np.testing.assert_array_equal(a.q_meas[0], c.q_meas[0])   # same noise for both methods
    d = simulate(setup, 'observer', 8)
    assert not np.array_equal(a.q_meas, d.q_meas)


def test_event_stepped_plant_keeps_rk4s_order_against_a_finer_integration():
    # The reference: RK4 at 6000 Hz, 8x finer than 750 Hz (its own error 8^4 = 4096x below).
    # RK4's error over a fixed time is C h^4: halving the step (750 -> 1500 Hz) divides it by
    # 2^4 = 16. Stepping from event to event (max_physics_step 4 ms on the 750 Hz grid) takes,
    # per 20 ms, steps of 3, 2, 1, 3, 1, 2, 3 periods; each step's error is C' h^5, so the sum
    # is 795 against 15 one-period steps: 53x the 750 Hz fixed step's error. Bounds: a factor
    # of 2 either way (the closed loop feeds the error back through the controller).
    ref = simulate(Setup(duration=2.0, physics_rate=6000.0), 'observer', 3)

    def error(**kw):
        run = simulate(Setup(duration=2.0, **kw), 'observer', 3)
        assert run.q_true_s.shape == ref.q_true_s.shape and not run.diverged
        return float(np.max(np.abs(run.q_true_s - ref.q_true_s)))  # rad
    fixed_750, fixed_1500 = error(physics_rate=750.0), error(physics_rate=1500.0)
    events = error(physics_rate=750.0, max_physics_step=0.004)
    assert 16 / 2 < fixed_750 / fixed_1500 < 16 * 2
    assert 53 / 2 < events / fixed_750 < 53 * 2
    # the same grid of events at 1500 Hz: the same steps, so the same run
    assert error(physics_rate=1500.0, max_physics_step=0.004) == events


def test_max_physics_step_is_checked():
    with pytest.raises(ConfigError, match='max_physics_step'):
        simulate(Setup(duration=0.1, max_physics_step=-1.0), 'observer', 0)
    # shorter than one physics period: one period per step, the fixed-step run itself
    a = simulate(Setup(duration=0.5, physics_rate=750.0, max_physics_step=1e-4), 'observer', 0)
    b = simulate(Setup(duration=0.5, physics_rate=750.0), 'observer', 0)
    np.testing.assert_array_equal(a.q_true_s, b.q_true_s)


def test_paper_headline_observer_tracks_better_on_both_joints(paper):
    obs, fd = paper['observer'], paper['filtered_diff']
    assert len(obs['per_seed']) == 10
    assert obs['diverged_runs'] == 0 and fd['diverged_runs'] == 0
    for j in range(2):
        assert obs['pos_err_rms_deg'][j] < fd['pos_err_rms_deg'][j]
        assert obs['vel_err_rms'][j] < fd['vel_err_rms'][j]


def test_metrics_have_the_contract_keys(paper):
    for name in ('observer', 'filtered_diff'):
        m = paper[name]
        for key in ('pos_err_rms_deg', 'vel_err_rms', 'est_err_rms', 'dtau_rms'):
            assert len(m[key]) == 2 and all(np.isfinite(m[key]))
            assert len(m[key + '_std']) == 2
            assert all(len(s[key]) == 2 for s in m['per_seed'])


def test_cli_writes_metrics_summary_and_figures(tmp_path, capsys):
    out = tmp_path / 'exp'
    assert main(['--out', str(out), '--seeds', '2', '--seed', '3', '--quiet']) == 0
    metrics = json.loads((out / 'metrics.json').read_text())
    assert metrics['seeds'] == [3, 4]
    assert set(metrics) >= {'observer', 'filtered_diff', 'claims'}
    for name in ('fig2_torques.png', 'fig3_filtered_diff_joint1.png', 'fig4_observer_joint1.png'):
        assert (out / name).stat().st_size > 10000
    assert '| pos_err_rms_deg (deg) | shoulder |' in (out / 'summary.md').read_text()
    # same seed, same numbers
    out2 = tmp_path / 'exp2'
    assert main(['--out', str(out2), '--seeds', '2', '--seed', '3', '--quiet',
                 '--no-figures']) == 0
    assert json.loads((out2 / 'metrics.json').read_text())['observer'] == metrics['observer']


def test_cli_bad_input_exits_2_with_one_line(tmp_path, capsys):
    assert main(['--out', str(tmp_path / 'x'), '--seeds', '0']) == 2
    err = capsys.readouterr().err
    assert err.count('\n') == 1 and 'seeds' in err
    bad = tmp_path / 'bad.yaml'
    bad.write_text('controller: [1, 2\n')
    assert main(['--out', str(tmp_path / 'y'), '--params', str(bad)]) == 2
    err = capsys.readouterr().err
    assert err.count('\n') == 1 and 'bad.yaml' in err
    assert main(['--params']) == 2


def test_shared_sensor_keys_are_read_and_the_sim_noise_follows(tmp_path):
    default = Setup.from_params()
    assert default.sample_period == pytest.approx(1.0 / 150.0)
    assert default.noise_stddev_deg == default.position_noise_stddev_deg == 0.0818
    p = tmp_path / 'p.yaml'
    p.write_text('/**:\n  ros__parameters:\n    position_noise_stddev_deg: 0.2\n'
                 '    sample_period: 0.01\n')
    s = Setup.from_params(str(p))
    assert (s.noise_stddev_deg, s.position_noise_stddev_deg, s.sample_period) == (0.2, 0.2, 0.01)
    p.write_text('/**:\n  ros__parameters:\n    position_noise_stddev_deg: 0.2\n'
                 'sim_arm:\n  ros__parameters:\n    noise_stddev_deg: 0.05\n')
    assert Setup.from_params(str(p)).noise_stddev_deg == 0.05    # set: it no longer follows


def test_the_observer_sections_guards_and_effort_source_reach_the_experiment(tmp_path):
    p = tmp_path / 'p.yaml'
    p.write_text('observer:\n  ros__parameters:\n    outlier_sigmas: 0.5\n'
                 '    max_velocity: [0.05]\n    effort_source: joint_states\n'
                 'controller:\n  ros__parameters:\n    outlier_sigmas: 9.0\n'
                 'run_experiment:\n  ros__parameters:\n    duration: 1.5\n')
    s = Setup.from_params(str(p))
    # the pipeline's keys are the observer's, not the controller's (it declares them too)
    assert (s.outlier_sigmas, s.max_velocity, s.effort_source) == (0.5, [0.05], 'joint_states')
    base = Setup.from_params()
    base.duration = 1.5
    gated = simulate(s, 'observer', 0)
    plain = simulate(base, 'observer', 0)
    assert gated.rejected.get('outlier', 0) > 0 and not plain.rejected
    # the measured effort: the applied torque at each sample, not the commands at theirs
    s.outlier_sigmas, s.max_velocity = base.outlier_sigmas, base.max_velocity
    measured = simulate(s, 'observer', 0)
    assert not measured.rejected and not measured.diverged
    assert not np.array_equal(measured.v_est, plain.v_est)
    np.testing.assert_array_equal(measured.q_meas[0], plain.q_meas[0])  # the same start


@pytest.mark.parametrize('change, words', [
    ({'kp': [1e12, 500.0]}, 'unstable'),
    ({'kd': [55.0, 400.0], 'gains': [140.0, 140.0]}, 'noise torque'),
    ({'goal_position': [5.0, 4.0]}, 'outside its URDF limits'),
])
def test_unsafe_settings_need_the_explicit_flag(change, words):
    from manip_observer.core.safety import SafetyError
    setup = Setup(duration=0.2, **change)
    with pytest.raises(SafetyError, match=words):
        simulate(setup, 'observer', 0)
    setup.allow_unsafe_gains = True              # a study that runs it on purpose says so
    simulate(setup, 'observer', 0)


def test_true_velocity_reference_feeds_the_controller_the_plants_velocity():
    # with the reference on, the controller never sees the estimate: two estimators give the
    # same motion to the bit (and their own, different, estimates); without it they differ
    from dataclasses import replace
    setup = replace(Setup.from_params(), duration=2.0, move_start=0.2)
    ref = replace(setup, true_velocity=True)
    a, b = simulate(ref, 'observer', 0), simulate(ref, 'filtered_diff', 0)
    np.testing.assert_array_equal(a.q_true, b.q_true)
    np.testing.assert_array_equal(a.tau, b.tau)
    assert not np.allclose(a.v_est[1:], b.v_est[1:])
    c, d = simulate(setup, 'observer', 0), simulate(setup, 'filtered_diff', 0)
    assert not np.array_equal(c.q_true, d.q_true)


def test_hold_compensation_removes_the_sample_and_hold_error():
    # exact model, no noise, the true velocity: eq. (6) on the latest measurement lags the arm
    # by the measurement's age plus half the 4 ms hold (measured 0.044 / 0.049 deg RMS over the
    # 11 s run); at the hold's middle with the state carried there, what is left is the
    # extrapolation's error (measured 1e-4 / 3e-5 deg)
    from dataclasses import replace
    setup = replace(Setup.from_params(), duration=6.0, noise_stddev_deg=0.0, true_velocity=True)
    plain = simulate(setup, 'observer', 0).metrics()['pos_err_rms_deg']
    held = simulate(replace(setup, hold_compensation=True), 'observer', 0).metrics()
    assert min(plain) > 0.03, plain
    assert max(held['pos_err_rms_deg']) < 0.003, held['pos_err_rms_deg']
    # and with the sensor's noise and the observer's estimate it still halves the error
    noisy = replace(setup, noise_stddev_deg=0.0818, true_velocity=False)
    a = np.mean([simulate(noisy, 'observer', s).metrics()['pos_err_rms_deg'] for s in (0, 1)],
                axis=0)
    b = np.mean([simulate(replace(noisy, hold_compensation=True), 'observer', s).metrics()[
        'pos_err_rms_deg'] for s in (0, 1)], axis=0)
    assert np.all(b < 0.7 * a), (a, b)


@pytest.mark.parametrize('key', ['hold_compensation', 'disturbance_feedforward'])
def test_controller_switches_must_be_booleans(tmp_path, key):
    path = tmp_path / 'p.yaml'
    path.write_text(f'controller:\n  ros__parameters:\n    {key}: 1\n')
    with pytest.raises(ConfigError, match=key):
        Setup.from_params(str(path))
    path.write_text(f'controller:\n  ros__parameters:\n    {key}: true\n')
    assert getattr(Setup.from_params(str(path)), key) is True


def feedforward_tracking(setup, estimator, ff):
    """Return the runs of seeds 0 and 1 with the feed-forward ``ff``, and their mean tracking."""
    from dataclasses import replace
    runs = [simulate(replace(setup, disturbance_feedforward=ff), estimator, s) for s in (0, 1)]
    return runs, np.mean([r.metrics()['pos_err_rms_deg'] for r in runs], axis=0)


def test_disturbance_feedforward_cancels_a_wrong_forearm_mass_for_model_kf_only():
    # the forearm 1.5 x heavier than the model: the observer's loop tracks to 6.6 / 0.82 deg
    # RMS, model_kf's (d a random walk) to 5.1 / 0.41; cancelling model_kf's d^ brings that
    # to 0.92 / 0.17 (2 seeds, 6 s). An estimator without d^ runs eq. (6) alone, unchanged
    from dataclasses import replace
    setup = replace(Setup.from_params(), duration=6.0, plant_mass_scale=1.5,
                    model_kf_correlation_time=float('inf'))
    (obs, _), (obs_ff, _) = (feedforward_tracking(setup, 'observer', False),
                             feedforward_tracking(setup, 'observer', True))
    for a, b in zip(obs, obs_ff):
        np.testing.assert_array_equal(a.tau, b.tau)
    (_, plain), (runs, cancelled) = (feedforward_tracking(setup, 'model_kf', False),
                                     feedforward_tracking(setup, 'model_kf', True))
    assert not any(r.diverged for r in runs)
    assert np.all(cancelled < 0.5 * plain), (plain, cancelled)


def test_disturbance_feedforward_with_an_exact_model_costs_the_panda_little():
    # the Panda under the any-arm rule, its exact model: d^ has nothing to cancel, only its
    # error to add. The rule's gains leave joints 1 and 3 turning together at 0.87 rad/s with
    # a damping ratio of 0.09, so a d^ that lags the motion shows there first. Measured (2
    # seeds, 3 s, S = M_j^2 rad^2/s^5 per joint, deg RMS): joints 1 / 3 0.040 / 0.099 without
    # the feed-forward, 0.035 / 0.074 with it, the other joints at most 1.25x. With the
    # prediction's acceleration at the interval's start instead, the feed-forward would make
    # joints 1 / 3 2.8x / 2.2x worse
    from dataclasses import replace
    from manip_observer.studies import arms
    from manip_observer.offline.runs import cached_arm
    from test_any_arm import PANDA, PANDA_ARM
    base = replace(Setup(), urdf_path=str(PANDA), joints=PANDA_ARM, hold_compensation=True,
                   duration=3.0)
    setups, rule = arms.arm_setups(base, cached_arm(base), ['model_kf'])
    setup = replace(setups['model_kf'],
                    model_kf_gains=(np.array(rule['effective_inertia']) ** 2).tolist())
    (runs, plain), (runs_ff, cancelled) = (feedforward_tracking(setup, 'model_kf', False),
                                           feedforward_tracking(setup, 'model_kf', True))
    assert not any(r.diverged for r in runs + runs_ff)
    ratio = cancelled / plain
    print(f'Panda, exact model: without {plain}, with the feed-forward {cancelled} deg')
    assert np.all(ratio[[0, 2]] < 1.2), ratio
    assert np.all(ratio < 1.5), ratio
