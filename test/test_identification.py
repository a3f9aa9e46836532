"""
identify_model and the identified model: recovery from simulated bags, physical consistency,
MODEL.yaml round trip, the full friction model in ArmModel, and model_params in replay.

The simulated runs (test/ident_sim.py) are 40 s of the PUMA plant following a sum of sines
(0.1-0.5 Hz, first harmonic 1 rad) under the paper's 150 Hz potentiometer noise.
"""

import json
import math
import subprocess
import sys

import ident_sim
from manip_observer.cli import identify_model, replay_bag
from manip_observer.config.params import load_arm
from manip_observer.core.model import ModelError
from manip_observer.core.model_file import read_model_file
from manip_observer.ident.identification import (check_physical, identify, POOR_EXCITATION,
                                                 REGULARISATION_CANDIDATES, residual_rms)
from manip_observer.offline.closed_loop import scaled_last_link
import numpy as np
import pinocchio as pin
import pytest
import yaml

pytestmark = pytest.mark.timeout(300)

#: the true plant's extra friction: Coulomb (N m) and offset (N m), v_s = the default 0.05 rad/s
COULOMB = [3.0, 1.0]
OFFSET = [0.5, -0.3]


def true_puma():
    """Return the PUMA with Coulomb friction and an offset (what the URDF prior lacks)."""
    arm = load_arm()
    arm.set_friction(arm.F, COULOMB, [0.05], OFFSET)
    return arm


def mismatched_puma():
    """Return the PUMA whose forearm is 1.3x heavier and whose viscous friction is doubled."""
    nominal = load_arm()
    arm = scaled_last_link(nominal, 1.3)
    arm.set_rotor_inertia(nominal.rotor_inertia)
    arm.set_friction(2.0 * nominal.F, COULOMB, [0.05], OFFSET)
    return arm


@pytest.fixture(scope='module')
def exact_run():
    arm = true_puma()
    return arm, ident_sim.simulate(arm, duration=40.0, seed=0)


@pytest.fixture(scope='module')
def mismatch_run():
    arm = mismatched_puma()
    return arm, ident_sim.simulate(arm, duration=40.0, seed=1)


def held_out_exact(res, true_arm):
    """Return the exact model's held-out residual RMS on the same smoothed data."""
    sm = res.smoothed
    W = res.regressor.matrix(sm.q[res.train_samples:], sm.v[res.train_samples:],
                             sm.a[res.train_samples:])
    return residual_rms(W, sm.tau[res.train_samples:], res.regressor.theta(true_arm))


# -- ArmModel's full friction model and net weight -------------------------------------------
def test_log_cholesky_parameters_invert_pinocchios_map():
    # Pinocchio's forward map (log-Cholesky -> dynamic parameters) is the reference: random
    # links come back to their x. |x| < 2.5 keeps the pseudo-inertia's condition number under
    # e^10; at 1e-16 relative that is 1e-11, well inside 1e-9
    from manip_observer.ident.identification import _log_cholesky, is_physical
    rng = np.random.default_rng(3)
    for _ in range(100):
        x = np.clip(rng.standard_normal(10) * 0.7, -2.5, 2.5)
        theta = pin.LogCholeskyParameters(x).toDynamicParameters()
        np.testing.assert_allclose(_log_cholesky(theta), x, rtol=0, atol=1e-9)
    # a point mass (no rotational inertia about its centre: a singular pseudo-inertia) has no
    # log-Cholesky x; the shifted factorisation's reproduces its parameters to 1e-12 tr(J)
    theta = pin.Inertia(2.0, np.array([0.1, -0.2, 0.05]), np.zeros((3, 3))).toDynamicParameters()
    back = pin.LogCholeskyParameters(_log_cholesky(theta)).toDynamicParameters()
    np.testing.assert_allclose(back, theta, rtol=0, atol=1e-10)
    # principal moments that break the triangle inequality (not physical): the nearest x
    theta = pin.Inertia(1.0, np.zeros(3), np.diag([0.1, 0.1, 0.5])).toDynamicParameters()
    back = pin.LogCholeskyParameters(_log_cholesky(theta)).toDynamicParameters()
    assert np.all(np.isfinite(back)) and is_physical(back)
    assert np.abs(back - theta).max() < 0.5


