"""The live suite on any arm: configure_arm's file, run in lockstep, tracks the move it writes."""

from pathlib import Path
import subprocess
import xml.etree.ElementTree as ElementTree

from arm_urdfs import needs_erd, PANDA, PANDA_ARM, UR5, write_small_urdf
from manip_observer.bag.bagfile import BagReader, stamp_to_ns
from manip_observer.cli import configure_arm
from manip_observer.config.params import load_params, node_params
import numpy as np
import pytest

pytestmark = [pytest.mark.live, pytest.mark.timeout(240)]

ROOT = Path(__file__).resolve().parent.parent
LAUNCH = ROOT / 'scripts' / 'launch.sh'
#: s of simulated time after the move: 0.5 s to settle, then the 0.5 s the final error is over
SETTLE = 1.0
FINAL_WINDOW = 0.5
SAMPLE_RATE = 150.0            # Hz, the file's sample_period
MAX_ERROR_DEG = 2.0
FINAL_ERROR_DEG = 0.5
LIMIT_SHARE = 0.99             # a command within 1 % of an effort limit


def effort_limits(urdf: Path, joints) -> np.ndarray:
    """Return the URDF's effort limits of ``joints``, in their order."""
    limits = {j.get('name'): float(j.find('limit').get('effort'))
              for j in ElementTree.parse(urdf).getroot().iter('joint')
              if j.find('limit') is not None and j.find('limit').get('effort')}
    return np.array([limits[j] for j in joints])


def read_run(bag: Path) -> dict:
    """Return a run's true and desired joint states (stamp ns, names, positions) and commands."""
    run = {'/joint_states_true': [], '/desired_joint_states': [], 'commands': []}
    with BagReader(bag) as reader:
        for m in reader.messages():
            if m.topic in run:
                msg = reader.deserialize(m.rawdata, m.msgtype)
                run[m.topic].append((stamp_to_ns(msg.header.stamp), tuple(msg.name),
                                     tuple(msg.position)))
            elif m.topic == '/effort_controller/commands':
                run['commands'].append(tuple(reader.deserialize(m.rawdata, m.msgtype).data))
    return run


def envelope(run: dict, joints, limits: np.ndarray) -> tuple:
    """
    Return the largest |q_true - q_desired| and the final error per joint (deg), the commands.

    q_desired is interpolated linearly at the true samples' stamps within its span; the final
    error is over the last 0.5 s against the last desired position.
    """
    true = sorted(run['/joint_states_true'])
    desired = sorted(run['/desired_joint_states'])
    assert {names for _, names, _ in true + desired} == {tuple(joints)}
    t_true = np.array([t for t, _, _ in true]) * 1e-9
    q_true = np.array([q for _, _, q in true])
    t_des = np.array([t for t, _, _ in desired]) * 1e-9
    q_des = np.array([q for _, _, q in desired])
    inside = (t_true >= t_des[0]) & (t_true <= t_des[-1])
    q_d = np.column_stack([np.interp(t_true[inside], t_des, q_des[:, j])
                           for j in range(len(joints))])
    largest = np.degrees(np.abs(q_true[inside] - q_d)).max(axis=0)
    last = t_true >= t_true[-1] - FINAL_WINDOW
    final = np.degrees(np.abs(q_true[last] - q_des[-1])).max(axis=0)
    commands = np.array(run['commands'], dtype=float)
    assert commands.ndim == 2 and commands.shape[1] == len(joints), commands.shape
    at_limit = int(np.any(np.abs(commands) >= LIMIT_SHARE * limits, axis=1).sum())
    return largest, final, at_limit, q_des


#: panda_joint1's slowest closed-loop mode at the move's goal: -0.11 +- 0.99j 1/s (the
#: linearised H(q) e'' + K_d e' + K_p e = 0), K_p = M omega^2 at the lightest effective inertia
#: M over the range, 9 times lighter there; 1 s after the move it crosses the goal, then swings
#: out to 0.6 degrees
PANDA_SWING = ('panda_joint1 swings about its goal at 1 rad/s, damping ratio 0.11: the gains of '
               'the lightest effective inertia over the range, 9x lighter than at the goal')


@pytest.mark.parametrize('arm, rest', [
    ('small', 'settle'), pytest.param('ur5', 'settle', marks=needs_erd),
    # the Panda's 1 s after the move is within 0.5 degrees (0.26) only because the swing has
    # not come back yet: judged over the file's own rest it fails, and the test says so
    pytest.param('panda', 'file', marks=[needs_erd, pytest.mark.xfail(
        strict=True, raises=AssertionError, reason=PANDA_SWING)])])
def test_the_configured_arm_tracks_its_move_live_in_lockstep(tmp_path, capsys, arm, rest):
    """
    Run the file in lockstep: the move, then 1 s at rest (settle) or the file's own run (file).

    The file's run_experiment duration gives the move 2 s of rest.
    """
    urdf, joints = {'small': (None, None), 'ur5': (UR5, None),
                    'panda': (PANDA, PANDA_ARM)}[arm]
    urdf = urdf or write_small_urdf(tmp_path)
    params = tmp_path / 'arm.yaml'
    code = configure_arm.main(['--urdf', str(urdf), '-o', str(params)]
                              + (['--joints', *joints] if joints else []))
    assert code == 0, capsys.readouterr().err
    doc = load_params(params)
    controller = node_params(doc, 'controller')
    joints = node_params(doc, '**')['joints']
    duration = round(controller['move_start'] + controller['move_duration'] + SETTLE, 3)
    if rest == 'file':
        duration = node_params(doc, 'run_experiment')['duration']
    bag = tmp_path / 'bag'
    res = subprocess.run(['bash', str(LAUNCH), '--params', str(params), '--lockstep',
                          '--duration', str(duration), '--record', str(bag)],
                         capture_output=True, text=True, timeout=200)
    assert (bag / 'metadata.yaml').is_file(), res.stderr[-3000:]
    run = read_run(bag)
    # every sample of the simulated duration is there (the lockstep run, on any machine)
    assert abs(len(run['/joint_states_true']) - duration * SAMPLE_RATE) <= 1
    largest, final, at_limit, q_des = envelope(run, joints, effort_limits(urdf, joints))
    # the demonstration move was made: from the start the file gives (as measured, within
    # 5 sigma of the sensor's noise) to its goal
    sigma = np.radians(node_params(doc, '**')['position_noise_stddev_deg'])
    np.testing.assert_allclose(q_des[0], node_params(doc, 'sim_arm')['initial_position'],
                               rtol=0, atol=5 * sigma)
    np.testing.assert_allclose(q_des[-1], controller['goal_position'], atol=1e-9)
    assert np.all(largest <= MAX_ERROR_DEG), largest.tolist()
    assert np.all(final <= FINAL_ERROR_DEG), final.tolist()
    assert at_limit == 0
    assert res.returncode == 0, res.stderr[-3000:]
