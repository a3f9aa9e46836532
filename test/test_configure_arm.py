"""configure_arm: a complete parameter file for the UR5, the Panda and a small test arm."""

from pathlib import Path

from arm_urdfs import needs_erd, PANDA, PANDA_ARM, small_arm_urdf, UR5, write_small_urdf
from manip_observer.cli import configure_arm
from manip_observer.config.params import load_params, node_params
from manip_observer.offline.closed_loop import Setup, simulate
from manip_observer.studies import arm_config
import numpy as np
import pinocchio as pin
import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]
UR5_BAG = ROOT / 'bags' / 'ur5_pd_gravity_sqlite3'


@pytest.fixture
def small_urdf(tmp_path) -> Path:
    return write_small_urdf(tmp_path)


def configure(tmp_path, capsys, urdf, joints=None, extra=()):
    out = tmp_path / 'arm.yaml'
    argv = ['--urdf', str(urdf), '-o', str(out)] + (['--joints'] + joints if joints else [])
    code = configure_arm.main(argv + list(extra))
    err = capsys.readouterr().err
    assert code == 0, err
    return out


def arms(small):
    cases = [(small, None, 4)]
    if UR5.is_file():
        cases += [(UR5, None, 6), (PANDA, PANDA_ARM, 7)]
    return cases


def pin_model(urdf: Path, joints):
    """Pinocchio's model of the arm: the joints not configured locked at neutral."""
    full = pin.buildModelFromUrdf(str(urdf))
    lock = [full.getJointId(full.names[j]) for j in range(1, full.njoints)
            if full.joints[j].nv == 1 and full.names[j] not in joints]
    return pin.buildReducedModel(full, lock, pin.neutral(full)) if lock else full


def move_shares(urdf: Path, joints, q0, q1, T: float):
    """Return the quintic's peak speed and feed-forward torque over the limits, by Pinocchio."""
    model = pin_model(urdf, joints)
    data = model.createData()
    idx = [model.joints[model.getJointId(j)].idx_v for j in joints]
    s = np.linspace(0.0, 1.0, 2001)
    shape = 10 * s ** 3 - 15 * s ** 4 + 6 * s ** 5
    rate = (30 * s ** 2 - 60 * s ** 3 + 30 * s ** 4) / T
    accel = (60 * s - 180 * s ** 2 + 120 * s ** 3) / T ** 2
    d = q1 - q0
    peak = np.zeros(len(joints))
    for k in range(s.size):
        q = pin.neutral(model)
        v = np.zeros(model.nv)
        a = np.zeros(model.nv)
        q[idx] = q0 + d * shape[k]
        v[idx] = d * rate[k]
        a[idx] = d * accel[k]
        tau = pin.rnea(model, data, q, v, a) + model.damping * v
        peak = np.maximum(peak, np.abs(tau[idx]))
    return 15.0 / 8.0 * np.abs(d) / T / model.velocityLimit[idx], peak / model.effortLimit[idx]


def check_move(urdf: Path, controller: dict, sim: dict, joints):
    """Check the move's start, goal and its peak speed and torque within 0.8 of the limits."""
    model = pin_model(urdf, joints)
    idx = [model.joints[model.getJointId(j)].idx_v for j in joints]
    low = model.lowerPositionLimit[idx]
    high = model.upperPositionLimit[idx]
    q0 = np.array(sim['initial_position'])
    q1 = np.array(controller['goal_position'])
    np.testing.assert_allclose(q0, low + 0.5 * (high - low), atol=1e-6)
    np.testing.assert_allclose(q1, q0 + 0.25 * (high - low), atol=1e-6)
    assert np.all((low < q0) & (q0 < high) & (low < q1) & (q1 < high))
    speed, torque = move_shares(urdf, joints, q0, q1, controller['move_duration'])
    assert np.all(speed <= 0.8 + 1e-12), speed.tolist()
    assert np.all(torque <= 0.8), torque.tolist()
    return q0, q1


def test_every_arm_gets_a_file_of_its_own_length_the_nodes_accept(tmp_path, capsys, small_urdf):
    for urdf, joints, n in arms(small_urdf):
        out = configure(tmp_path, capsys, urdf, joints)
        doc = yaml.safe_load(out.read_text())
        assert set(doc) == {'/**', 'sim_arm', 'observer', 'controller', 'run_experiment'}
        lists = {(name, key): value for name, section in doc.items()
                 for key, value in section['ros__parameters'].items() if isinstance(value, list)}
        assert ('controller', 'kp') in lists and ('sim_arm', 'initial_position') in lists
        assert {k: len(v) for k, v in lists.items()} == {k: n for k in lists}
        shared = doc['/**']['ros__parameters']
        assert Path(shared['urdf_path']).is_absolute()
        assert Path(shared['urdf_path']) == urdf.resolve()
        assert shared['rotor_inertia'] == [0.0] * n           # not the PUMA's 4.71, 0.83
        assert shared['position_noise_stddev_deg'] == 0.0818
        assert shared['sample_period'] == pytest.approx(1.0 / 150.0, rel=1e-12)
        params = load_params(out)                           # the nodes' tables take it
        arm = arm_config.check_nodes(params)                # and every check passes
        assert arm.joint_names == (joints or arm.joint_names) and arm.nv == n
        controller = node_params(params, 'controller')
        assert all(k > 0.0 for k in controller['kp'])
        q0, q1 = check_move(urdf, controller, node_params(params, 'sim_arm'), arm.joint_names)
        if urdf == small_urdf:
            # tracked within 2 degrees as it is, the move is the shortest within the bounds
            speed, torque = move_shares(urdf, arm.joint_names, q0, q1,
                                        controller['move_duration'] - 0.01)
            assert max(speed.max(), torque.max()) > 0.8