def test_urdf_only_model_is_unchanged_bit_for_bit():
    arm = load_arm()
    rng = np.random.default_rng(3)
    for _ in range(5):
        q, v, tau = rng.normal(size=2), rng.normal(size=2), 50.0 * rng.normal(size=2)
        assert np.array_equal(arm.friction(v), arm.F * v)
        expected = pin.aba(arm.model, arm.data, q, v, tau - arm.F * v)
        assert np.array_equal(arm.psi(q, v, tau), expected)
        assert np.array_equal(arm.gravity(q), pin.computeGeneralizedGravity(
            arm.model, arm.data, q))
    assert np.array_equal(arm.friction_slope(), arm.F)
    assert arm.torque_residual_rms is None and arm.linear_dynamics


def test_full_friction_model_enters_psi_and_inverse_dynamics():
    arm = true_puma()
    v = np.array([0.02, -1.0])
    f = arm.F * v + np.array(COULOMB) * np.tanh(v / 0.05) + np.array(OFFSET)
    np.testing.assert_allclose(arm.friction(v), f, rtol=1e-15)
    np.testing.assert_allclose(arm.friction_slope(), arm.F + np.array(COULOMB) / 0.05)
    q, tau = np.array([0.3, -0.4]), np.array([20.0, 5.0])
    a = arm.psi(q, v, tau)
    # inverse dynamics undoes psi (to round-off, 1e-9 N m)
    np.testing.assert_allclose(arm.inverse_dynamics(q, v, a), tau, atol=1e-9)
    np.testing.assert_allclose(a, pin.aba(arm.model, arm.data, q, v, tau - f), atol=1e-12)
    assert arm.fork().friction(v) == pytest.approx(f)
    with pytest.raises(ModelError):
        arm.set_friction(arm.F, [-1.0], [0.05], [0.0])


def test_net_weight_is_the_gravity_of_a_mass_without_inertia():
    arm = load_arm()
    # 2 kg at (0.3, 0, 0.05) m on the forearm, -1 kg (a float) at (0.1, 0, 0) on the upper arm
    w = np.array([[-1.0, -0.1, 0.0, 0.0], [2.0, 0.6, 0.0, 0.1]])
    heavy = pin.Model(arm.model)
    for k, (m, c) in enumerate([(-1.0, [0.1, 0.0, 0.0]), (2.0, [0.3, 0.0, 0.05])]):
        heavy.inertias[k + 1] = heavy.inertias[k + 1] + pin.Inertia(m, np.array(c),
                                                                    np.zeros((3, 3)))
    g0 = arm.gravity(np.array([0.4, 0.9]))
    arm.set_net_weight(w)
    q = np.array([0.4, 0.9])
    g_heavy = pin.computeGeneralizedGravity(heavy, heavy.createData(), q)
    np.testing.assert_allclose(arm.gravity(q), g_heavy, atol=1e-12)
    assert np.max(np.abs(arm.gravity(q) - g0)) > 1.0   # the term is not negligible
    # H is unchanged: buoyancy moves the gravity moments only
    np.testing.assert_array_equal(arm.inertia(q), load_arm().inertia(q))
    tau = np.array([30.0, 10.0])
    np.testing.assert_allclose(arm.psi(q, np.zeros(2), tau), np.linalg.solve(
        arm.inertia(q), tau - g_heavy), atol=1e-10)


