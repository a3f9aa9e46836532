"""The mismatched plants (manip_observer.offline.mismatch) and run_experiment --study mismatch."""

import json
from pathlib import Path

from manip_observer.cli.run_experiment import main
from manip_observer.core.model import ModelError
from manip_observer.core.plant import Plant
from manip_observer.offline import mismatch
from manip_observer.offline.closed_loop import Setup, simulate
from manip_observer.studies import sweeps as study
import numpy as np
import pytest

G0 = 9.81                      # m/s^2, Pinocchio's default gravity
L1 = 0.43201062573789845       # m, the shipped URDF's upper arm (elbow joint origin)


def states(n=20, seed=3):
    rng = np.random.default_rng(seed)
    return rng.uniform(-3.0, 3.0, (n, 2)), rng.uniform(-2.0, 2.0, (n, 2))


def test_every_case_builds_and_leaves_the_nominal_model_alone(arm):
    q, v = states(1)
    h0, g0 = arm.inertia(q[0]), arm.gravity(q[0])
    for name in mismatch.DEFAULT_CASES:
        plant = mismatch.plant_for(name, arm)
        assert plant.name == name and plant.arm.joint_names == arm.joint_names
    np.testing.assert_array_equal(arm.inertia(q[0]), h0)
    np.testing.assert_array_equal(arm.gravity(q[0]), g0)
    np.testing.assert_array_equal(arm.F, [27.6, 4.54])
    with pytest.raises(ModelError, match='unknown'):
        mismatch.plant_for('mass_x9', arm)


