"""
The water in the estimators' and controller's model (``model_water``): the same H, C, g and
drag as the simulated arm in water, so that psi is the plant's acceleration.
"""

from pathlib import Path

from manip_observer.config.params import load_arm
from manip_observer.core.hydro import model_in_water
from manip_observer.core.model import ModelError
from manip_observer.core.plant import Plant
from manip_observer.offline.closed_loop import Setup
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
WATER = Setup.from_params(str(ROOT / 'config' / 'underwater.yaml')).hydro()


def states(n: int = 20):
    rng = np.random.default_rng(4)
    for _ in range(n):
        yield (rng.uniform(-2.0, 2.0, 2), rng.uniform(-2.0, 2.0, 2),
               rng.uniform(-80.0, 80.0, 2))


def test_psi_of_the_wet_model_is_the_plants_acceleration_in_water():
    dry = load_arm()
    wet = model_in_water(dry, WATER)
    worst_dry = 0.0
    for q, v, tau in states():
        plant = Plant(dry, q, v, 750.0, hydro=WATER)
        a = plant.acceleration(tau)
        # one articulated-body pass each way: equal to rounding (1e-12 of a ~100 rad/s^2 scale)
        np.testing.assert_allclose(wet.psi(q, v, tau), a, rtol=0, atol=1e-9)
        np.testing.assert_allclose(wet.inverse_dynamics(q, v, a), tau, rtol=0, atol=1e-8)
        worst_dry = max(worst_dry, float(np.abs(dry.psi(q, v, tau) - a).max()))
        # at rest the model's g is the plant's holding torque (buoyancy, lift of the added mass)
        np.testing.assert_allclose(wet.gravity(q), Plant(dry, q, 0 * v, 750.0,
                                                         hydro=WATER).holding_torque(),
                                   rtol=0, atol=1e-9)
    assert worst_dry > 1.0   # rad/s^2: the dry model's psi is far off in this water


def test_the_wet_model_carries_the_added_mass_buoyancy_and_drag():
    dry = load_arm()
    wet = model_in_water(dry, WATER)
    q, v = np.array([0.3, 0.8]), np.array([0.7, -0.5])
    assert np.all(np.diag(wet.inertia(q)) > np.diag(dry.inertia(q)))   # added mass
    assert np.all(np.abs(wet.gravity(q)) < np.abs(dry.gravity(q)))     # buoyancy
    drag = wet.water_drag(q, v)
    assert float(v @ drag) < 0.0   # dissipative (per joint it need not oppose: the coupling)
    np.testing.assert_allclose(wet.water_drag(q, 0 * v), 0.0, atol=1e-12)
    assert not wet.linear_dynamics and dry.water is None
    assert float(2 * v @ wet.water_drag(q, 2 * v)) < 4.0 * float(v @ drag)   # quadratic part


def test_model_water_without_water_or_with_a_net_weight_is_refused():
    dry = load_arm()
    with pytest.raises(ModelError, match='no water term'):
        model_in_water(dry, Setup().hydro())
    dry.set_net_weight(np.ones((2, 4)))
    with pytest.raises(ModelError, match='counted twice'):
        model_in_water(dry, WATER)


LIVE = [str(ROOT / 'config' / f) for f in ('manip_observer.yaml', 'underwater.yaml')]
MODELLED = LIVE + [str(ROOT / 'config' / 'underwater_model.yaml')]
GOAL = [1.0, 1.5]   # rad, manip_observer.yaml's goal_position


def envelope(run) -> tuple:
    """(largest, final) tracking error in degrees over the joints, and the share at a limit."""
    np.testing.assert_allclose(run.q_des[-1], GOAL)   # the move ran (a hold also tracks)
    err = np.degrees(np.abs(run.q_true - run.q_des))
    final = err[run.t_ctrl >= run.t_ctrl[-1] - 0.5]
    return float(err.max()), float(final.max()), run.saturated


def wet_setup(files) -> Setup:
    setup = Setup.from_params(files)
    setup.duration = 8.0   # the move (move_start 1 s + 3 s) and 4 s at the goal
    return setup