# -- recovery ----------------------------------------------------------------------------------
def test_recovers_base_parameters_rotor_inertia_and_friction(exact_run):
    true, run = exact_run
    # the weakest pull toward the URDF (the first candidate): recovery is the fit's property;
    # the weight chosen by validation (0.01 here) is checked on its residual below
    res = identify(load_arm(), run['t'], run['q'], run['effort'], regularisation=1e-4)
    truth = res.base.values(res.regressor.theta(true))
    names = res.base.names
    got = dict(zip(names, res.base_values))
    want = dict(zip(names, truth))
    print('base parameters (identified, true):')
    for name in names:
        print(f'  {name}: {got[name]:.5g} {want[name]:.5g}')
    # 13 identifiable combinations of the 28 parameters: the planar arm's 2 x 10 inertial
    # ones reduce to 6 (shoulder m c_x + l1 m_elbow, shoulder I_yy + armature + l1^2 m_elbow,
    # and so on), plus the elbow's armature and 4 + 4 friction terms
    assert len(names) == 13
    assert 'shoulder.Iyy +0.186633 elbow.m +1 shoulder.armature' in names
    # Tolerances: the exact model itself leaves about 1.0 / 0.22 N m RMS on these data (the
    # smoothing's distortion and the noise in the differentiated positions), i.e. about 1 % of
    # the shoulder's and 2 % of the elbow's torque; the inertial and viscous terms that carry
    # most of the torque are held to 3 %, the small ones (elbow I_yy, the Coulomb friction
    # at 0.05 rad/s, which only the slow moments see) to 10 %, offsets to 0.3 N m (the
    # shoulder's is correlated with its first moments over the visited range)
    for name in ('shoulder.mcx +0.432011 elbow.m', 'elbow.mcx', 'elbow.armature',
                 'shoulder.Iyy +0.186633 elbow.m +1 shoulder.armature', 'shoulder.viscous',
                 'elbow.viscous'):
        assert got[name] == pytest.approx(want[name], rel=0.03), name
    for name in ('elbow.Iyy', 'shoulder.coulomb', 'elbow.coulomb'):
        assert got[name] == pytest.approx(want[name], rel=0.10), name
    for name in ('shoulder.offset', 'elbow.offset'):
        assert got[name] == pytest.approx(want[name], abs=0.3), name
    arm = res.arm
    assert arm.rotor_inertia[1] == pytest.approx(0.83, rel=0.03)
    np.testing.assert_allclose(arm.coulomb, COULOMB, rtol=0.10)
    exact = held_out_exact(res, true)
    print(f'held-out residual: URDF {res.residual_rms_prior}, identified {res.residual_rms}, '
          f'exact {exact} N m')
    assert np.all(res.residual_rms <= 1.05 * exact)
    assert res.condition_number < POOR_EXCITATION
    assert check_physical(arm) == ''
    auto = identify(load_arm(), run['t'], run['q'], run['effort'])
    print(f'validation scores {auto.validation}, chosen {auto.regularisation:g}; held-out '
          f'residual {auto.residual_rms} N m')
    assert set(auto.validation) == set(REGULARISATION_CANDIDATES)
    assert np.all(auto.residual_rms <= 1.05 * exact)


def test_mismatched_plant_residual_comes_down_to_the_exact_models(mismatch_run):
    true, run = mismatch_run
    res = identify(load_arm(), run['t'], run['q'], run['effort'])
    exact = held_out_exact(res, true)
    print(f'held-out residual (N m): URDF {np.round(res.residual_rms_prior, 3)}, identified '
          f'{np.round(res.residual_rms, 3)}, exact model {np.round(exact, 3)}')
    # the URDF is far off (the test means something), the identified model is within 5 % of
    # the exact model's own residual on the same data and filter
    assert np.all(res.residual_rms_prior > 3.0 * exact)
    assert np.all(res.residual_rms <= 1.05 * exact)
    np.testing.assert_allclose(res.arm.F, true.F, rtol=0.03)
    forearm = res.arm.model.inertias[2]
    # the forearm's mass alone is not identifiable (only m c and I), its first moment is
    assert forearm.mass * forearm.lever[0] == pytest.approx(
        true.model.inertias[2].mass * true.model.inertias[2].lever[0], rel=0.03)


def test_physical_check_is_the_pseudo_inertias_positive_definiteness():
    from manip_observer.ident.identification import is_physical
    body = pin.Inertia(2.0, np.array([0.1, 0.0, 0.05]), np.diag([0.02, 0.03, 0.04]))
    assert is_physical(body.toDynamicParameters())
    # a point mass (singular inertia about its centre) and a broken triangle inequality
    point = pin.Inertia(2.0, np.array([0.1, 0.0, 0.0]), np.zeros((3, 3)))
    assert not is_physical(point.toDynamicParameters())
    flat = pin.Inertia(2.0, np.zeros(3), np.diag([0.01, 0.01, 0.05]))
    assert not is_physical(flat.toDynamicParameters())
    negative = body.toDynamicParameters()
    negative[0] = -1.0
    assert not is_physical(negative)