@pytest.mark.parametrize('scale', [0.7, 1.3])
def test_mass_scale_scales_the_links_part_of_h_c_and_g(arm, scale):
    plant = mismatch.plant_for(f'mass_x{scale:g}', arm).arm
    rotor = np.diag(arm.rotor_inertia)
    for q, v in zip(*states()):
        # exact up to rounding: the links' inertias are multiplied, the armature is not
        np.testing.assert_allclose(plant.inertia(q) - rotor, scale * (arm.inertia(q) - rotor),
                                   rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(plant.gravity(q), scale * arm.gravity(q), atol=1e-11)
        np.testing.assert_allclose(plant.coriolis(q, v), scale * arm.coriolis(q, v), atol=1e-11)
    np.testing.assert_array_equal(plant.F, arm.F)


def test_payload_adds_its_weight_to_g_and_its_inertia_to_h(arm):
    plant = mismatch.plant_for('payload', arm).arm
    m, p = mismatch.PAYLOAD_MASS, mismatch.PAYLOAD_POINT[0]
    for q, _ in zip(*states()):
        # a point mass m at distance p along the forearm lifted against gravity (planar arm)
        c1, c12 = np.cos(q[0]), np.cos(q[0] + q[1])
        np.testing.assert_allclose(plant.gravity(q) - arm.gravity(q),
                                   m * G0 * np.array([L1 * c1 + p * c12, p * c12]), atol=1e-10)
        dh = plant.inertia(q) - arm.inertia(q)
        assert dh[1, 1] == pytest.approx(m * p ** 2, abs=1e-12)
        assert dh[0, 0] == pytest.approx(m * (L1 ** 2 + p ** 2 + 2 * L1 * p * np.cos(q[1])),
                                         abs=1e-10)


@pytest.mark.parametrize('case, scale', [('friction_x0.5', 0.5), ('friction_x2', 2.0)])
def test_friction_scale_scales_f(arm, case, scale):
    plant = mismatch.plant_for(case, arm)
    np.testing.assert_allclose(plant.arm.F, scale * arm.F)
    assert plant.extra_torque is None and plant.hydro is None


@pytest.mark.parametrize('case, scale', [('rotor_x0.5', 0.5), ('rotor_x1.5', 1.5)])
def test_rotor_scale_changes_h_by_the_rotor_inertia_only(arm, case, scale):
    plant = mismatch.plant_for(case, arm).arm
    q = np.array([0.3, -1.1])
    np.testing.assert_allclose(plant.inertia(q) - arm.inertia(q),
                               np.diag((scale - 1.0) * np.array([4.71, 0.83])), atol=1e-12)
    np.testing.assert_allclose(plant.gravity(q), arm.gravity(q), atol=1e-12)


def test_coulomb_friction_opposes_the_motion_with_the_stated_level(arm):
    plant = mismatch.plant_for('coulomb', arm)
    level = mismatch.COULOMB_FRACTION * arm.F * mismatch.COULOMB_REFERENCE_SPEED
    np.testing.assert_allclose(plant.extra_torque.level, level)
    np.testing.assert_allclose(level, [6.9, 1.135])       # 0.25 x (27.6, 4.54) N m
    q = np.zeros(2)
    vs = mismatch.COULOMB_SMOOTHING_SPEED
    np.testing.assert_allclose(plant.extra_torque(q, np.array([1.0, -1.0])),
                               [-level[0], level[1]], rtol=1e-12)   # tanh(100) = 1 - 3e-87
    np.testing.assert_allclose(plant.extra_torque(q, np.array([vs, 0.0])),
                               [-np.tanh(1.0) * level[0], 0.0])
    with pytest.raises(ModelError):
        mismatch.CoulombFriction([-1.0, 0.0])


def test_plant_adds_the_extra_torque_at_every_stage(arm):
    friction = mismatch.CoulombFriction([6.9, 1.135])
    q0, v0, tau = np.array([0.2, 0.4]), np.array([0.5, -0.3]), np.array([40.0, 5.0])
    with_extra = Plant(arm, q0, v0, 750.0, extra_torque=friction)
    np.testing.assert_allclose(with_extra.acceleration(tau),
                               arm.forward_dynamics(q0, v0, tau + friction(q0, v0)), atol=1e-12)
    # a constant extra torque is the same as adding it to the effort
    const = Plant(arm, q0, v0, 750.0, extra_torque=lambda q, v: np.array([3.0, -1.0]))
    plain = Plant(arm, q0, v0, 750.0)
    for _ in range(50):
        const.step(tau)
        plain.step(tau + np.array([3.0, -1.0]))
    np.testing.assert_allclose(const.q, plain.q, atol=1e-12)
    np.testing.assert_allclose(const.v, plain.v, atol=1e-12)
    with pytest.raises(ValueError, match='water'):
        Plant(arm, q0, v0, 750.0, hydro=mismatch.underwater_params(), extra_torque=friction)


def test_water_case_is_the_underwater_file(arm):
    plant = mismatch.plant_for('water', arm)
    assert plant.hydro.enabled()
    np.testing.assert_allclose(plant.hydro.buoyancy_volume, [0.00849, 0.00234])
    np.testing.assert_allclose(plant.hydro.drag_quadratic, [35.0, 18.0])
    wet = Plant(plant.arm, np.zeros(2), None, 750.0, hydro=plant.hydro)
    # buoyancy (half the dry weight, at the links' middles) lowers the holding torque
    assert np.all(wet.holding_torque() < arm.gravity(np.zeros(2)))


def test_verdicts_pair_the_seeds():
    def case(errors):
        return {'pos_err_rms_deg': [float(np.mean(errors))], 'diverged_runs': 0,
                'per_seed': [{'seed': k, 'pos_err_rms_deg': [e]} for k, e in enumerate(errors)]}
    res = {'estimators': {
        'filtered_diff': {'cases': {'nominal': case([1.0, 1.0, 1.0]), 'c': case([1.0, 1.0, 1.0])}},
        'observer': {'cases': {'nominal': case([0.5, 0.9, 0.99]), 'c': case([0.1, 1.5, 1.2])}},
    }}
    study.mismatch_verdicts(res)
    obs = res['estimators']['observer']['cases']
    assert obs['nominal']['verdict'] == 'wins' and obs['nominal']['seeds_better'] == 3
    # better on the mean (0.93) but not on every seed: a tie
    assert obs['c']['verdict'] == 'tie' and obs['c']['seeds_better'] == 1
    assert res['survives']['observer'] == {'lighter': 0.0, 'heavier': 0.0}


def test_mass_margin_counts_the_cases_won_from_the_nominal_outward():
    def cases(won):
        return {c: {'beats_baseline': c in won} for c in
                ['nominal', 'mass_x0.7', 'mass_x0.8', 'mass_x0.9', 'mass_x1.1', 'mass_x1.2']}
    assert study.mass_margin(cases({'nominal', 'mass_x0.9', 'mass_x0.7', 'mass_x1.1'})) == \
        {'lighter': pytest.approx(0.1), 'heavier': pytest.approx(0.1)}
    assert study.mass_margin(cases({'nominal', 'mass_x1.1', 'mass_x1.2'})) == \
        {'lighter': 0.0, 'heavier': pytest.approx(0.2)}
    assert study.mass_margin(cases({'mass_x0.9'})) == {'lighter': None, 'heavier': None}


def test_study_smoke_nominal_is_the_exact_model_and_cases_change_the_run(tmp_path):
    setup = Setup.from_params()
    setup.duration = 1.5
    names = ['observer', 'filtered_diff']
    best = study.documented_best()
    res = study.mismatch_study(setup, names, best, ['nominal', 'mass_x1.3', 'coulomb'],
                               seed=4, seeds=1, jobs=1, quiet=True)
    assert list(res['cases']) == ['nominal', 'mass_x1.3', 'coulomb']
    obs = res['estimators']['observer']
    assert obs['gains'] == pytest.approx([best['observer']] * 2)
    exact = simulate(study.set_gain(setup, 'observer', best['observer']), 'observer', 4)
    np.testing.assert_allclose(obs['cases']['nominal']['pos_err_rms_deg'],
                               exact.metrics()['pos_err_rms_deg'], rtol=1e-12)
    for case in ('mass_x1.3', 'coulomb'):
        assert not np.allclose(obs['cases'][case]['pos_err_rms_deg'],
                               obs['cases']['nominal']['pos_err_rms_deg'], rtol=1e-3)
    for case, m in obs['cases'].items():
        ratio = np.mean(m['pos_err_rms_deg']) / np.mean(
            res['estimators']['filtered_diff']['cases'][case]['pos_err_rms_deg'])
        assert m['tracking_ratio_to_baseline'] == pytest.approx(ratio)
        # one seed: better on every seed is better on the mean
        assert m['verdict'] == ('wins' if ratio < 1.0 else 'loses')
        assert m['beats_baseline'] == (ratio < 1.0)
    text = study.mismatch_markdown(res)
    for case in res['cases']:
        assert f'| {case} |' in text
    paths = study.mismatch_figures(res, tmp_path)
    assert paths[0].stat().st_size > 10000


def test_cli_mismatch_writes_metrics_and_refuses_bad_cases(tmp_path, capsys):
    out = tmp_path / 'mm'
    assert main(['--out', str(out), '--study', 'mismatch', '--cases', 'nominal', 'rotor_x1.5',
                 '--estimators', 'observer', 'filtered_diff', '--seeds', '1', '--duration',
                 '1.2', '--jobs', '1', '--no-figures', '--quiet']) == 0
    data = json.loads((out / 'metrics.json').read_text())
    assert data['study'] == 'mismatch'
    assert set(data['estimators']['observer']['cases']) == {'nominal', 'rotor_x1.5'}
    assert '| rotor_x1.5 |' in (out / 'summary.md').read_text()
    capsys.readouterr()
    assert main(['--out', str(tmp_path / 'x'), '--study', 'mismatch', '--cases', 'bogus',
                 '--quiet']) == 2
    err = capsys.readouterr().err
    assert err.count('\n') == 1 and 'bogus' in err
    # a plant already in water: the water case would not be the only wet one
    wet = str(Path(mismatch.__file__).resolve().parents[2] / 'config' / 'underwater.yaml')
    assert main(['--out', str(tmp_path / 'y'), '--study', 'mismatch', '--params', wet,
                 '--quiet']) == 2
    err = capsys.readouterr().err
    assert err.count('\n') == 1 and 'dry plant' in err