@pytest.mark.parametrize('arm', ['small', pytest.param('ur5', marks=needs_erd),
                                 pytest.param('panda', marks=needs_erd)])
def test_the_arm_tracks_the_move_within_2_degrees_offline(tmp_path, capsys, small_urdf, arm):
    urdf, joints = {'small': (small_urdf, None), 'ur5': (UR5, None),
                    'panda': (PANDA, PANDA_ARM)}[arm]
    out = configure(tmp_path, capsys, urdf, joints)
    setup = Setup.from_params(str(out))     # run_experiment --params FILE's closed loop
    assert setup.urdf_path == str(urdf.resolve())
    run = simulate(setup, 'observer', 0)
    assert not run.diverged
    err = np.rad2deg(np.abs(run.q_true - run.q_des))
    assert err.max() < 2.0, err.max(axis=0).tolist()
    # it moved: the desired path went from the start to the goal, over the run
    np.testing.assert_allclose(run.q_des[0], setup.initial_position, atol=0.01)
    np.testing.assert_allclose(run.q_des[-1], setup.goal_position, atol=1e-9)
    assert run.t_ctrl[-1] > setup.move_start + setup.move_duration


@pytest.mark.parametrize('case, change, joint', [
    ('floating', {'kinds': {1: 'floating'}}, 'joint1'),
    ('continuous', {'kinds': {2: 'continuous'}}, 'joint2'),
    ('prismatic', {'kinds': {3: 'prismatic'}}, 'joint3'),
    ('mimic', {'joint_extra': {4: '<mimic joint="joint3"/>'}}, 'joint4'),
    ('no inertial', {'inertial': {2: ''}}, 'joint2'),
    ('zero inertia', {'inertial': {3: '<inertial><mass value="0"/><inertia ixx="0" ixy="0" '
                                      'ixz="0" iyy="0" iyz="0" izz="0"/></inertial>'}}, 'joint3'),
    ('zero effort', {'limit': {1: '<limit lower="0" upper="1" effort="0" velocity="0.5"/>'}},
     'joint1'),
    ('no velocity', {'limit': {4: '<limit lower="0" upper="1" effort="2"/>'}}, 'joint4'),
])
def test_a_bad_urdf_exits_2_in_one_line_naming_the_joint(tmp_path, capsys, case, change, joint):
    path = tmp_path / 'bad.urdf'
    path.write_text(small_arm_urdf(**change))
    code = configure_arm.main(['--urdf', str(path), '-o', str(tmp_path / 'x.yaml')])
    err = capsys.readouterr().err
    assert code == 2, case
    assert err.count('\n') == 1 and f'joint {joint}' in err, err
    if case in ('continuous', 'prismatic', 'mimic'):
        assert '--joints' in err
    assert not (tmp_path / 'x.yaml').exists()


def test_joints_leave_out_the_unsupported_one_and_refuse_it_when_asked(tmp_path, capsys):
    path = tmp_path / 'grip.urdf'
    path.write_text(small_arm_urdf(kinds={4: 'prismatic'}))
    out = configure(tmp_path, capsys, path, ['joint1', 'joint2', 'joint3'])
    assert len(node_params(load_params(out), 'controller')['kp']) == 3
    code = configure_arm.main(['--urdf', str(path), '--joints', 'joint1', 'joint4', '-o',
                               str(tmp_path / 'y.yaml')])
    err = capsys.readouterr().err
    assert code == 2 and err.count('\n') == 1 and 'joint joint4 is prismatic' in err
    code = configure_arm.main(['--urdf', str(path), '--joints', 'joint1', 'elbow', '-o',
                               str(tmp_path / 'y.yaml')])
    err = capsys.readouterr().err
    assert code == 2 and err.count('\n') == 1 and 'no movable joint named elbow' in err
    assert not (tmp_path / 'y.yaml').exists()


def test_no_passing_gains_exit_2_in_one_line(tmp_path, capsys, small_urdf, monkeypatch):
    # a loop far faster than the 150 Hz estimate-driven step can hold: every check refuses it
    monkeypatch.setattr(arm_config, 'BANDWIDTHS', (3000.0,))
    code = configure_arm.main(['--urdf', str(small_urdf), '-o', str(tmp_path / 'z.yaml')])
    err = capsys.readouterr().err
    assert code == 2 and err.count('\n') == 1 and 'no gains' in err, err
    assert not (tmp_path / 'z.yaml').exists()