def test_the_linear_optimum_is_the_constrained_one_when_it_is_physical(exact_run,
                                                                       monkeypatch):
    # the physical unconstrained optimum against the log-Cholesky solve forced on the same
    # data: the same cost to 1e-6 relative, the linear one never above it
    from manip_observer.ident import identification
    _, run = exact_run
    res = identify(load_arm(), run['t'], run['q'], run['effort'], regularisation=1e-4)
    assert res.fit.message == 'the unconstrained optimum is physical'
    monkeypatch.setattr(identification, 'is_physical', lambda theta: False)
    forced = identify(load_arm(), run['t'], run['q'], run['effort'], regularisation=1e-4)
    assert forced.fit.message != res.fit.message
    assert res.fit.cost <= forced.fit.cost * (1 + 1e-6)
    assert forced.fit.cost == pytest.approx(res.fit.cost, rel=1e-6)
    np.testing.assert_allclose(forced.base_values, res.base_values, rtol=1e-3, atol=1e-4)


def test_without_offset_the_offsets_stay_at_the_priors(mismatch_run):
    _, run = mismatch_run
    res = identify(load_arm(), run['t'], run['q'], run['effort'], offset=False)
    np.testing.assert_array_equal(res.arm.offset, 0.0)
    with_offset = identify(load_arm(), run['t'], run['q'], run['effort'])
    assert np.any(with_offset.arm.offset != 0.0)
    # the condition number without the offsets' columns: what they cost, and no more than it
    assert res.condition_number_without_offset == res.condition_number
    assert with_offset.condition_number_without_offset == pytest.approx(res.condition_number)
    assert with_offset.condition_number > with_offset.condition_number_without_offset


def test_offsets_collinear_with_gravity_show_in_the_condition_numbers():
    # a narrow motion (0.3 rad around the start): a constant offset and the gravity moments
    # look alike there (measured 100 against 7); over 1 rad they do not (7.6 against 5.0).
    # identify_model prints its --no-offset hint above identify_model.OFFSET_HINT
    true = load_arm()
    ratios = []
    for amplitude in (0.3, 1.0):
        run = ident_sim.simulate(true, duration=20.0, seed=3, amplitude=amplitude)
        res = identify(load_arm(), run['t'], run['q'], run['effort'])
        ratios.append(res.condition_number / res.condition_number_without_offset)
    assert ratios[0] > identify_model.OFFSET_HINT > ratios[1]


def test_net_weight_in_water_reaches_the_exact_models_residual():
    from manip_observer.core.hydro import HydroParams, SEA_WATER_DENSITY
    true = load_arm()
    volume, centre = [0.008, 0.003], [[0.15, 0.0, 0.0], [0.2, 0.0, 0.02]]   # m^3, m
    hydro = HydroParams(buoyancy_volume=volume, buoyancy_center=sum(centre, []))
    run = ident_sim.simulate(true, duration=30.0, hydro=hydro, seed=7)
    dry = identify(load_arm(), run['t'], run['q'], run['effort'])
    wet = identify(load_arm(), run['t'], run['q'], run['effort'], net_weight=True)
    # the exact model: the dry arm plus the buoyancy as a negative net weight
    th = wet.regressor.theta(true)
    rho = SEA_WATER_DENSITY
    for k in range(2):
        th[28 + 4 * k:32 + 4 * k] = -rho * volume[k] * np.array([1.0] + centre[k])
    sm, split = wet.smoothed, wet.train_samples
    W = wet.regressor.matrix(sm.q[split:], sm.v[split:], sm.a[split:])
    exact = residual_rms(W, sm.tau[split:], th)
    print(f'in water, held-out residual (N m): URDF {np.round(wet.residual_rms_prior, 3)}, '
          f'identified without net weight {np.round(dry.residual_rms, 3)}, with '
          f'{np.round(wet.residual_rms, 3)}, exact {np.round(exact, 3)}')
    assert np.all(wet.residual_rms <= 1.05 * exact)
    # without the net-weight term the inertial parameters cannot take the buoyancy alone
    assert np.any(dry.residual_rms > 1.2 * exact)
    assert check_physical(wet.arm) == '' and wet.arm.net_weight is not None


def test_net_weight_round_trip(tmp_path):
    from manip_observer.core.model_file import model_document, write_model_file
    arm = load_arm()
    arm.set_net_weight([[-8.2, -1.2, 0.0, 0.0], [-3.1, -0.6, 0.0, -0.06]])
    path = tmp_path / 'MODEL.yaml'
    write_model_file(path, model_document(arm))
    back = load_arm(model_params=str(path))
    q = np.array([0.3, 1.1])
    np.testing.assert_array_equal(back.gravity(q), arm.gravity(q))
    assert np.max(np.abs(back.gravity(q) - load_arm().gravity(q))) > 1.0


