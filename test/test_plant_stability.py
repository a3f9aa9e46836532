"""The plant's RK4 sub-steps: every step stable on a stiff joint, the PUMA's runs unchanged."""

from dataclasses import replace
import json
from pathlib import Path
import re
import subprocess
import sys

from manip_observer.cli.run_experiment import main as run_experiment
from manip_observer.config.params import load_arm
from manip_observer.core.hydro import HydroParams
from manip_observer.core.model import ArmModel
from manip_observer.core.plant import (MAX_STIFF_STEP, MAX_SUBSTEPS, Plant, stiffness,
                                       StiffPlantError)
from manip_observer.offline.closed_loop import Setup, simulate
from manip_observer.studies import arms
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent

#: two joints about vertical axes (no gravity torque): a 2 kg upper arm and, 0.3 m out, a light
#: hand with its centre of mass on its axis (izz 0.0005 kg m^2) and 5 N m s/rad of damping:
#: H is constant, and the hand's damping rate is about F_2 / H_22 = 10^4 1/s
STIFF = """<robot name="stiff_wrist"><link name="base"/>
<link name="upper"><inertial><origin xyz="0.15 0 0"/><mass value="2.0"/>
<inertia ixx="0.001" ixy="0" ixz="0" iyy="0.015" iyz="0" izz="0.015"/></inertial></link>
<joint name="shoulder" type="revolute"><parent link="base"/><child link="upper"/>
<axis xyz="0 0 1"/><limit lower="-2.5" upper="2.5" effort="40" velocity="2.0"/>
<dynamics damping="1.0"/></joint>
<link name="hand"><inertial><origin xyz="0 0 0"/><mass value="0.2"/>
<inertia ixx="0.0005" ixy="0" ixz="0" iyy="0.0005" iyz="0" izz="0.0005"/></inertial></link>
<joint name="wrist" type="revolute"><parent link="upper"/><child link="hand"/>
<origin xyz="0.3 0 0"/><axis xyz="0 0 1"/>
<limit lower="-2.5" upper="2.5" effort="20" velocity="2.0"/>
<dynamics damping="5.0"/></joint></robot>"""
#: the closed form of STIFF's H (kg m^2): H11 = izz1 + m1 c1^2 + m2 l1^2 + izz2, H12 = H22 = izz2
H_STIFF = np.array([[0.015 + 2.0 * 0.15 ** 2 + 0.2 * 0.3 ** 2 + 0.0005, 0.0005],
                    [0.0005, 0.0005]])
F_STIFF = np.array([1.0, 5.0])   # N m s/rad
#: the envelope launch.sh --max-error checks (its default 2 degrees), the final error of
#: test_nodes' three-node run, and no command within 1 % of an effort limit
MAX_ERROR_DEG = 2.0
FINAL_ERROR_DEG = 0.5


