"""run_experiment --urdf on example-robot-data's UR5 and Panda: the gain rule and the CLI."""

import json

from arm_urdfs import needs_erd, PANDA, PANDA_ARM, UR5
from manip_observer.cli.run_experiment import main
from manip_observer.config.params import load_arm
from manip_observer.config.paths import default_urdf
from manip_observer.core.safety import check_pd_gains
from manip_observer.studies import arms
import numpy as np
import pytest

#: a short closed loop: 1 s at rest (the move starts 1 s after the first estimate), then 0.5 s
SHORT = ['--seeds', '1', '--duration', '1.5', '--jobs', '1', '--no-figures', '--quiet']


def test_puma_loop_bandwidth_is_the_paper_gains_by_the_rule():
    import pinocchio as pin
    arm = load_arm()
    m = arms.effective_inertia(arm)
    # the reference: Pinocchio's CRBA on the shipped URDF read here, the PUMA's rotor inertia
    # (shoulder 4.71, elbow 0.83 kg m^2) as armature, at the rule's configurations;
    # 1 / (H^-1)_jj by the 2 x 2 closed form (the Schur complement), not by an inverse
    model = pin.buildModelFromUrdf(str(default_urdf()))
    model.armature = np.array([4.71, 0.83])
    data = model.createData()
    schur = []
    for q in arm.configurations():
        h = pin.crba(model, data, q)
        schur.append([h[0, 0] - h[0, 1] ** 2 / h[1, 1], h[1, 1] - h[0, 1] ** 2 / h[0, 0]])
    # float64: a 2 x 2 inverse of entries of order 10 against a Schur complement, ~1e-14
    np.testing.assert_allclose(m, np.min(schur, axis=0), rtol=1e-12)
    # the constant is written from the inertias to the thousandth (a relative rounding of at
    # most 5e-4 / 6.045 and 5e-4 / 1.099), and the bandwidth goes as M^(-1/4) in each: within
    # (8.3e-5 + 4.6e-4) / 4 = 1.4e-4 of the reference's
    omega = np.sqrt(np.sqrt(100.0 / m[0]) * np.sqrt(500.0 / m[1]))
    assert arms.PUMA_LOOP_BANDWIDTH == pytest.approx(omega, rel=1.4e-4)
    # the gains scale with the loop's bandwidth by each estimator's exponent (K ~ omega,
    # S ~ omega^6), from the best gains at the PUMA's bandwidth
    best = {'observer': 3.0, 'kalman': 5.0}
    at_puma = arms.estimator_gains(arms.PUMA_LOOP_BANDWIDTH, ['observer', 'kalman'], best)
    assert at_puma == best
    doubled = arms.estimator_gains(2 * arms.PUMA_LOOP_BANDWIDTH, ['observer', 'kalman'], best)
    assert doubled['observer'] == pytest.approx(2.0 * 3.0, rel=1e-15)
    assert doubled['kalman'] == pytest.approx(2.0 ** 6 * 5.0, rel=1e-15)


@needs_erd
@pytest.mark.parametrize('urdf, joints', [(UR5, None), (PANDA, PANDA_ARM)])
def test_rule_gains_are_critically_damped_on_the_effective_inertia_and_pass(urdf, joints):
    arm = load_arm(str(urdf), joints)
    omega = 9.0
    kp, kd = arms.pd_gains(arm, omega)
    m = np.min([1.0 / np.diag(np.linalg.inv(arm.inertia(q))) for q in arm.configurations()],
               axis=0)
    np.testing.assert_allclose(kp, m * omega ** 2)
    np.testing.assert_allclose(kd, 2.0 * m * omega)
    check_pd_gains(arm, kp, kd, 250.0)          # raises on an unstable sampled loop
    start, goal = arms.start_and_goal(arm)
    assert np.all(goal > arm.lower_limit) and np.all(goal < arm.upper_limit)
    assert np.all(start > arm.lower_limit) and np.all(start < arm.upper_limit)
    assert arms.move_duration(arm, start, goal) >= arms.MIN_MOVE