def test_sigmoid_friction_round_trip_and_format(tmp_path):
    from manip_observer.core.model_file import FORMAT, model_document, write_model_file
    arm = load_arm()
    arm.set_sigmoid_friction([0.5, 0.8], [5.0, 9.0], [0.04, -0.03])
    path = tmp_path / 'MODEL.yaml'
    doc = model_document(arm)
    assert doc['format'] == FORMAT and doc['friction']['sigmoid']['phi2'] == [5.0, 9.0]
    write_model_file(path, doc)
    back = load_arm(model_params=str(path))
    v = np.array([0.3, -0.7])
    np.testing.assert_array_equal(back.friction(v), arm.friction(v))
    # a format-1 file cannot hold the sigmoid: refused in one line
    doc['format'] = 'manip_observer_model/1'
    write_model_file(path, doc)
    with pytest.raises(ModelError, match='friction.sigmoid: needs format'):
        load_arm(model_params=str(path))


@pytest.mark.parametrize('case', ['heavy_noise', 'poor_excitation'])
def test_stays_physical_under_noise_and_poor_excitation(case):
    true = true_puma()
    if case == 'heavy_noise':
        run = ident_sim.simulate(true, duration=20.0, noise_deg=2.0, seed=4)  # 24x the paper's
    else:
        run = ident_sim.simulate(true, duration=20.0, amplitude=0.02, seed=5)
    res = identify(load_arm(), run['t'], run['q'], run['effort'])
    assert check_physical(res.arm) == ''
    for name in res.arm.joint_names:
        inert = res.arm.model.inertias[res.arm.model.getJointId(name)]
        eig = np.linalg.eigvalsh(inert.inertia)
        assert inert.mass > 0.0 and eig[0] > 0.0 and eig[0] + eig[1] >= eig[2] - 1e-12
    assert np.all(res.arm.rotor_inertia >= 0.0) and np.all(res.arm.F >= 0.0)
    assert np.all(res.arm.coulomb >= 0.0)
    if case == 'poor_excitation':
        assert res.poor_excitation and res.condition_number > POOR_EXCITATION
        # it still explains the held-out data no worse than the URDF (friction and offsets are
        # seen); its H is not to be trusted (the noise of the differentiated positions is far
        # larger than these accelerations and pulls the inertias down): hence the warning
        assert np.all(res.residual_rms <= res.residual_rms_prior)
    else:
        assert not res.poor_excitation


# -- the executable, MODEL.yaml, URDF out, replay with the model ------------------------------
@pytest.fixture(scope='module')
def mismatch_bag(tmp_path_factory, mismatch_run):
    true, run = mismatch_run
    path = tmp_path_factory.mktemp('ident') / 'bag'
    return ident_sim.write_bag(path, true.joint_names, run, joint_effort=True, truth=True)


