"""
A complete parameter file for any fixed-base arm (``configure_arm``), checked as the nodes do.

From a URDF (and optionally a bag of its joint states):

- the URDF is checked first (:func:`check_urdf`): a floating base, continuous, prismatic or
  mimic joints among those configured, a joint without effort or velocity limit, or a link
  moved by a joint without inertia are refused in one line naming the joint;
- the sensor: sigma and the sample period measured from the bag (:func:`measure_bag`), else
  the paper's (0.0818 degrees, 1/150 s);
- the gains: K_p, K_d and every estimator's gain by the any-arm rule of
  :mod:`manip_observer.studies.arms` at a loop bandwidth omega, the largest of
  PUMA_LOOP_BANDWIDTH x 0.9^k whose values pass every check of the nodes (:func:`check_nodes`);
- the demonstration move (:func:`demonstration`): a quintic from the middle of each joint's
  range to the middle + 0.25 x the range, the shortest duration (to 0.01 s) whose peak speed
  stays within :data:`SHARE` of the URDF velocity limit and whose feed-forward torque
  (inverse dynamics of the path: inertia, Coriolis, friction, gravity) within :data:`SHARE` of
  the effort limit; lengthened by 1.25 at a time (at most :data:`TRACK_TRIES` times) until the
  offline closed loop on the file tracks it within :data:`TRACK_DEG` degrees.
"""

from dataclasses import dataclass
import math
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple
import xml.etree.ElementTree as ET

import numpy as np

from .arms import estimator_gains, pd_gains, PUMA_LOOP_BANDWIDTH
from .. import exits
from ..config.params import load_arm, node_params, pipeline_settings
from ..config.tables import CONTROLLER, default, SHARED
from ..core.controller import ComputedTorqueController
from ..core.model import ArmModel, per_joint
from ..core.safety import (check_estimate_noise, check_pd_gains, check_within_limits,
                           SafetyError)
from ..core.trajectory import QuinticTrajectory
from ..estimators import FilteredDifferentiator
from ..offline.closed_loop import Setup, simulate
from ..offline.replay import read_events
from ..runtime.loop_margin import (check_delay_margin, check_input_timeout, LINEAR_ESTIMATORS,
                                   TIME_STEP)

#: the share of the URDF velocity and effort limits the demonstration move may use
SHARE = 0.8
#: the move: from the middle of each joint's range, this share of the range further
MOVE_SHARE = 0.25
#: the estimators whose gains the rule sets (model_kf's is a torque density: its own default)
RULE_ESTIMATORS = ('observer', 'filtered_diff', 'kalman', 'levant', 'full_order')
#: the loop bandwidths tried, rad/s: the PUMA's, then 0.9 times the previous
BANDWIDTHS = tuple(PUMA_LOOP_BANDWIDTH * 0.9 ** k for k in range(40))
#: samples of the move at which the feed-forward torque is checked
PATH_SAMPLES = 401
#: samples of each window of the bag's noise fit, and the fit's degree
NOISE_WINDOW = 21
NOISE_DEGREE = 3
#: degrees: the demonstration move is lengthened until the offline closed loop on the file
#: (observer in the loop, seed 0) tracks it this close, at most TRACK_TRIES times by 1.25
TRACK_DEG = 2.0
TRACK_TRIES = 8
TRACK_STRETCH = 1.25
#: the kinds of joints configure_arm does not configure (its units and checks are revolute)
UNSUPPORTED = ('continuous', 'prismatic')


def _fail(path, message: str):
    raise exits.BadInput(f'{path}: {message}')


@dataclass
class UrdfJoint:
    """One joint of a URDF file, as written."""

    name: str
    kind: str
    child: str
    mimic: bool
    effort: Optional[float]
    velocity: Optional[float]
    lower: Optional[float]
    upper: Optional[float]


def _float(element, key: str) -> Optional[float]:
    if element is None or element.get(key) is None:
        return None
    try:
        return float(element.get(key))
    except ValueError:
        return None