@needs_erd
@pytest.mark.parametrize('urdf, joints', [(UR5, []), (PANDA, PANDA_ARM)])
def test_cli_urdf_runs_every_estimator_closed_loop(tmp_path, capsys, urdf, joints):
    out = tmp_path / 'arm'
    argv = ['--out', str(out), '--urdf', str(urdf)] + (['--joints'] + joints if joints else [])
    assert main(argv + SHORT) == 0, capsys.readouterr().err
    data = json.loads((out / 'metrics.json').read_text())
    n = 7 if joints else 6
    assert len(data['joints']) == n
    for name in ('observer', 'filtered_diff', 'kalman', 'levant', 'full_order'):
        m = data[name]
        assert m['diverged_runs'] == 0
        assert len(m['pos_err_rms_deg']) == n and all(np.isfinite(m['pos_err_rms_deg']))
        # the arm holds its start for 1 s and starts moving: tracking within a degree
        assert max(m['pos_err_rms_deg']) < 1.0
    assert data['rule']['kp'] == pytest.approx(
        (np.array(data['rule']['effective_inertia']) * data['rule']['omega'] ** 2).tolist())
    text = (out / 'summary.md').read_text()
    assert text.startswith('Rule: omega') and '| pos_err_rms_deg (deg) |' in text


@needs_erd
def test_cli_mismatch_study_on_the_panda_with_its_published_friction(tmp_path, capsys):
    # the plant with Gaz et al.'s friction, the estimators and controller on the URDF's model
    # (no friction), at the rule's gains for the arm
    out = tmp_path / 'mismatch'
    argv = ['--out', str(out), '--study', 'mismatch', '--urdf', str(PANDA), '--joints',
            *PANDA_ARM, '--cases', 'gaz_friction', '--estimators', 'filtered_diff', 'model_kf']
    assert main(argv + SHORT) == 0, capsys.readouterr().err
    data = json.loads((out / 'metrics.json').read_text())
    arm = load_arm(str(PANDA), PANDA_ARM)
    rule = data['rule']
    np.testing.assert_allclose(rule['kp'], arms.pd_gains(arm, arms.PUMA_LOOP_BANDWIDTH)[0])
    assert data['setup']['kp'] == rule['kp'] and data['joints'] == PANDA_ARM
    fd = data['estimators']['filtered_diff']
    assert fd['gains'] == pytest.approx([rule['estimator_gains']['filtered_diff']] * 7)
    for name in ('filtered_diff', 'model_kf'):
        m = data['estimators'][name]['cases']['gaz_friction']
        assert m['diverged_runs'] == 0 and len(m['pos_err_rms_deg']) == 7
        assert all(np.isfinite(m['pos_err_rms_deg']))
    assert (out / 'summary.md').read_text().startswith('Rule: omega')
    # the water case is the PUMA's (config/underwater.yaml): refused on another arm
    assert main(argv[:-4] + ['water'] + SHORT) == 2
    assert 'water' in capsys.readouterr().err


@pytest.mark.parametrize('argv, words', [
    (['--urdf', '/nonexistent/arm.urdf'], 'not found'),
    (['--urdf', str(UR5), '--joints', 'elbow_joint', 'no_such_joint'], 'no_such_joint'),
    (['--joints', 'elbow_joint'], 'only with --urdf'),
    (['--urdf', str(UR5), '--study', 'sweep'], 'only with --study paper'),
    (['--urdf', str(UR5), '--bandwidth', '-1'], '--bandwidth'),
])
def test_cli_bad_urdf_or_joints_exit_2_with_one_line(tmp_path, capsys, argv, words):
    assert main(['--out', str(tmp_path / 'x'), '--quiet'] + argv) == 2
    err = capsys.readouterr().err
    assert err.count('\n') == 1 and words in err, err


def test_cli_a_file_that_is_not_a_urdf_exits_2_with_one_line(tmp_path, capsys):
    bad = tmp_path / 'arm.urdf'
    bad.write_text('<robot name="x"><link name="a"></robot>\n')
    assert main(['--out', str(tmp_path / 'x'), '--quiet', '--urdf', str(bad)]) == 2
    err = capsys.readouterr().err
    assert err.count('\n') == 1 and 'not a usable URDF' in err, err