def test_identify_model_writes_a_model_every_executable_loads(mismatch_bag, tmp_path, capsys):
    model = tmp_path / 'MODEL.yaml'
    urdf_out = tmp_path / 'identified.urdf'
    assert identify_model.main([str(mismatch_bag), '-o', str(model), '--urdf-out',
                                str(urdf_out)]) == 0
    out, err = capsys.readouterr()
    assert 'residual URDF' in out and 'condition number' in out
    assert 'cannot hold rotor inertia' in err and 'poor excitation' not in err
    doc = read_model_file(model)
    assert doc['joints'] == ['shoulder', 'elbow'] and doc['effort_source'] == 'command'
    assert len(doc['torque_residual_rms']) == 2 and doc['filter']['cutoff_hz'] == 5.0
    pairs = zip(doc['torque_residual_rms_urdf'], doc['torque_residual_rms'])
    assert all(after < before for before, after in pairs)
    # round trip: the loaded model is the identified one
    arm = load_arm(model_params=str(model))
    np.testing.assert_allclose(arm.F, doc['friction']['viscous'], rtol=1e-15)
    np.testing.assert_allclose(arm.coulomb, doc['friction']['coulomb'], rtol=1e-15)
    np.testing.assert_allclose(arm.rotor_inertia, doc['rotor_inertia'], rtol=1e-15)
    np.testing.assert_allclose(arm.torque_residual_rms, doc['torque_residual_rms'])
    assert arm.model.inertias[2].mass == pytest.approx(doc['links']['elbow']['mass'], rel=1e-15)
    # the joints-from-the-file rule and a reversed joint order give the same dynamics
    rev = load_arm(joints=['elbow', 'shoulder'], model_params=str(model))
    q, v, tau = np.array([0.2, 0.7]), np.array([0.3, -0.2]), np.array([40.0, 9.0])
    np.testing.assert_allclose(rev.psi(q[::-1], v[::-1], tau[::-1])[::-1], arm.psi(q, v, tau),
                               atol=1e-12)
    # the URDF holds the inertials and damping: H - armature and g agree with the model's
    urdf_arm = load_arm(str(urdf_out), rotor_inertia=list(arm.rotor_inertia))
    np.testing.assert_allclose(urdf_arm.inertia(q), arm.inertia(q), atol=1e-9)
    np.testing.assert_allclose(urdf_arm.gravity(q), arm.gravity(q), atol=1e-9)
    np.testing.assert_allclose(urdf_arm.F, arm.F, rtol=1e-12)
    assert 'cannot hold' in urdf_out.read_text()

    # replay: the identified model brings the observer's error down on the mismatched arm
    reports = {}
    for label, extra in (('urdf', []), ('identified', ['--model-params', str(model)])):
        report = tmp_path / f'{label}.json'
        assert replay_bag.main([str(mismatch_bag), '-o', str(tmp_path / f'out_{label}'),
                                '--report', str(report)] + extra) == 0
        reports[label] = json.loads(report.read_text())
    err_urdf = np.array(reports['urdf']['est_err_rms'])
    err_id = np.array(reports['identified']['est_err_rms'])
    print(f'observer est_err_rms (rad/s): URDF model {err_urdf}, identified {err_id}')
    assert np.all(err_id < 0.8 * err_urdf)


def test_effort_from_joint_states_in_replay_and_identification(mismatch_bag, tmp_path):
    model = tmp_path / 'MODEL.yaml'
    assert identify_model.main([str(mismatch_bag), '-o', str(model), '--effort-source',
                                'joint_states']) == 0
    assert yaml.safe_load(model.read_text())['effort_source'] == 'joint_states'
    reports = {}
    for source in ('command', 'joint_states'):
        report = tmp_path / f'{source}.json'
        assert replay_bag.main([str(mismatch_bag), '-o', str(tmp_path / f'out_{source}'),
                                '--effort-source', source, '--model-params', str(model),
                                '--report', str(report)]) == 0
        reports[source] = json.loads(report.read_text())
    assert reports['joint_states']['effort_source'] == 'joint_states'
    assert reports['joint_states']['effort_commands'] == reports['command']['effort_commands']
    # the same applied effort, held from the sample stamps instead of the command log times:
    # the errors agree within 20 % (the commands change 250 times a second, the samples 150)
    np.testing.assert_allclose(reports['joint_states']['est_err_rms'],
                               reports['command']['est_err_rms'], rtol=0.2)


def test_effort_source_joint_states_without_effort_is_one_line_exit_2(tmp_path, exact_run):
    true, run = exact_run
    short = {k: v[:600] if k in ('t', 'q', 'q_true', 'v_true', 'effort') else v[:1000]
             for k, v in run.items()}
    bag = ident_sim.write_bag(tmp_path / 'bag', true.joint_names, short)
    for exe, extra in (('identify_model', ['-o', str(tmp_path / 'm.yaml')]),
                       ('replay_bag', ['-o', str(tmp_path / 'out')])):
        proc = subprocess.run([sys.executable, '-m', f'manip_observer.cli.{exe}', str(bag),
                               '--effort-source', 'joint_states'] + extra,
                              capture_output=True, text=True, timeout=120)
        assert proc.returncode == 2, proc.stderr
        assert len(proc.stderr.strip().splitlines()) == 1 and 'effort' in proc.stderr
        assert 'Traceback' not in proc.stderr


def test_poor_excitation_warns_on_stderr(tmp_path, capsys):
    true = true_puma()
    run = ident_sim.simulate(true, duration=15.0, amplitude=0.02, seed=6)
    bag = ident_sim.write_bag(tmp_path / 'bag', true.joint_names, run)
    assert identify_model.main([str(bag), '-o', str(tmp_path / 'm.yaml')]) == 0
    err = capsys.readouterr().err
    assert 'poor excitation' in err and f'> {POOR_EXCITATION:g}' in err


