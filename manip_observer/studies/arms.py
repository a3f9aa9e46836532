"""
The estimator comparison on any serial arm: gains, start, goal and move from one stated rule.

On an arm other than the shipped PUMA (``run_experiment --urdf PATH [--joints J...]``) the
paper's per-joint values do not apply. Everything is set from the URDF and one loop bandwidth
omega (rad/s) with damping ratio zeta:

- M_j = the smallest effective inertia of joint j over the joint range, 1 / (H^-1(q))_jj (the
  inertia the joint feels with the other joints free), over :meth:`ArmModel.configurations`;
  K_p,j = M_j omega^2 (N m/rad) and K_d,j = 2 zeta M_j omega (N m s/rad): each joint, taken
  alone at its lightest, is a critically damped second-order loop at omega (heavier
  configurations are slower). Not H_jj: on a coupled arm the diagonal of H is far above the
  effective inertia (UR5 elbow: H_jj up to 0.86, M_j 0.15 kg m^2), and K_d from H_jj makes
  H^-1 K_d reach 300 1/s on the UR5 and 2600 1/s on the Panda, beyond what an estimator sampled
  at 150 Hz can follow (the Kalman and Levant loops diverge); with M_j the largest eigenvalue
  of H^-1 K_d over the range is 45 and 35 1/s (the paper's PUMA gains: 44 1/s).
- omega defaults to :data:`PUMA_LOOP_BANDWIDTH`, the paper's PUMA loop by the same measure,
  and each estimator's gain is its best one on the PUMA (the package's sweep,
  :func:`manip_observer.studies.sweeps.documented_best`) times (omega / PUMA_LOOP_BANDWIDTH)^p, p
      the exponent by which the gain sets its bandwidth (1 for K, a and w; 6 for the Kalman
      filter's S; 3 for Levant's L): every estimator keeps the ratio of its bandwidth to the loop's
      that was best on the PUMA.
- The start is the middle of each joint's range (0 where the range passes +-pi), the goal
  :data:`MOVE` rad further (clipped :data:`LIMIT_MARGIN` inside the limits), the move the
  shortest quintic within half the URDF velocity limit and a quarter of the effort limit over
  H_jj (:func:`manip_observer.core.trajectory.time_scaled`), at least :data:`MIN_MOVE` s.

The package's own checks (:func:`manip_observer.offline.closed_loop.check_setup`) then accept or
refuse the result, as the nodes would.
"""

from dataclasses import replace
import math
from typing import Dict, Optional, Sequence, Tuple

import numpy as np

from .sweeps import documented_best, set_gain
from ..core.model import ArmModel, per_joint
from ..core.safety import acceleration_limit
from ..core.trajectory import time_scaled
from ..estimators import make_estimator
from ..offline.closed_loop import check_setup, controller_for
from ..offline.pool import TaskStore
from ..offline.runs import cached_arm, run_seeds


#: rad/s, the paper's PUMA loop by the rule's measure: the geometric mean over its two joints
#: of sqrt(K_p,j / M_j) with K_p = (100, 500) N m/rad and M_j = (6.045, 1.099) kg m^2 (the
#: shipped URDF's, rotor inertia included): 9.31 rad/s
PUMA_LOOP_BANDWIDTH = math.sqrt(math.sqrt(100.0 / 6.045) * math.sqrt(500.0 / 1.099))


#: the closed loop's damping ratio (the PUMA's K_d is the critically damped value at q = 0)
ZETA = 1.0


#: bandwidth ~ gain^(1/p): the exponent p per estimator
GAIN_EXPONENT = {'observer': 1.0, 'filtered_diff': 1.0, 'full_order': 1.0, 'kalman': 6.0,
                 'levant': 3.0}


#: rad, the move of each joint
MOVE = 0.5


#: rad, how far inside the URDF limits the start and goal stay
LIMIT_MARGIN = 0.1


#: s, the shortest move
MIN_MOVE = 1.0


#: the shares of the velocity limit and of the effort limit (over H_jj) the move may use
VELOCITY_SHARE = 0.5
EFFORT_SHARE = 0.25


def effective_inertia(arm: ArmModel) -> np.ndarray:
    """Return each joint's smallest effective inertia 1 / (H^-1)_jj over the range (kg m^2)."""
    return np.min([1.0 / np.diag(np.linalg.inv(arm.inertia(q)))
                   for q in arm.configurations()], axis=0)


def pd_gains(arm: ArmModel, omega: float, zeta: float = ZETA) -> Tuple[np.ndarray, np.ndarray]:
    """
    Return K_p = M_j omega^2 (N m/rad) and K_d = 2 zeta M_j omega (N m s/rad) per joint.

    :param arm: the model
    :param omega: rad/s, > 0
    :param zeta: damping ratio, > 0
    """
    m = effective_inertia(arm)
    return m * omega ** 2, 2.0 * zeta * m * omega


def estimator_gains(omega: float, estimators: Sequence[str],
                    best: Optional[Dict[str, float]] = None) -> Dict[str, float]:
    """
    Return each estimator's gain at loop bandwidth ``omega`` (one value for all joints).

    An estimator without a bandwidth exponent or a best PUMA gain (``model_kf``, whose gain is
    a disturbance torque's spectral density, not a bandwidth) is left out: it keeps the
    parameter file's setting.

    :param omega: rad/s
    :param estimators: the estimators
    :param best: the gains at :data:`PUMA_LOOP_BANDWIDTH` (default the sweep's best)
    """
    best = best or documented_best()
    ratio = omega / PUMA_LOOP_BANDWIDTH
    return {n: float(best[n] * ratio ** GAIN_EXPONENT[n]) for n in estimators
            if n in GAIN_EXPONENT and n in best}


