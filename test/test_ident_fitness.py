"""
The identification's held-out R² and inertial share per joint (identify, identify_model).

R² = 1 - sum (tau - tau_hat)^2 / sum (tau - mean)^2 of the identified model; the inertial share
is the same of d = tau - g(q) - f(q') by H(q) q'' + C(q, q') q'. On the exact PUMA plant both are
near 1 and agree with the true model's, computed here with Pinocchio's rnea; on an effort that
is gravity, friction and noise only the share is under 0.5 and identify_model warns, and
tune_estimator with that model for a model-based estimator; a joint held still is not judged.
"""

import ident_sim
from manip_observer.cli import identify_model, tune_estimator
from manip_observer.config.params import load_arm
from manip_observer.ident.identification import identify, MIN_ACCELERATION_RMS
import numpy as np
import pinocchio as pin
import pytest
import yaml

pytestmark = pytest.mark.timeout(300)


def true_figures(arm, q, v, a, tau):
    """Return R² and the inertial share per joint of ``arm`` (the truth) on these samples."""
    model, data = arm.model, arm.model.createData()
    inertial, gravity = np.zeros_like(tau), np.zeros_like(tau)
    for s in range(tau.shape[0]):
        qp = arm.to_pin(q[s])
        g = arm.from_pin(pin.computeGeneralizedGravity(model, data, qp))
        # rnea holds the rotor inertia (the model's armature)
        full = arm.from_pin(pin.rnea(model, data, qp, arm.to_pin(v[s]), arm.to_pin(a[s])))
        gravity[s] = g
        inertial[s] = full - g
    fric = np.array([arm.friction(vs) for vs in v])
    d = tau - gravity - fric
    e = d - inertial
    r2 = 1.0 - np.sum(e ** 2, axis=0) / np.sum((tau - tau.mean(axis=0)) ** 2, axis=0)
    share = 1.0 - np.sum(e ** 2, axis=0) / np.sum((d - d.mean(axis=0)) ** 2, axis=0)
    return r2, share


def held_out(res):
    sm, k = res.smoothed, res.train_samples
    return sm.q[k:], sm.v[k:], sm.a[k:], sm.tau[k:]


def test_exact_plant_explains_the_effort_and_its_accelerations():
    true = load_arm()
    run = ident_sim.simulate(true, duration=30.0, seed=0)
    res = identify(load_arm(), run['t'], run['q'], run['effort'])
    r2, share = true_figures(true, *held_out(res))
    assert np.all(r2 > 0.97) and np.all(share > 0.9), (r2, share)
    np.testing.assert_allclose(res.fitness.r_squared, r2, atol=0.01)
    np.testing.assert_allclose(res.fitness.inertial_share, share, atol=0.03)
    # tau_hat is what residual_rms measures
    q, v, a, tau = held_out(res)
    assert np.all(np.asarray(res.fitness.r_squared) < 1.0)
    resid = res.residual_rms ** 2 * tau.shape[0]
    np.testing.assert_allclose(
        res.fitness.r_squared, 1.0 - resid / np.sum((tau - tau.mean(axis=0)) ** 2, axis=0))


def test_effort_without_the_inertial_terms_scores_high_r2_low_share(tmp_path, capsys):
    true = load_arm()
    run = ident_sim.simulate(true, duration=30.0, seed=2)
    # the effort: gravity and friction of the true motion plus noise, no H q'' + C q'
    rng = np.random.default_rng(5)

    def effort(t):
        q = np.column_stack([np.interp(t, run['t'], x) for x in run['q_true'].T])
        v = np.column_stack([np.interp(t, run['t'], x) for x in run['v_true'].T])
        return np.array([true.gravity(qi) + true.friction(vi) for qi, vi in zip(q, v)]) \
            + rng.standard_normal(q.shape)
    run['effort'], run['cmd'] = effort(run['t']), effort(run['t_cmd'])
    # identified once, by identify_model (its figures are identify's, written to the file)
    bag = ident_sim.write_bag(tmp_path / 'bag', true.joint_names, run)
    model = tmp_path / 'MODEL.yaml'
    assert identify_model.main([str(bag), '-o', str(model)]) == 0
    out, err = capsys.readouterr()
    doc = yaml.safe_load(model.read_text())
    warnings = [line for line in err.splitlines() if 'inertial terms explain' in line]
    assert len(warnings) == 2, err
    assert all(s < 0.5 for s in doc['inertial_share']), doc['inertial_share']
    for name, share, line in zip(true.joint_names, doc['inertial_share'], warnings):
        assert share < 0.5 and name in line and f'{100.0 * share:.0f} %' in line
    assert len(doc['r_squared']) == 2 and doc['r_squared'][0] > 0.9
    assert f'{doc["r_squared"][0]:.3f}' in out and f'{doc["inertial_share"][0]:.3f}' in out
    # tune_estimator with this model warns for a model-based estimator, not a model-free one
    assert tune_estimator.main([str(bag), '-o', str(tmp_path / 'tuned.yaml'), '--estimators',
                                'observer', 'filtered_diff', '--model-params', str(model)]) == 0
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if 'inertial terms explain' in line]
    assert len(lines) == 2, err   # one per joint
    assert all('(observer)' in line and 'filtered_diff' not in line for line in lines), lines


def test_a_joint_held_still_is_not_judged(tmp_path, capsys):
    true = load_arm()
    run = ident_sim.simulate(true, duration=30.0, seed=3, still=[1])
    res = identify(load_arm(), run['t'], run['q'], run['effort'])
    assert res.fitness.acceleration_rms[1] < MIN_ACCELERATION_RMS
    assert res.fitness.r_squared[1] is None and res.fitness.inertial_share[1] is None
    assert res.fitness.r_squared[0] > 0.9 and res.fitness.inertial_share[0] > 0.9
    bag = ident_sim.write_bag(tmp_path / 'bag', true.joint_names, run)
    model = tmp_path / 'MODEL.yaml'
    assert identify_model.main([str(bag), '-o', str(model)]) == 0
    doc = yaml.safe_load(model.read_text())
    assert doc['r_squared'][1] is None and doc['inertial_share'][1] is None
    assert 'inertial terms explain' not in capsys.readouterr().err


def test_the_chosen_friction_models_enter_tau_hat():
    true = load_arm()
    true.set_friction(true.F, [3.0, 1.0], [0.2], [0.5, -0.3])  # v_s 0.2: the fit's is 0.05
    run = ident_sim.simulate(true, duration=30.0, seed=1)
    res = identify(load_arm(), run['t'], run['q'], run['effort'],
                   friction_models=('coulomb', 'stribeck', 'sigmoid'))
    assert all(f.chosen != 'fit' for f in res.friction_fits)
    # R² of the residual that residual_rms reports (the chosen models' held-out RMS)
    tau = held_out(res)[3]
    resid = res.residual_rms ** 2 * tau.shape[0]
    np.testing.assert_allclose(
        res.fitness.r_squared, 1.0 - resid / np.sum((tau - tau.mean(axis=0)) ** 2, axis=0))