def _write(path, doc):
    path.write_text(yaml.safe_dump(doc))
    return str(path)


def test_bad_model_files_are_one_line_errors(tmp_path, mismatch_bag):
    model = tmp_path / 'MODEL.yaml'
    assert identify_model.main([str(mismatch_bag), '-o', str(model), '--holdout', '0.5']) == 0
    good = yaml.safe_load(model.read_text())
    bad = {}
    doc = json.loads(json.dumps(good))
    doc['joints'] = ['shoulder', 'wrist']
    bad['wrong joints'] = (_write(tmp_path / 'j.yaml', doc), 'identified for joints')
    doc = json.loads(json.dumps(good))
    doc['links']['elbow']['mass'] = -1.0
    bad['negative mass'] = (_write(tmp_path / 'm.yaml', doc), 'mass')
    doc = json.loads(json.dumps(good))
    doc['links']['elbow']['inertia'] = [0.01, 0.0, 0.01, 0.0, 0.0, 0.5]   # 0.01 + 0.01 < 0.5
    bad['triangle'] = (_write(tmp_path / 't.yaml', doc), 'triangle inequality')
    doc = json.loads(json.dumps(good))
    doc['friction']['viscous'] = [1.0]
    bad['short list'] = (_write(tmp_path / 'f.yaml', doc), 'viscous')
    (tmp_path / 'x.yaml').write_text('links: [\n')
    bad['not yaml'] = (str(tmp_path / 'x.yaml'), 'not valid YAML')
    bad['missing'] = (str(tmp_path / 'none.yaml'), 'cannot read')
    for label, (path, words) in bad.items():
        with pytest.raises(ModelError, match=words):
            load_arm(model_params=path)
        with pytest.raises(ModelError, match=words):
            load_arm(joints=['shoulder', 'elbow'], model_params=path)
    proc = subprocess.run([sys.executable, '-m', 'manip_observer.cli.replay_bag',
                           str(mismatch_bag), '-o', str(tmp_path / 'out'), '--model-params',
                           bad['triangle'][0]], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1
    assert 'triangle inequality' in proc.stderr


def test_run_experiment_uses_the_model_for_estimation_only(tmp_path, mismatch_bag):
    from manip_observer.offline.closed_loop import Setup, simulate
    model = tmp_path / 'MODEL.yaml'
    assert identify_model.main([str(mismatch_bag), '-o', str(model)]) == 0
    setup = Setup(duration=2.0, physics_rate=750.0, model_params=str(model))
    run = simulate(setup, 'observer', 0)
    plain = simulate(Setup(duration=2.0, physics_rate=750.0), 'observer', 0)
    # the same noise; the estimates differ (another model), the plant is still the URDF's:
    # its true state over the first sample interval is the same (the commands differ after)
    np.testing.assert_array_equal(run.q_meas[0], plain.q_meas[0])
    assert not np.allclose(run.v_est, plain.v_est)
    assert math.isfinite(float(np.max(np.abs(run.v_est))))


def test_the_plant_in_water_applies_the_full_friction_model():
    from manip_observer.core.hydro import HydroParams
    from manip_observer.core.plant import Plant
    hydro = HydroParams(buoyancy_volume=[0.008, 0.003], added_mass=[2.0, 1.0])
    q0, v0 = np.array([0.3, 0.6]), np.array([0.4, -0.2])
    plain = Plant(load_arm(), q0, v0, physics_rate=750.0, hydro=hydro)
    rough = Plant(true_puma(), q0, v0, physics_rate=750.0, hydro=hydro)
    tau = np.array([40.0, 8.0])
    extra = np.array(COULOMB) * np.tanh(v0 / 0.05) + np.array(OFFSET)   # N m
    h_water = plain.model.inertia(q0)   # the added mass included
    np.testing.assert_allclose(plain.acceleration(tau) - rough.acceleration(tau),
                               np.linalg.solve(h_water, extra), atol=1e-9)
    # one RK4 step follows that acceleration (to O(h^2) of the 1/750 s step)
    a = rough.acceleration(tau)
    rough.step(tau)
    np.testing.assert_allclose((rough.v - v0) * 750.0, a, rtol=0.02, atol=0.02)