def read_urdf(path: Path) -> Tuple[List[UrdfJoint], Dict[str, Tuple[float, float]], dict]:
    """
    Return the URDF's joints, each link's (mass, trace of the inertia) and the fixed children.

    :raises exits.BadInput: on a missing or unreadable file
    """
    try:
        root = ET.parse(str(path)).getroot()
    except OSError as exc:
        _fail(path, f'cannot read the URDF ({exc.strerror})')
    except ET.ParseError as exc:
        _fail(path, f'not a readable URDF ({exc})')
    if root.tag != 'robot':
        _fail(path, f'not a URDF (root element <{root.tag}>, not <robot>)')
    joints, fixed = [], {}
    for j in root.findall('joint'):
        limit = j.find('limit')
        child = j.find('child')
        joints.append(UrdfJoint(
            name=j.get('name', ''), kind=j.get('type', ''),
            child=child.get('link', '') if child is not None else '',
            mimic=j.find('mimic') is not None, effort=_float(limit, 'effort'),
            velocity=_float(limit, 'velocity'), lower=_float(limit, 'lower'),
            upper=_float(limit, 'upper')))
        if j.get('type') == 'fixed':
            parent = j.find('parent')
            fixed.setdefault(parent.get('link', '') if parent is not None else '',
                             []).append(joints[-1].child)
    links = {}
    for link in root.findall('link'):
        inertial = link.find('inertial')
        mass = _float(inertial.find('mass'), 'value') if inertial is not None else None
        inertia = inertial.find('inertia') if inertial is not None else None
        trace = sum(_float(inertia, k) or 0.0 for k in ('ixx', 'iyy', 'izz')) \
            if inertia is not None else 0.0
        links[link.get('name', '')] = (mass or 0.0, trace)
    return joints, links, fixed


def _rigid_body(link: str, links: dict, fixed: dict) -> Tuple[float, float]:
    """Return the mass and inertia trace of ``link`` with the links fixed to it."""
    mass, trace = links.get(link, (0.0, 0.0))
    for child in fixed.get(link, []):
        m, t = _rigid_body(child, links, fixed)
        mass, trace = mass + m, trace + t
    return mass, trace


def check_urdf(path: 'str | Path', joints: Optional[Sequence[str]] = None) -> ArmModel:
    """
    Return the arm model of ``path`` for ``joints`` after the URDF checks of the module.

    :param path: the URDF file
    :param joints: the joints to configure; default every movable joint
    :raises exits.BadInput: one line naming the joint and what to change
    :raises ModelError: a URDF Pinocchio refuses
    """
    path = Path(path)
    if not path.is_file():
        _fail(path, 'URDF file not found')
    urdf, links, fixed = read_urdf(path)
    for j in urdf:
        if j.kind in ('floating', 'planar'):
            _fail(path, f'joint {j.name} is {j.kind}: a floating base; configure_arm needs a '
                  'fixed-base arm (fix the base to the world)')
    movable = [j for j in urdf if j.kind in ('revolute',) + UNSUPPORTED]
    by_name = {j.name: j for j in movable}
    usable = [j.name for j in movable if j.kind == 'revolute' and not j.mimic]

    def why(j: UrdfJoint) -> str:
        return 'a mimic joint' if j.mimic else f'{j.kind}'

    if not joints:
        for j in movable:
            if j.kind in UNSUPPORTED or j.mimic:
                _fail(path, f'joint {j.name} is {why(j)}; list the arm joints with --joints '
                      f'(its revolute joints: {" ".join(usable) or "none"})')
        chosen = [j.name for j in movable]
    else:
        chosen = [str(n) for n in joints]
        for name in chosen:
            if name not in by_name:
                _fail(path, f'no movable joint named {name} (revolute joints: '
                      f'{" ".join(usable) or "none"})')
            j = by_name[name]
            if j.kind in UNSUPPORTED or j.mimic:
                _fail(path, f'joint {name} is {why(j)}: configure_arm takes revolute joints '
                      'with limits (leave it out of --joints)')
    if not chosen:
        _fail(path, 'no movable joint')
    for name in chosen:
        j = by_name[name]
        for what, value in (('effort', j.effort), ('velocity', j.velocity)):
            if value is None or not math.isfinite(value) or value <= 0.0:
                _fail(path, f'joint {name}: {what} limit {"absent" if value is None else value}'
                      f'; the checks need a {what} limit > 0 in its <limit>')
        if j.lower is None or j.upper is None or not j.lower < j.upper:
            _fail(path, f'joint {name}: position limits lower {j.lower}, upper {j.upper}; '
                  'need lower < upper')
        mass, trace = _rigid_body(j.child, links, fixed)
        if not (mass > 0.0 and trace > 0.0):
            _fail(path, f'joint {name}: link {j.child} has a missing or zero inertia (mass '
                  f'{mass:g} kg, inertia trace {trace:g} kg m^2); give it an <inertial>')
    arm = load_arm(str(path.resolve()), chosen)
    for q in arm.configurations(16):
        eff = 1.0 / np.diag(np.linalg.inv(arm.inertia(q)))
        if not np.all(np.isfinite(eff) & (eff > 0.0)):
            k = int(np.argmin(np.where(np.isfinite(eff), eff, -np.inf)))
            _fail(path, f'joint {arm.joint_names[k]}: no inertia about its axis at q = '
                  f'{np.round(q, 3).tolist()}; give its links an <inertial>')
    return arm