def start_and_goal(arm: ArmModel, move: float = MOVE) -> Tuple[np.ndarray, np.ndarray]:
    """Return the start (middle of the range) and the goal (``move`` rad on), rad per joint."""
    low = arm.lower_limit + LIMIT_MARGIN
    high = arm.upper_limit - LIMIT_MARGIN
    finite = np.isfinite(low) & np.isfinite(high)
    mid = np.where(finite, 0.5 * (low + high), 0.0)
    mid = np.where(finite & ((high - low) >= 2.0 * np.pi), 0.0, mid)
    goal = np.clip(mid + move, low, high)
    return mid, goal


def move_duration(arm: ArmModel, start: np.ndarray, goal: np.ndarray) -> float:
    """Return the quintic's duration (s) within the velocity and effort shares of the limits."""
    v_lim = np.where(np.isfinite(arm.velocity_limit) & (arm.velocity_limit > 0),
                     arm.velocity_limit, 1.0)
    traj = time_scaled(start, goal, 0.0, VELOCITY_SHARE * v_lim,
                       acceleration_limit(arm, start, share=EFFORT_SHARE),
                       min_duration=MIN_MOVE)
    return float(traj.duration)


def arm_setups(setup, arm: ArmModel, estimators: Sequence[str],
               omega: float = PUMA_LOOP_BANDWIDTH) -> Tuple[Dict[str, object], dict]:
    """
    Return a Setup per estimator for ``arm`` by the module's rule, and the rule's values.

    :param setup: the experiment (its URDF, joints, rates, noise and duration are kept)
    :param arm: the model of ``setup``'s URDF and joints
    :param estimators: the estimators
    :param omega: rad/s, the loop bandwidth
    :returns: ``({estimator: Setup}, {'omega', 'zeta', 'effective_inertia', 'kp', 'kd',
        'estimator_gains', 'initial_position', 'goal_position', 'move_duration'})``
    """
    base, rule = arm_base_setup(setup, arm, estimators, omega)
    gains = rule['estimator_gains']
    setups = {n: set_gain(base, n, gains[n]) if n in gains else base for n in estimators}
    return setups, rule


def arm_base_setup(setup, arm: ArmModel, estimators: Sequence[str],
                   omega: float = PUMA_LOOP_BANDWIDTH) -> Tuple[object, dict]:
    """
    Return ``setup`` with the rule's K_p, K_d, task and move duration, and the rule's values.

    The estimators' gains are not set in it; the rule's values (see :func:`arm_setups`) hold
    them for ``estimators``.
    """
    kp, kd = pd_gains(arm, omega)
    start, goal = start_and_goal(arm)
    duration = move_duration(arm, start, goal)
    gains = estimator_gains(omega, estimators)
    base = replace(setup, kp=kp.tolist(), kd=kd.tolist(), initial_position=start.tolist(),
                   initial_velocity=[0.0] * arm.nv, goal_position=goal.tolist(),
                   move_duration=duration)
    rule = {'omega': float(omega), 'zeta': ZETA,
            'effective_inertia': effective_inertia(arm).tolist(), 'kp': kp.tolist(),
            'kd': kd.tolist(), 'estimator_gains': gains, 'initial_position': start.tolist(),
            'goal_position': goal.tolist(), 'move_duration': duration}
    return base, rule


def compare(setup, estimators: Sequence[str], seed: int = 0, seeds: int = 5,
            omega: float = PUMA_LOOP_BANDWIDTH, jobs: int = 1, quiet: bool = False,
            cluster=None, store: Optional[TaskStore] = None) -> dict:
    """
    Run the estimator comparison on ``setup``'s arm with the rule's gains.

    :param setup: the experiment; its ``urdf_path`` and ``joints`` name the arm
    :param estimators: the estimators
    :param seed: the first seed
    :param seeds: how many seeds
    :param omega: rad/s, the loop bandwidth
    :param jobs: processes
    :param quiet: no progress output
    :param cluster: None, or a :class:`~manip_observer.offline.pool.Cluster` to run on
    :param store: the study's finished runs (:func:`~manip_observer.offline.runs.run_many`)
    :returns: the form of :func:`manip_observer.offline.runs.run_experiment` (its summary table
        applies), with ``rule`` beside it
    :raises ModelError: when the package's checks refuse the rule's settings (SafetyError)
    """
    arm = cached_arm(setup)
    setups, rule = arm_setups(setup, arm, estimators, omega)
    for name, s in setups.items():   # refuse before running, as the nodes would
        est = make_estimator(name, arm, s.gains_for(name), period=s.sample_period,
                             **s.options_for(name))
        check_setup(s, arm, est, controller_for(s, arm),
                    per_joint(s.goal_position, arm.joint_names, 'goal_position'))
    result = run_seeds(setups, arm.joint_names, seed, seeds, jobs, quiet, cluster, store)
    result['rule'] = rule
    return result


def rule_markdown(result: dict) -> str:
    """Return the rule's values of a :func:`compare` result as Markdown lines."""
    r = result['rule']

    def vec(x):
        return ', '.join(f'{v:.3g}' for v in x)
    gains = ', '.join(f'{n} {g:.3g}' for n, g in r['estimator_gains'].items())
    return '\n'.join([
        f'Rule: omega = {r["omega"]:.3g} rad/s, zeta = {r["zeta"]:g}; smallest effective inertia '
        f'M_j (kg m^2) {vec(r["effective_inertia"])}; K_p = M_j omega^2: {vec(r["kp"])} N m/rad; '
        f'K_d = 2 zeta M_j omega: {vec(r["kd"])} N m s/rad; estimator gains: {gains}; '
        f'start {vec(r["initial_position"])} rad, goal {vec(r["goal_position"])} rad, move '
        f'{r["move_duration"]:.3g} s.', ''])