@pytest.fixture(scope='module')
def stiff_urdf(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp('stiff') / 'stiff_wrist.urdf'
    path.write_text(STIFF)
    return path


def _closed_form_rate() -> float:
    return float(np.max(np.linalg.eigvals(np.linalg.solve(H_STIFF, np.diag(F_STIFF))).real))


def test_the_stiffness_is_the_largest_damping_rate_of_the_closed_form():
    arm = ArmModel.from_urdf_string(STIFF)
    s = stiffness(arm)
    # H is constant here, so every configuration gives the closed form's rate; the eigenvalue
    # solvers differ by rounding on a 2 x 2 of condition about 10^3: 1e-9 relative
    assert s.rate == pytest.approx(_closed_form_rate(), rel=1e-9)
    assert 1.0e4 <= s.rate < 1.01e4 and s.joint == 'wrist'
    plant = Plant(arm, np.zeros(2), physics_rate=1500.0)
    # h dt = 6.7 at 1500 Hz: 5 sub-steps bring it to 1.34 <= 1.5 (4 would give 1.68)
    assert plant.substeps(1) == 5 and plant.substeps(3) == 14
    assert 'RK4 step 0.133 ms x5' in plant.describe_step() and 'joint wrist' in \
        plant.describe_step()


def test_the_water_drag_counts_at_the_velocity_limit():
    # the hand alone in water, Morison drag at r = 0.1 m on its axis' x: the point moves at
    # r q' and the torque is -(d_l + d_q r |q'|) r^2 q', whose slope at the URDF's 2 rad/s is
    # (d_l + 2 d_q r 2) r^2
    arm = ArmModel.from_urdf_string(STIFF, joints=['wrist'])
    r, dl, dq = 0.1, 40.0, 300.0    # m, N s/m, N s^2/m^2
    water = HydroParams(1000.0, drag_linear=[dl], drag_quadratic=[dq], drag_point=[r, 0, 0])
    plant = Plant(arm, np.zeros(1), physics_rate=1500.0, hydro=water)
    expected = (F_STIFF[1] + (dl + 2.0 * dq * r * 2.0) * r ** 2) / H_STIFF[1, 1]
    # 1e-12: a sum of three terms and one division of float64 numbers of size 10^4
    assert plant.stiffness.rate == pytest.approx(expected, rel=1e-12)
    # 13200 1/s: 6 sub-steps at 1500 Hz where the dry hand takes 5
    assert plant.substeps(1) == 6
    assert Plant(arm, np.zeros(1), physics_rate=1500.0).substeps(1) == 5


def test_sub_steps_follow_the_exact_decay_where_one_long_step_blows_up():
    # the hand alone, the upper arm held: v' = (tau - F v) / I, v(t) = v_inf + (v0 - v_inf)
    # e^(-h t) with h = F / I = 10^4 1/s, in closed form
    arm = ArmModel.from_urdf_string(STIFF, joints=['wrist'])
    h = F_STIFF[1] / H_STIFF[1, 1]
    tau, v0 = np.array([2.0]), np.array([-1.0])    # N m, rad/s
    v_inf = tau[0] / F_STIFF[1]
    ruled = Plant(arm, np.zeros(1), v0, physics_rate=1500.0)
    bare = Plant(arm, np.zeros(1), v0, physics_rate=1500.0, stability_rule=False)
    for _ in range(30):
        ruled.advance(tau, 2)
        bare.advance(tau, 2)
    t = 60 / 1500.0
    exact = v_inf + (v0[0] - v_inf) * np.exp(-h * t)
    # 400 h t e-folds later the start is forgotten: RK4's error is then its fixed point's,
    # exact for a constant effort (v_inf to rounding)
    assert ruled.v[0] == pytest.approx(exact, rel=1e-12)
    assert ruled.t == pytest.approx(t, rel=1e-15) and ruled.steps == 60
    assert not abs(bare.v[0]) < 1e3     # RK4 at h dt = 13: |R| = 900 per step


def test_a_plant_beyond_the_sub_step_cap_is_refused_naming_the_joint():
    arm = ArmModel.from_urdf_string(STIFF)
    rate = _closed_form_rate()
    slowest = rate / (MAX_STIFF_STEP * MAX_SUBSTEPS)   # Hz: exactly the cap's sub-steps
    Plant(arm, np.zeros(2), physics_rate=slowest * 1.01)
    with pytest.raises(StiffPlantError) as err:
        Plant(arm, np.zeros(2), physics_rate=slowest * 0.95)
    text = str(err.value)
    assert 'joint wrist' in text and f'more than {MAX_SUBSTEPS}' in text and '\n' not in text
    Plant(arm, np.zeros(2), physics_rate=slowest * 0.95, stability_rule=False)   # tests only


def _stiff_setup(urdf: Path, estimator: str = 'observer') -> Setup:
    setup = Setup.from_params()   # the paper's run_experiment: 750 Hz, RK4 steps <= 4 ms
    setup = replace(setup, urdf_path=str(urdf), rotor_inertia=None, duration=2.5)
    arm = load_arm(str(urdf))
    setups, _ = arms.arm_setups(setup, arm, [estimator])
    return setups[estimator]


def _envelope(run, goal) -> tuple:
    err = np.degrees(np.abs(run.q_true - run.q_des))
    final = np.degrees(np.abs(run.q_true[-1] - np.asarray(goal)))
    return err.max(axis=0), final


def test_the_offline_experiment_tracks_a_stiff_wrist_and_diverges_without_the_rule(stiff_urdf):
    setup = _stiff_setup(stiff_urdf)
    arm = load_arm(str(stiff_urdf))
    run = simulate(setup, 'observer', 0, arm)
    assert not run.diverged
    worst, final = _envelope(run, setup.goal_position)
    assert np.all(worst < MAX_ERROR_DEG) and np.all(final < FINAL_ERROR_DEG), (worst, final)
    assert run.saturated == 0.0
    print(f'offline stiff wrist: max error {worst} deg, final {final} deg')
    # the move is done: q_d at the goal for the last 0.4 s at least
    assert run.t_ctrl[-1] - (1.0 + setup.move_duration) > 0.4
    bare = simulate(replace(setup, stability_rule=False), 'observer', 0, arm)
    assert bare.diverged and bare.diverged_joint == 'wrist'


@pytest.mark.parametrize('physics_rate, max_step', [(1500.0, 0.0), (750.0, 0.004)])
def test_the_puma_run_is_the_same_with_the_rule(physics_rate, max_step):
    setup = replace(Setup.from_params(), physics_rate=physics_rate, max_physics_step=max_step,
                    duration=2.0)
    arm = load_arm(setup.urdf_path, setup.joints, setup.rotor_inertia)
    plant = Plant(arm, np.zeros(2), physics_rate=physics_rate)
    assert plant.substeps(setup.steps_per_advance()) == 1
    ruled = simulate(setup, 'observer', 0, arm)
    bare = simulate(replace(setup, stability_rule=False), 'observer', 0, arm)
    for key in ('q_true', 'v_true', 'tau', 'v_est'):
        np.testing.assert_array_equal(getattr(ruled, key), getattr(bare, key), err_msg=key)


def test_run_experiment_says_the_step_and_a_diverged_study_in_one_line(stiff_urdf, tmp_path,
                                                                       capsys):
    argv = ['--urdf', str(stiff_urdf), '--estimators', 'filtered_diff', '--seeds', '2',
            '--duration', '0.5', '--jobs', '1', '--no-figures']
    assert run_experiment(['--out', str(tmp_path / 'ruled'), *argv]) == 0
    out = capsys.readouterr().out
    assert out.startswith('plant stiff_wrist.urdf: physics 750 Hz, RK4 step 0.148 ms x27 ')
    step = '    max_physics_step: 0.004\n'
    params = (ROOT / 'config' / 'paper.yaml').read_text().replace(
        step, step + '    stability_rule: false\n')
    assert 'stability_rule' in params
    (tmp_path / 'bare.yaml').write_text(params)
    res = subprocess.run([sys.executable, '-m', 'manip_observer.cli.run_experiment', '--out',
                          str(tmp_path / 'bare'), '--params', str(tmp_path / 'bare.yaml'),
                          '--quiet', *argv], capture_output=True, text=True, timeout=120)
    assert res.returncode == 1, res.stderr
    assert res.stderr.splitlines() == [
        'run_experiment: stiff_wrist.urdf: 2 of 2 runs diverged (fastest joint when stopped: '
        f'wrist in 2); their figures are not results; see {tmp_path / "bare" / "metrics.json"}']
    assert res.stdout == ''
    data = json.loads((tmp_path / 'bare' / 'metrics.json').read_text())
    assert data['filtered_diff']['diverged_joints'] == {'wrist': 2}


def _live_params(path: Path, urdf: Path) -> Path:
    """Write the three nodes' parameter file for STIFF: the any-arm rule's gains and task."""
    arm = load_arm(str(urdf))
    _, rule = arms.arm_setups(Setup.from_params(), arm, ['observer'])
    values = {
        # in lockstep the loop's delay is the simulated one: no wall-clock delay budget
        '/**': {'urdf_path': str(urdf), 'use_sim_time': True, 'max_loop_delay': 0.0},
        'sim_arm': {'lockstep': True, 'initial_position': rule['initial_position']},
        'observer': {'lockstep': True, 'estimator': 'observer',
                     'gains': [rule['estimator_gains']['observer']]},
        'controller': {'lockstep': True, 'kp': rule['kp'], 'kd': rule['kd'],
                       'goal_position': rule['goal_position'], 'move_start': 0.3,
                       'move_duration': rule['move_duration']},
    }
    path.write_text(json.dumps({k: {'ros__parameters': v} for k, v in values.items()}))
    return path   # JSON is YAML


def test_the_lockstep_sim_arm_tracks_a_stiff_wrist(ros, stiff_urdf, tmp_path):
    from manip_observer.ros.controller_node import ControllerNode
    from manip_observer.ros.observer_node import ObserverNode
    from manip_observer.ros.sim_arm_node import SimArmNode
    from manip_observer.ros.messages import stamp_to_seconds
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray
    args = ['--ros-args', '--params-file', str(_live_params(tmp_path / 'p.yaml', stiff_urdf))]
    sim = ros.add(SimArmNode(context=ros.context, cli_args=args))
    assert sim.plant.substeps(1) == 5     # h dt = 6.7 at 1500 Hz: 5 RK4 steps per period
    ros.add(ObserverNode(context=ros.context, cli_args=args))
    ctl = ros.add(ControllerNode(context=ros.context, cli_args=args))
    true = ros.collect(JointState, 'joint_states_true')
    commands = ros.collect(Float64MultiArray, 'effort_controller/commands')
    assert ros.spin_until(lambda: ctl.trajectory is not None, 30.0)
    traj = ctl.trajectory
    end = traj.t_end + 0.5   # s of simulated time: the move and half a second at rest
    # wall-time bound: a lockstep run goes at the speed the machine allows
    assert ros.spin_until(lambda: true and stamp_to_seconds(true[-1].header.stamp) > end, 120.0)
    t = np.array([stamp_to_seconds(m.header.stamp) for m in true])
    q = np.array([m.position for m in true])
    moving = t >= traj.t0
    q_d = np.array([traj.sample(ti)[0] for ti in t[moving]])
    worst = np.degrees(np.max(np.abs(q[moving] - q_d), axis=0))
    final = np.degrees(np.abs(q[-1] - traj.sample(t[-1])[0]))
    tau = np.abs(np.array([c.data for c in commands]))
    limit = sim.arm.effort_limit
    print(f'lockstep stiff wrist: max error {worst} deg, final {final} deg, largest command '
          f'{tau.max(axis=0)} N m of {limit}; kp {ctl.controller.kp}')
    assert np.all(np.isfinite(q)) and np.all(worst < MAX_ERROR_DEG), worst
    assert np.all(final < FINAL_ERROR_DEG), final
    assert len(tau) > 100 and not np.any(tau >= 0.99 * limit), tau.max(axis=0)


@pytest.mark.live
def test_the_sim_arm_refuses_a_physics_rate_too_slow_for_the_wrist_in_one_line(stiff_urdf):
    # 150 Hz: h dt = 67, 45 sub-steps per period, more than the cap
    res = subprocess.run([sys.executable, '-m', 'manip_observer.ros.sim_arm_node', '--ros-args',
                          '-p', f'urdf_path:={stiff_urdf}', '-p', 'physics_rate:=150.0',
                          '-p', 'publish_rate:=150.0'], capture_output=True, text=True,
                         timeout=60, cwd=ROOT)
    lines = res.stderr.strip().splitlines()
    assert res.returncode == 2 and len(lines) == 1, res.stderr
    assert lines[0].startswith('sim_arm_node: parameter physics_rate: 150 Hz needs 45 RK4 '
                               'sub-steps per period') and 'joint wrist' in lines[0], lines


def test_a_studys_start_up_line_gives_each_cases_own_step(tmp_path, capsys):
    # the cases' plants are not the nominal one: friction x2 doubles the viscous damping rate
    # (h = F / M is linear in F: the PUMA's elbow is the stiffest joint in both)
    argv = ['--study', 'mismatch', '--cases', 'nominal', 'friction_x2', '--estimators',
            'filtered_diff', '--seeds', '1', '--duration', '0.5', '--jobs', '1', '--no-figures',
            '--out', str(tmp_path / 'study')]
    assert run_experiment(argv) == 0
    line = capsys.readouterr().out.splitlines()[0]
    found = dict(re.findall(r'(nominal|friction_x2) x1 \(h = ([0-9.]+) 1/s on elbow\)', line))
    assert set(found) == {'nominal', 'friction_x2'}, line
    assert float(found['friction_x2']) == pytest.approx(2.0 * float(found['nominal']), rel=1e-3)