def measure_bag(bag: 'str | Path', joints: Sequence[str],
                topic: str = '/joint_states') -> Tuple[float, float, int]:
    """
    Return the position noise sigma (degrees), the sample period (s) and the samples used.

    The period is the median difference of the joint-state stamps. Sigma is the residual of a
    cubic least-squares fit over windows of :data:`NOISE_WINDOW` samples (pooled over the
    windows and the joints, each window's sum of squares over its ``W - 4`` degrees of freedom):
    white noise of sigma gives sigma; the arm's own smooth motion adds far less over 21 samples.

    :raises exits.BadInput: on a bag without the topic, the joints or enough samples
    """
    args = type('Args', (), {'input': str(bag), 'joint_states_topic': topic,
                             'effort_topic': '/effort_controller/commands'})()
    events, _, _ = read_events(args)
    stamps, rows = [], []
    for e in events:
        if e[0] != 'js':
            continue
        index = {n: k for k, n in enumerate(e[2])}
        missing = [j for j in joints if j not in index or index[j] >= len(e[3])]
        if missing:
            raise exits.BadInput(f'{bag}: a {topic} message without joint {missing[0]}')
        stamps.append(e[1])
        rows.append([e[3][index[j]] for j in joints])
    t, q = np.array(stamps, dtype=float), np.array(rows, dtype=float)
    steps = np.diff(t)
    steps = steps[steps > 0.0]
    if t.size < 2 * NOISE_WINDOW or steps.size == 0:
        raise exits.BadInput(f'{bag}: {t.size} joint-state samples, fewer than '
                             f'{2 * NOISE_WINDOW} to measure the noise')
    period = float(np.median(steps))
    ssr, dof = 0.0, 0
    for start in range(0, t.size - NOISE_WINDOW + 1, NOISE_WINDOW):
        tw, qw = t[start:start + NOISE_WINDOW], q[start:start + NOISE_WINDOW]
        if not np.all(np.diff(tw) > 0.0) or tw[-1] - tw[0] > 1.5 * NOISE_WINDOW * period:
            continue   # a gap or a restart: not one smooth stretch
        x = (tw - tw.mean()) / (tw[-1] - tw[0])
        basis = np.vander(x, NOISE_DEGREE + 1)
        coef, *_ = np.linalg.lstsq(basis, qw, rcond=None)
        ssr += float(np.sum((qw - basis @ coef) ** 2))
        dof += (NOISE_WINDOW - NOISE_DEGREE - 1) * q.shape[1]
    if dof == 0:
        raise exits.BadInput(f'{bag}: no stretch of {NOISE_WINDOW} evenly spaced samples')
    return math.degrees(math.sqrt(ssr / dof)), period, int(t.size)