@pytest.mark.parametrize('estimator', ['observer', 'filtered_diff'])
def test_the_main_job_in_water_holds_the_envelope_with_the_water_in_the_model(estimator):
    from manip_observer.offline.closed_loop import simulate
    dry = wet_setup(LIVE)
    wet = wet_setup(MODELLED)
    assert not dry.model_water and wet.model_water and dry.hydro() == wet.hydro()
    largest, final, _ = envelope(simulate(dry, estimator, 0))
    assert largest > 2.0 and final > 0.5   # the dry model: the buoyancy held by K_p alone
    largest, final, saturated = envelope(simulate(wet, estimator, 0))
    assert largest <= 2.0 and final <= 0.5 and saturated == 0.0, (largest, final)


@pytest.mark.parametrize('volume, drag', [(0.8, 0.5), (1.2, 0.5), (1.2, 1.0)])
def test_the_model_water_off_by_a_fifth_holds_the_envelope_with_the_disturbance_feedforward(
        volume, drag):
    # the model's buoyancy volumes (and added mass) off by 20 %, its drag halved; the plant's
    # water is the file's. Eq. (6) alone then holds a buoyancy error of 0.2 rho g V r by K_p
    # (observer: 4.1-5.6 deg largest, 1.7-1.9 final); model_kf's d^ fed forward cancels it
    from dataclasses import replace
    from manip_observer.offline.closed_loop import simulate
    setup = wet_setup(MODELLED)
    true = setup.hydro()
    off = replace(true, buoyancy_volume=tuple(volume * x for x in true.buoyancy_volume),
                  added_mass=tuple(volume * x for x in true.added_mass),
                  drag_linear=tuple(drag * x for x in true.drag_linear),
                  drag_quadratic=tuple(drag * x for x in true.drag_quadratic))
    arm = model_in_water(load_arm(), off)
    largest, final, _ = envelope(simulate(setup, 'observer', 0, arm=arm))
    assert largest > 2.0 and final > 0.5, (largest, final)   # the model error shows
    setup.disturbance_feedforward = True
    largest, final, saturated = envelope(simulate(setup, 'model_kf', 0, arm=arm))
    assert largest <= 2.0 and final <= 0.5 and saturated == 0.0, (largest, final)


@pytest.mark.live
def test_launch_in_water_with_the_water_in_the_model_holds_the_envelope(tmp_path):
    # the main job on the overlay pair, in lockstep (the same run on any machine): the nodes
    # take model_water and the water from the /** sections of the files, in order
    import subprocess
    from manip_observer.bag.same_run import COMMANDS, run_content
    bag = tmp_path / 'bag'
    files = ['config/underwater.yaml', 'config/underwater_model.yaml']
    res = subprocess.run(['bash', str(ROOT / 'scripts' / 'launch.sh'), '--lockstep',
                          '--record', str(bag), *[a for f in files for a in ('--params', f)]],
                         cwd=ROOT, capture_output=True, text=True, timeout=200)
    assert res.returncode == 0, res.stderr[-3000:]     # largest error <= 2 deg, none at a limit
    run = run_content(bag)
    true = np.array([r[2] for r in run['/joint_states_true']])
    assert np.degrees(np.abs(true[-75:] - GOAL)).max() <= 0.5   # at the goal, the last 0.5 s
    # at rest the effort is the wet arm's holding torque, K_p x the final error from it at most
    # (120 N m/rad x 0.5 deg = 1 N m), far below the dry arm's g(q)
    rest = np.mean(run[COMMANDS][-125:], axis=0)
    dry = load_arm()
    wet = Plant(dry, np.array(GOAL), np.zeros(2), 750.0, hydro=WATER).holding_torque()
    np.testing.assert_allclose(rest, wet, rtol=0, atol=1.0)
    assert abs(rest[0]) < abs(dry.gravity(np.array(GOAL))[0]) - 5.0


def test_replay_takes_the_water_in_the_model_from_the_files_as_the_node_does():
    # replay_bag's and tune_estimator's pipeline (offline.replay.make_pipeline) reads
    # model_water and the shared water keys from the observer's section, as observer_node does
    from manip_observer.config.params import load_params_files, node_params
    from manip_observer.offline.replay import make_pipeline, ReplaySettings
    wet = make_pipeline(ReplaySettings(), node_params(load_params_files(MODELLED), 'observer'))
    dry = make_pipeline(ReplaySettings(), node_params(load_params_files(LIVE), 'observer'))
    assert wet.model.water is not None and dry.model.water is None
    q, v, tau = next(states())
    np.testing.assert_allclose(wet.model.psi(q, v, tau), model_in_water(load_arm(), WATER).psi(
        q, v, tau), rtol=0, atol=1e-12)
