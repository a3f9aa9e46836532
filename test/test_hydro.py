"""The arm in water: buoyancy, drag and added mass against hand-computed one-link cases."""

from dataclasses import replace
import math
from pathlib import Path

from manip_observer.config.params import load_arm
from manip_observer.config.tables import ParamError
from manip_observer.core.hydro import Hydrodynamics, HydroParams
from manip_observer.core.model import ArmModel, ModelError
from manip_observer.core.plant import Plant
from manip_observer.offline.closed_loop import Setup, simulate
from manip_observer.ros.sim_arm_node import SimArmNode
import numpy as np
import pytest
from rclpy.parameter import Parameter
from ros_helpers import Harness
from sensor_msgs.msg import JointState

ROOT = Path(__file__).resolve().parent.parent
RHO, G = 1025.0, 9.81   # kg/m^3, m/s^2

#: one link of 3 kg, centre of mass 0.1 m out along x, axis -y (a positive angle lifts it)
ONE_LINK = """<?xml version="1.0"?>
<robot name="one_link">
  <link name="base"/>
  <joint name="j" type="revolute">
    <parent link="base"/><child link="bar"/>
    <origin xyz="0 0 0" rpy="0 0 0"/><axis xyz="0 -1 0"/>
    <limit lower="-3" upper="3" effort="100" velocity="5"/>
    <dynamics damping="0.0"/>
  </joint>
  <link name="bar">
    <inertial>
      <origin xyz="0.1 0 0" rpy="0 0 0"/><mass value="3.0"/>
      <inertia ixx="0.01" ixy="0" ixz="0" iyy="0.02" iyz="0" izz="0.02"/>
    </inertial>
  </link>
</robot>
"""


@pytest.fixture(scope='module')
def bar():
    return ArmModel.from_urdf_string(ONE_LINK)


@pytest.mark.parametrize('q', [0.0, 0.7, -1.2, 2.5])
def test_buoyancy_is_rho_g_v_times_its_lever_arm_at_rest(bar, q):
    volume, r = 0.002, 0.3   # m^3, m
    water = Hydrodynamics(bar, HydroParams(RHO, [volume], [r, 0.0, 0.0]))
    lever = r * math.cos(q)   # m, horizontal distance of the centre of buoyancy to the axis
    expected = RHO * G * volume * lever   # N m, upward force: it lifts the link
    np.testing.assert_allclose(water.torque(np.array([q]), np.zeros(1)), [expected],
                               rtol=1e-12, atol=1e-12)
    # a centre of buoyancy off the link's axis: the lever arm is its horizontal distance
    off = Hydrodynamics(bar, HydroParams(RHO, [volume], [r, 0.0, 0.05]))
    lever = r * math.cos(q) - 0.05 * math.sin(q)
    np.testing.assert_allclose(off.torque(np.array([q]), np.zeros(1)),
                               [RHO * G * volume * lever], rtol=1e-12, atol=1e-12)
    # the plant at rest: held by g(q) less the buoyancy's moment, it does not move
    plant = Plant(bar, np.array([q]), hydro=HydroParams(RHO, [volume], [r, 0.0, 0.0]))
    held = bar.gravity(np.array([q])) - expected
    np.testing.assert_allclose(plant.holding_torque(), held, atol=1e-12)
    np.testing.assert_allclose(plant.acceleration(held), [0.0], atol=1e-12)


@pytest.mark.parametrize('omega', [0.8, -1.5, 3.0])
def test_drag_torque_matches_the_hand_computed_single_link(bar, omega):
    r, dl, dq = 0.4, 2.0, 30.0   # m, N s/m, N s^2/m^2
    water = Hydrodynamics(bar, HydroParams(RHO, drag_linear=[dl], drag_quadratic=[dq],
                                           drag_point=[r, 0.0, 0.0]))
    v = omega * r   # m/s, the point's speed
    expected = -(dl + dq * abs(v)) * v * r   # N m
    for q in (0.0, 1.1):   # drag does not depend on the configuration here
        np.testing.assert_allclose(water.torque(np.array([q]), np.array([omega])), [expected],
                                   rtol=1e-12)
    # the plant feels it: its acceleration is the drag torque over the link's inertia
    plant = Plant(bar, np.zeros(1), np.array([omega]), hydro=water.params)
    H = bar.inertia(np.zeros(1))[0, 0]
    dry = bar.psi(np.zeros(1), np.array([omega]), np.zeros(1))[0]
    np.testing.assert_allclose(plant.acceleration(np.zeros(1)), [dry + expected / H],
                               rtol=1e-12)


def test_added_mass_adds_inertia_but_no_weight():
    arm = load_arm()
    params = HydroParams(RHO, added_mass=[8.7, 2.4], buoyancy_center=[0.216, 0, 0, 0.215, 0, 0])
    water = Hydrodynamics(arm, params)
    rng = np.random.default_rng(1)
    for q in rng.uniform(-2.0, 2.0, (5, 2)):
        dH = water.arm.inertia(q) - arm.inertia(q)
        assert np.all(np.linalg.eigvalsh(dH) > 1e-3)   # kg m^2: heavier to accelerate
        np.testing.assert_allclose(water.gravity(q), arm.gravity(q), atol=1e-10)
        plant = Plant(arm, q, hydro=params)
        np.testing.assert_allclose(plant.acceleration(arm.gravity(q)), 0.0, atol=1e-10)
    # by hand on the forearm alone: m_a r^2 more about the elbow
    np.testing.assert_allclose(dH[1, 1], 2.4 * 0.215 ** 2, rtol=1e-12)