def snap_period(period: float, what: str) -> float:
    """
    Return ``period`` on the 1/1500 s grid the delay-margin check and the sim arm need.

    :raises exits.BadInput: when it is not within 2 % of a whole multiple of 1/1500 s
    """
    steps = max(1, int(round(period / TIME_STEP)))
    snapped = steps * TIME_STEP
    if abs(snapped - period) > 0.02 * period:
        raise exits.BadInput(f'{what}: sample period {period:.6g} s is not near a whole multiple '
                             f'of 1/1500 s, which the delay-margin check and the sim arm need')
    return snapped


def feedforward_peak(arm: ArmModel, start: np.ndarray, goal: np.ndarray,
                     duration: float) -> Tuple[np.ndarray, np.ndarray]:
    """Return the peak |q_d'| (rad/s) and |tau_ff| (N m) per joint over the quintic."""
    traj = QuinticTrajectory(start, goal, 0.0, duration)
    speed, torque = np.zeros(arm.nv), np.zeros(arm.nv)
    for t in np.linspace(0.0, duration, PATH_SAMPLES):
        q, v, a = traj.sample(min(t, duration * (1.0 - 1e-12)))
        speed = np.maximum(speed, np.abs(v))
        torque = np.maximum(torque, np.abs(arm.inverse_dynamics(q, v, a)))
    return speed, torque


def demonstration(arm: ArmModel, share: float = SHARE) -> Tuple[np.ndarray, np.ndarray, float]:
    """
    Return the move's start, goal (rad) and duration (s, a multiple of 0.01 s).

    :raises exits.BadInput: when gravity alone along the path needs more than ``share`` of an
        effort limit (no duration helps), naming the joint
    """
    low, high = arm.lower_limit, arm.upper_limit
    start = low + 0.5 * (high - low)
    goal = start + MOVE_SHARE * (high - low)
    v_cap, tau_cap = share * arm.velocity_limit, share * arm.effort_limit

    def fits(duration: float) -> bool:
        speed, torque = feedforward_peak(arm, start, goal, duration)
        return bool(np.all(speed <= v_cap) and np.all(torque <= tau_cap))

    # the quintic's peak speed is 15/8 of its mean
    duration = max(0.01, float(np.max(1.875 * np.abs(goal - start) / v_cap)))
    while duration < 3600.0:
        rounded = math.ceil(duration * 100.0 - 1e-9) / 100.0
        if fits(rounded):
            return start, goal, rounded
        duration *= 1.05
    _, torque = feedforward_peak(arm, start, goal, 3600.0)
    k = int(np.argmax(torque / arm.effort_limit))
    raise exits.BadInput(f'{arm.source}: joint {arm.joint_names[k]}: holding the move against '
                         f'gravity needs {torque[k]:.3g} N m, more than {share:g} of its effort '
                         f'limit {arm.effort_limit[k]:g} N m')


def tracking_error(path: 'str | Path', estimator: str = 'observer', seed: int = 0) -> np.ndarray:
    """
    Return each joint's largest |q - q_d| (degrees) of the offline closed loop on a file.

    The loop of ``run_experiment --params FILE`` (its ``run_experiment`` section's duration and
    plant), one seed; a diverged run is inf.
    """
    run = simulate(Setup.from_params(str(path)), estimator, seed)
    if run.diverged:
        return np.full(len(run.joint_names), np.inf)
    return np.rad2deg(np.abs(run.q_true - run.q_des)).max(axis=0)