@needs_erd
def test_the_bag_sets_sigma_and_period(tmp_path, capsys):
    # the sample bag: the UR5 under the paper's sensor, sigma 0.0818 degrees at 150 Hz
    sigma, period, count = arm_config.measure_bag(
        UR5_BAG, [f'{j}_joint' for j in ('shoulder_pan', 'shoulder_lift', 'elbow', 'wrist_1',
                                         'wrist_2', 'wrist_3')])
    assert period == pytest.approx(1.0 / 150.0, rel=1e-6)
    assert count > 400
    assert sigma == pytest.approx(0.0818, rel=0.1)
    out = configure(tmp_path, capsys, UR5, extra=['--bag', str(UR5_BAG)])
    shared = yaml.safe_load(out.read_text())['/**']['ros__parameters']
    assert shared['position_noise_stddev_deg'] == pytest.approx(sigma, rel=1e-3)
    assert shared['sample_period'] == pytest.approx(1.0 / 150.0, rel=1e-9)


@needs_erd
def test_tune_estimator_on_another_arm_writes_none_of_the_pumas_values(tmp_path, capsys):
    from manip_observer.cli import tune_estimator
    out = tmp_path / 'tuned.yaml'
    code = tune_estimator.main([str(UR5_BAG), '-o', str(out), '--urdf', str(UR5),
                                '--estimators', 'filtered_diff'])
    assert code == 0, capsys.readouterr().err
    doc = yaml.safe_load(out.read_text())
    shared = doc['/**']['ros__parameters']
    assert Path(shared['urdf_path']) == UR5.resolve()
    assert len(shared['joints']) == 6
    assert 'rotor_inertia' not in shared                  # the PUMA's 4.71, 0.83
    lists = {(name, key): len(value) for name, section in doc.items()
             for key, value in section['ros__parameters'].items() if isinstance(value, list)}
    assert lists[('observer', 'gains')] == 6
    assert {k: n for k, n in lists.items() if n not in (1, 6)} == {}
    assert 'initial_position' not in doc['sim_arm']['ros__parameters']
    assert 'kp' not in doc['controller']['ros__parameters']
    params = load_params(out)
    assert node_params(params, 'observer')['estimator'] == 'filtered_diff'


def test_a_weak_joint_gets_the_largest_bandwidth_that_passes(tmp_path, capsys):
    # joint1 at 0.2 N m: the fallback filter's noise through K_d at the PUMA's bandwidth is
    # more than half of it, so the rule steps down
    path = tmp_path / 'weak.urdf'
    path.write_text(small_arm_urdf(
        limit={1: '<limit lower="0" upper="1.5" effort="0.2" velocity="0.5"/>'}))
    out = configure(tmp_path, capsys, path)
    params = load_params(out)
    arm = arm_config.check_nodes(params)
    kp = node_params(params, 'controller')['kp']
    omegas = [w for w in arm_config.BANDWIDTHS
              if np.allclose(arm_config.rule_gains(arm, w)['kp'], kp)]
    assert len(omegas) == 1 and omegas[0] < arm_config.BANDWIDTHS[0]
    k = arm_config.BANDWIDTHS.index(omegas[0])
    for omega in arm_config.BANDWIDTHS[:k]:      # every larger one is refused
        rule = arm_config.rule_gains(arm, omega)
        trial = {name: dict(section) for name, section in params.items()}
        trial['controller'].update(kp=rule['kp'], kd=rule['kd'], fallback_gains=[
            rule['estimators']['filtered_diff']] * 4)
        trial['observer'].update(gains=[rule['estimators']['observer']] * 4)
        with pytest.raises(ValueError, match='noise torque|delay'):
            arm_config.check_nodes(trial)


def test_the_shipped_puma_keeps_its_own_rotor_inertia(tmp_path, capsys):
    from manip_observer.config.paths import default_urdf
    out = configure(tmp_path, capsys, default_urdf())
    params = load_params(out)
    assert node_params(params, 'controller')['rotor_inertia'] == [4.71, 0.83]
    arm = arm_config.check_nodes(params)
    np.testing.assert_allclose(arm.rotor_inertia, [4.71, 0.83])


def test_gravity_beyond_the_effort_share_exits_2_naming_the_joint(tmp_path, capsys):
    path = tmp_path / 'heavy.urdf'
    path.write_text(small_arm_urdf(
        limit={2: '<limit lower="0" upper="2.0" effort="1.0" velocity="0.5"/>'}))
    code = configure_arm.main(['--urdf', str(path), '-o', str(tmp_path / 'h.yaml')])
    err = capsys.readouterr().err
    assert code == 2 and err.count('\n') == 1, err
    assert 'joint joint2: holding the move against gravity needs' in err