def _energies(arm, params, seconds=2.0):
    plant = Plant(arm, np.array([0.3, -0.4]), np.array([1.0, -2.0]), 1500.0, hydro=params)
    energy = [plant.water.energy(plant.q, plant.v)]
    while plant.t < seconds:
        plant.step(np.zeros(2))
        energy.append(plant.water.energy(plant.q, plant.v))
    return np.array(energy)


def test_energy_falls_with_drag_under_zero_effort_and_is_kept_without():
    arm = load_arm()
    arm.F = np.zeros(2)   # no joint friction: the water is the only loss
    water = Setup.from_params(str(ROOT / 'config' / 'underwater.yaml')).hydro()
    still = HydroParams(water.water_density, water.buoyancy_volume, water.buoyancy_center,
                        water.added_mass)
    kept = _energies(arm, still)   # buoyancy and added mass only: conservative
    assert np.max(np.abs(kept - kept[0])) < 1e-6 * abs(kept[0]) + 1e-6, np.ptp(kept)
    lost = _energies(arm, water)
    assert np.all(np.diff(lost) < 1e-9), np.max(np.diff(lost))
    assert lost[-1] < lost[0] - 1.0   # J: the drag takes a real share


def test_no_water_is_bit_identical_to_the_dry_simulation():
    # two computations in this process: water terms of zero change no bit of the dry run
    keys = ('pos_err_rms_deg', 'vel_err_rms', 'est_err_rms', 'dtau_rms')
    m_dry = simulate(Setup(duration=2.0), 'observer', 3).metrics()
    before = {'observer': {k: m_dry[k] for k in keys}}
    zero = Setup(duration=2.0, buoyancy_volume=[0.0], added_mass=[0.0, 0.0],
                 drag_linear=[0.0], drag_quadratic=[0.0], drag_point=[0.1, 0.0, 0.0])
    m = simulate(zero, 'observer', 3).metrics()
    assert {k: m[k] for k in before['observer']} == before['observer']
    # the same with the plant stepped from event to event (the package's run_experiment)
    dry = simulate(Setup(duration=2.0, max_physics_step=0.004), 'observer', 3)
    wet = simulate(replace(zero, max_physics_step=0.004), 'observer', 3)
    np.testing.assert_array_equal(wet.q_true_s, dry.q_true_s)
    np.testing.assert_array_equal(wet.tau, dry.tau)
    assert wet.metrics() != m   # it is a different integration (test_experiment: how far)


def test_the_experiment_reads_the_water_and_it_is_a_model_error():
    setup = Setup.from_params(str(ROOT / 'config' / 'underwater.yaml'))
    assert setup.hydro().enabled() and setup.kp == [100.0, 500.0]
    setup.duration = 2.0
    wet = simulate(setup, 'observer', 3)
    dry = simulate(Setup(duration=2.0), 'observer', 3)
    assert not wet.diverged
    # the controller's g(q) is the dry one: the buoyancy pushes the arm off its set point
    assert wet.metrics()['pos_err_rms_deg'][0] > 10 * dry.metrics()['pos_err_rms_deg'][0]
    # in water the plant keeps one RK4 step per physics period (the drag is held over one):
    # max_physics_step changes nothing there
    wet_events = simulate(replace(setup, max_physics_step=0.004), 'observer', 3)
    np.testing.assert_array_equal(wet_events.q_true_s, wet.q_true_s)
    np.testing.assert_array_equal(wet_events.tau, wet.tau)
    with pytest.raises(ModelError, match='drag_point'):
        simulate(Setup(duration=0.1, drag_linear=[1.0], drag_point=[0.1, 0.0]), 'observer', 0)


@pytest.mark.live
@pytest.mark.timeout(60)
def test_sim_arm_node_runs_in_water_from_the_two_parameter_files():
    ros = Harness()
    try:
        files = ['--ros-args', '--params-file', str(ROOT / 'config' / 'manip_observer.yaml'),
                 '--params-file', str(ROOT / 'config' / 'underwater.yaml')]
        sim = ros.add(SimArmNode(context=ros.context, cli_args=files))
        assert sim.plant.water is not None
        assert list(sim.get_parameter('drag_quadratic').value) == [35.0, 18.0]
        true = ros.collect(JointState, 'joint_states_true')
        assert ros.spin_until(lambda: len(true) >= 15, 10.0)
        # held before the first command by g(q) less the buoyancy: at rest, that effort
        q0 = np.zeros(2)
        held = sim.plant.water.gravity(q0)
        assert np.all(held < sim.arm.gravity(q0) - 1.0)
        for m in true:
            np.testing.assert_allclose(m.position, q0, atol=1e-9)
            np.testing.assert_allclose(m.velocity, 0.0, atol=1e-9)
            np.testing.assert_allclose(m.effort, held, atol=1e-9)
        with pytest.raises(ParamError, match='buoyancy_center'):
            SimArmNode(context=ros.context, parameter_overrides=[
                Parameter('buoyancy_volume', value=[0.001]),
                Parameter('buoyancy_center', value=[0.1, 0.0])])
    finally:
        ros.close()