def check_nodes(params: dict) -> ArmModel:
    """
    Run the controller's and the observer's start-up checks on a loaded parameter file.

    The checks of ``controller_node`` (stability of eq. (6) at its step rate and at
    control_rate, the fallback filtered_diff's noise through K_d, the delay margins while
    holding and of ``input_timeout``, goal_position inside the limits) and of ``observer_node``
    (its estimator's gains, their noise through K_d and their delay margin), and the sim arm's
    initial_position inside the limits.

    :param params: :func:`~manip_observer.config.params.load_params`'s result
    :returns: the arm
    :raises ModelError: (SafetyError) the first check that fails, one line
    """
    ctrl = node_params(params, 'controller')
    obs = node_params(params, 'observer')
    sim = node_params(params, 'sim_arm')

    def get(section, key, table):
        value = section.get(key)
        return default(table, key) if value is None else value

    arm = load_arm(get(ctrl, 'urdf_path', SHARED), ctrl.get('joints'), ctrl.get('rotor_inertia'),
                   get(ctrl, 'model_params', SHARED))
    names = arm.joint_names
    period = float(get(ctrl, 'sample_period', SHARED))
    sigma = math.radians(float(get(ctrl, 'position_noise_stddev_deg', SHARED)))
    control_rate = float(get(ctrl, 'control_rate', SHARED))
    max_loop_delay = float(get(ctrl, 'max_loop_delay', SHARED))
    trigger = get(ctrl, 'control_trigger', CONTROLLER)
    step_rate = control_rate if trigger == 'timer' else 1.0 / period
    controller = ComputedTorqueController(arm, per_joint(ctrl['kp'], names, 'kp'),
                                          per_joint(ctrl['kd'], names, 'kd'))
    kp, kd = controller.kp, controller.kd
    input_timeout = float(get(ctrl, 'input_timeout', CONTROLLER))
    if input_timeout <= period:
        raise SafetyError(f'input_timeout {input_timeout:g} s is not longer than one '
                          f'sample_period ({period:.4g} s)')
    fallback = FilteredDifferentiator(arm, ctrl.get('fallback_gains') or None, period=period)
    if ctrl.get('goal_position'):
        check_within_limits('goal_position', arm, per_joint(ctrl['goal_position'], names,
                                                            'goal_position'))
    for rate in sorted({step_rate, control_rate}):   # a lockstep run steps at control_rate
        check_pd_gains(arm, kp, kd, rate)
    check_estimate_noise(arm, fallback, kd, sigma, period)
    scales = [float(get(ctrl, 'hold_gain_scale', CONTROLLER))]
    if get(ctrl, 'on_stale_estimate', CONTROLLER) == 'continue':
        scales.append(1.0)
    for scale in scales:
        check_delay_margin(f'the fallback filtered_diff (gains {fallback.gains.tolist()}) at '
                           f'{scale:g} x kp, kd', arm, kp * scale, kd * scale, 'filtered_diff',
                           fallback.gains, period, control_rate, sigma, max_loop_delay)
    if max_loop_delay > 0.0:
        check_input_timeout(f'tracking on the fallback filtered_diff (gains '
                            f'{fallback.gains.tolist()})', arm, kp, kd, 'filtered_diff',
                            fallback.gains, period, control_rate, sigma, input_timeout)
    estimator = pipeline_settings(arm, obs).build(arm).estimator
    check_estimate_noise(arm, estimator, kd, sigma, period)
    if estimator.name in LINEAR_ESTIMATORS:
        check_delay_margin(f'{estimator.name} gains {estimator.gains.tolist()}', arm, kp, kd,
                           estimator.name, estimator.gains, period, control_rate, sigma,
                           float(get(obs, 'max_loop_delay', SHARED)))
    if sim.get('initial_position'):
        check_within_limits('initial_position', arm,
                            per_joint(sim['initial_position'], names, 'initial_position'))
    return arm


def rounded(values, digits: int = 4) -> List[float]:
    """Return ``values`` to ``digits`` significant digits, as floats."""
    return [float(f'{float(v):.{digits}g}') for v in np.atleast_1d(values)]


def rule_gains(arm: ArmModel, omega: float) -> dict:
    """Return kp, kd (per joint) and each rule estimator's gain (one for all) at ``omega``."""
    kp, kd = pd_gains(arm, omega)
    return {'kp': rounded(kp), 'kd': rounded(kd),
            'estimators': {n: rounded([g])[0] for n, g in
                           estimator_gains(omega, RULE_ESTIMATORS).items()}}


def sim_publish_rate(period: float) -> float:
    """Return the sim arm's sampling rate (Hz) for ``period``, on the 1500 Hz physics grid."""
    return float(round(1.0 / period, 9))


__all__ = ['check_urdf', 'measure_bag', 'snap_period', 'demonstration', 'feedforward_peak',
           'check_nodes', 'rule_gains', 'tracking_error', 'BANDWIDTHS', 'SHARE', 'MOVE_SHARE',
           'TRACK_DEG', 'TRACK_TRIES', 'TRACK_STRETCH']
