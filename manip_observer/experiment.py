"""
The paper's closed-loop comparison (section V), offline, without ROS.

The plant (RK4 at ``physics_rate``), the potentiometer (``publish_rate``), the estimator (one
:class:`~manip_observer.pipeline.EstimationPipeline`, exactly as observer_node runs it) and the
eq. (6) controller (``control_rate``, estimate held between samples) share one time base:
physics steps. With ``max_physics_step`` > 0 the plant takes one RK4 step from each event (a
sample, a command) to the next, up to that long, instead of one per physics period: the effort
is held over it either way. Both estimators see the same noise sequence for a given seed.

``run_experiment --out DIR [--seed N] [--seeds M] [--params YAML]`` writes ``DIR/metrics.json``,
``DIR/summary.md`` and the figures ``fig2_torques.png``, ``fig3_filtered_diff_joint1.png``,
``fig4_observer_joint1.png``.
"""

from dataclasses import dataclass, field
import json
import math
from pathlib import Path
import sys
import time
from typing import Dict, List, Optional, Sequence

import numpy as np

from . import cli
from .blas import one_blas_thread
from .config import (ConfigError, estimator_options, gains_key, load_arm, load_params,
                     node_params, per_joint_or_default, PUMA_GAINS, PUMA_KD, PUMA_KP)
from .controller import (ComputedTorqueController, eq6_inputs, hold_lead,
                         max_extrapolation, NonFiniteEffort)
from .hydro import HydroParams, SEA_WATER_DENSITY
from .model import ArmModel, ModelError, per_joint
from .pipeline import EstimationPipeline
from .plant import Plant
from .safety import check_estimate_noise, check_pd_gains, check_within_limits
from .sensor import Potentiometer
from .trajectory import (excitation, excitation_coefficients, ExcitationError,
                         ExcitationSettings, QuinticTrajectory, TRAJECTORIES)
from .validation import all_true, any_true

ESTIMATOR_NAMES = ('observer', 'filtered_diff')
METRIC_KEYS = ('pos_err_rms_deg', 'vel_err_rms', 'est_err_rms', 'dtau_rms')
#: a run whose joint speed passes this (rad/s) has gone unstable and is stopped
DIVERGED_SPEED = 50.0


@dataclass
class Setup:
    """Everything a closed-loop run needs; defaults are the paper's section V."""

    urdf_path: str = ''
    joints: Optional[List[str]] = None
    rotor_inertia: Optional[List[float]] = None
    model_params: str = ''              # MODEL.yaml of the estimators' and controller's model
    duration: float = 11.0              # s
    physics_rate: float = 1500.0        # Hz
    # s: the plant's RK4 step between two events (sample, command) spans up to this many
    # physics periods; 0: one RK4 step per physics period (the live sim arm's)
    max_physics_step: float = 0.0
    publish_rate: float = 150.0         # Hz, the potentiometer sampling
    control_rate: float = 250.0         # Hz
    # eq. (6) at the middle of the command's hold: q and the velocity it is fed extrapolated
    # to then, q_d at then (controller_node's hold_compensation); False: the paper's eq. (6)
    hold_compensation: bool = False
    # eq. (6) minus the estimator's model error torque d^ (model_kf's disturbance state), as
    # controller_node's disturbance_feedforward; an estimator without one: eq. (6) alone
    disturbance_feedforward: bool = False
    noise_stddev_deg: float = 0.0818    # degrees, the simulated sensor's sigma
    position_noise_stddev_deg: float = 0.0818  # degrees, the sigma the estimators assume
    sample_period: float = 1.0 / 150.0  # s, the Delta the gains are checked at
    allow_unsafe_gains: bool = False    # run gains the stability check refuses (studies)
    quantization_bits: int = 0
    initial_position: List[float] = field(default_factory=lambda: [0.0, 0.0])   # rad
    initial_velocity: List[float] = field(default_factory=lambda: [0.0, 0.0])   # rad/s
    gains: Optional[List[float]] = None  # 1/s, K of the observer and a of the filter
    kalman_gains: Optional[List[float]] = None      # rad^2/s^5, jerk spectral density S
    kalman_steady_state: bool = False
    levant_gains: Optional[List[float]] = None      # rad/s^3, Lipschitz constant L
    full_order_gains: Optional[List[float]] = None  # 1/s, bandwidth w
    model_kf_gains: Optional[List[float]] = None    # N^2 m^2/s, disturbance density S
    model_kf_correlation_time: float = 1.0          # s, T of model_kf's disturbance
    model_kf_dynamics: bool = True
    noise_model: str = 'gaussian'       # gaussian | student_t | spikes | coloured
    student_t_dof: float = 3.0
    spike_probability: float = 1.0e-3  # per sample and joint
    spike_amplitude_sigma: float = 20.0
    coloured_cutoff_hz: float = 5.0     # Hz
    plant_mass_scale: float = 1.0       # the simulated forearm's mass and inertia (model error)
    true_velocity: bool = False         # the controller gets the plant's velocity (reference)
    # the water around the simulated arm (hydro.HydroParams; per link, all off when unset)
    water_density: float = SEA_WATER_DENSITY   # kg/m^3
    buoyancy_volume: Optional[List[float]] = None   # m^3 per link
    buoyancy_center: Optional[List[float]] = None   # m, x y z per link in its joint frame
    added_mass: Optional[List[float]] = None        # kg per link
    drag_linear: Optional[List[float]] = None       # N s/m per link
    drag_quadratic: Optional[List[float]] = None    # N s^2/m^2 per link
    drag_point: Optional[List[float]] = None        # m, x y z per link in its joint frame
    max_gap: float = 0.05               # s
    kp: List[float] = field(default_factory=lambda: [100.0, 500.0])  # N m/rad
    kd: List[float] = field(default_factory=lambda: [55.0, 48.0])    # N m s/rad
    goal_position: List[float] = field(default_factory=lambda: [1.0, 1.5])  # rad
    move_start: float = 1.0             # s after the first estimate
    move_duration: float = 3.0          # s
    trajectory: str = 'quintic'         # quintic | excitation (controller_node's keys)
    excitation_base_frequency: float = 0.2   # Hz
    excitation_harmonics: int = 5
    excitation_amplitude: List[float] = field(default_factory=lambda: [0.5])  # rad
    excitation_seed: int = 0
    excitation_blend: float = 2.0       # s
    excitation_limit_share: float = 0.8
    excitation_coefficients: Optional[List[float]] = None  # rad; None: from the seed
    seeds: int = 10

    @classmethod
    def from_params(cls, path: Optional[str] = None) -> 'Setup':
        """
        Read the setup from a ROS 2 parameter file (the package's YAML by default).

        :param path: the YAML file
        :raises ConfigError: on an unreadable file or a value of the wrong type
        """
        params = load_params(path)
        merged: Dict[str, object] = {}
        for node in ('sim_arm', 'observer', 'controller', 'run_experiment'):
            merged.update(node_params(params, node))
        known = cls.__dataclass_fields__
        kwargs = {}
        for key, value in merged.items():
            if key in known:
                kwargs[key] = value
        if 'noise_stddev_deg' not in merged and 'position_noise_stddev_deg' in merged:
            kwargs['noise_stddev_deg'] = merged['position_noise_stddev_deg']  # it follows
        setup = cls(**kwargs)
        for key in ('hold_compensation', 'disturbance_feedforward'):
            if not isinstance(getattr(setup, key), bool):
                raise ConfigError(f'{path or "parameters"}: {key} must be true or false, got '
                                  f'{getattr(setup, key)!r}')
        try:
            setup.noise_stddev_deg = float(setup.noise_stddev_deg)
            setup.position_noise_stddev_deg = float(setup.position_noise_stddev_deg)
            setup.sample_period = float(setup.sample_period)
            setup.plant_mass_scale = float(setup.plant_mass_scale)
            setup.duration = float(setup.duration)
            setup.max_physics_step = float(setup.max_physics_step)
            setup.seeds = int(setup.seeds)
            setup.quantization_bits = int(setup.quantization_bits)
        except (TypeError, ValueError):
            raise ConfigError(f'{path or "parameters"}: duration, max_physics_step, seeds, '
                              'quantization_bits, noise_stddev_deg, position_noise_stddev_deg '
                              'and sample_period must be numbers') from None
        return setup

    def desired_trajectory(self, arm: ArmModel, q_start: np.ndarray, t0: float,
                           goal: np.ndarray):
        """
        Return the desired trajectory from rest at ``q_start`` (rad), starting at ``t0`` (s).

        :param arm: the controller's model (the excitation's limits and inverse dynamics)
        :param q_start: rad per joint
        :param t0: s
        :param goal: rad per joint, the quintic move's goal
        :raises ConfigError: on an unknown trajectory or an excitation that cannot fit
        """
        if self.trajectory == 'quintic':
            return QuinticTrajectory(q_start, goal, t0, self.move_duration)
        if self.trajectory != 'excitation':
            raise ConfigError(f'trajectory: {self.trajectory!r} is not one of '
                              f'{", ".join(TRAJECTORIES)}')
        try:
            settings = ExcitationSettings(
                base_frequency=float(self.excitation_base_frequency),
                harmonics=int(self.excitation_harmonics),
                amplitude=[float(a) for a in self.excitation_amplitude],
                seed=int(self.excitation_seed), blend=float(self.excitation_blend),
                limit_share=float(self.excitation_limit_share),
                coefficients=excitation_coefficients(self.excitation_coefficients, arm.nv,
                                                     int(self.excitation_harmonics)))
            return excitation(arm, q_start, t0, settings)
        except ExcitationError as exc:
            raise ConfigError(str(exc)) from None

    def hydro(self) -> HydroParams:
        """Return the water around the simulated arm (no term acting when none is set)."""
        keys = HydroParams.__dataclass_fields__
        return HydroParams.from_mapping({k: getattr(self, k) for k in keys})

    def gains_for(self, estimator: str) -> Optional[List[float]]:
        """Return the configured gains of ``estimator`` (None: the estimator's default)."""
        key = gains_key(estimator)
        values = getattr(self, key, None)
        return [float(v) for v in values] if values else None

    def options_for(self, estimator: str) -> dict:
        """Return the estimator's own settings (the Kalman filter's sigma and gain mode)."""
        return estimator_options(estimator, {
            'position_noise_stddev_deg': self.position_noise_stddev_deg,
            'kalman_steady_state': bool(self.kalman_steady_state),
            'model_kf_correlation_time': self.model_kf_correlation_time,
            'model_kf_dynamics': bool(self.model_kf_dynamics)})

    def sensor(self, n: int, seed: int, low, high) -> Potentiometer:
        """Return the simulated potentiometer of ``n`` joints (range [low, high], rad)."""
        try:
            return Potentiometer(n, self.noise_stddev_deg, seed, self.quantization_bits, low, high,
                                 noise_model=self.noise_model, sample_rate=self.publish_rate,
                                 student_t_dof=self.student_t_dof,
                                 spike_probability=self.spike_probability,
                                 spike_amplitude_sigma=self.spike_amplitude_sigma,
                                 coloured_cutoff_hz=self.coloured_cutoff_hz)
        except ValueError as exc:
            raise ConfigError(str(exc)) from None

    def steps_per_advance(self) -> int:
        """
        Return the most physics periods one RK4 step of the plant may span (>= 1).

        :raises ConfigError: on a negative or non-finite ``max_physics_step``
        """
        if not 0.0 <= self.max_physics_step < math.inf:
            raise ConfigError(f'max_physics_step: must be >= 0 s, got {self.max_physics_step}')
        return max(1, int(math.floor(self.max_physics_step * self.physics_rate + 1e-9)))

    def steps_per(self, rate: float, name: str) -> int:
        """Return the physics steps per period of ``rate``; it must divide physics_rate."""
        ratio = self.physics_rate / rate
        if rate <= 0 or abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
            raise ConfigError(f'{name}: {rate} Hz does not divide physics_rate '
                              f'{self.physics_rate} Hz')
        return int(round(ratio))


@dataclass
class Run:
    """The recorded signals of one closed-loop run."""

    estimator: str
    seed: int
    joint_names: List[str]
    t_sample: np.ndarray     # s, sensor sample times
    q_meas: np.ndarray       # rad, measured positions at the samples
    q_true_s: np.ndarray     # rad, true positions at the samples
    v_true_s: np.ndarray     # rad/s, true velocities at the samples
    v_est: np.ndarray        # rad/s, estimates at the samples
    t_ctrl: np.ndarray       # s, control times
    q_true: np.ndarray       # rad, true positions at the control times
    v_true: np.ndarray       # rad/s
    q_des: np.ndarray        # rad
    v_des: np.ndarray        # rad/s
    tau: np.ndarray          # N m, the command sent
    diverged: bool = False
    saturated: float = 0.0   # fraction of commands at an effort limit
    gains: List[float] = field(default_factory=list)     # the estimator's gains used
    spikes: List[int] = field(default_factory=list)      # spikes drawn, per joint
    spikes_reached: List[int] = field(default_factory=list)  # of those, accepted by validation
    rejected: Dict[str, int] = field(default_factory=dict)   # pipeline rejections by reason
    events: Dict[str, int] = field(default_factory=dict)     # what the pipeline's guards did

    def metrics(self) -> dict:
        """Return the per-joint figures of this run (lists, in joint order)."""
        def rms(x):
            with np.errstate(over='ignore', invalid='ignore'):   # a diverged run is inf
                return np.sqrt(np.mean(np.square(x), axis=0)).tolist()
        dtau = np.diff(self.tau, axis=0) if len(self.tau) > 1 else np.zeros((1, len(self.tau[0])))
        return {
            'pos_err_rms_deg': rms(np.rad2deg(self.q_true - self.q_des)),
            'vel_err_rms': rms(self.v_true - self.v_des),
            'est_err_rms': rms(self.v_est - self.v_true_s),
            'dtau_rms': rms(dtau),
            'pos_err_max_deg': np.max(np.abs(np.rad2deg(self.q_true - self.q_des)),
                                      axis=0).tolist(),
            'tau_rms': rms(self.tau),
            'saturated_fraction': float(self.saturated),
            'diverged': bool(self.diverged),
            'gains': list(self.gains),
            'spikes': list(self.spikes),
            'spikes_reaching_estimator': list(self.spikes_reached),
            'rejected': dict(self.rejected),
            'events': dict(self.events),
        }


def scaled_last_link(arm: ArmModel, mass_scale: float) -> ArmModel:
    """
    Return a copy of ``arm`` whose last link (the PUMA's forearm) is ``mass_scale`` times heavier.

    Mass and rotational inertia are scaled, the centre of mass kept: a payload the estimator's
    and controller's model do not know about. Friction and rotor inertia are unchanged.

    :param arm: the nominal model
    :param mass_scale: > 0
    :raises ConfigError: on a non-positive scale
    """
    from .mismatch import scale_links
    if not mass_scale > 0.0:
        raise ConfigError(f'plant_mass_scale: must be > 0, got {mass_scale}')
    return scale_links(arm, mass_scale, last_only=True)


def controller_for(setup: 'Setup', arm: ArmModel) -> ComputedTorqueController:
    """Return eq. (6) with the run's K_p and K_d (the PUMA's on the shipped URDF)."""
    n = arm.nv
    kp = per_joint_or_default(setup.kp, n, PUMA_KP) or [100.0]
    kd = per_joint_or_default(setup.kd, n, PUMA_KD) or [20.0]
    return ComputedTorqueController(arm, kp, kd)


def check_setup(setup: 'Setup', arm: ArmModel, estimator, ctrl: ComputedTorqueController,
                goal: np.ndarray) -> None:
    """
    Apply the nodes' safety checks to a run's settings.

    :param setup: the run (control rate, sensor sigma and sample period)
    :param arm: the model
    :param estimator: the run's estimator (its gains and noise gain)
    :param ctrl: the run's eq. (6)
    :param goal: rad, the move's goal
    :raises manip_observer.safety.SafetyError: sampled-loop instability, noise torque above half
        the effort limit, or a goal outside the URDF limits
    """
    check_pd_gains(arm, ctrl.kp, ctrl.kd, setup.control_rate)
    check_estimate_noise(arm, estimator, ctrl.kd, math.radians(setup.position_noise_stddev_deg),
                         setup.sample_period)
    check_within_limits('goal_position', arm, goal)


def simulate(setup: Setup, estimator: str, seed: int, arm: Optional[ArmModel] = None,
             plant_arm: Optional[ArmModel] = None, plant_hydro: Optional[HydroParams] = None,
             plant_torque=None) -> Run:
    """
    Run the closed loop once, with one BLAS thread (see :mod:`manip_observer.blas`).

    The arguments are those of :func:`_simulate`.
    """
    with one_blas_thread():  # the set-up's checks and filters solve small matrices
        return _simulate(setup, estimator, seed, arm, plant_arm, plant_hydro, plant_torque)


def _simulate(setup: Setup, estimator: str, seed: int, arm: Optional[ArmModel] = None,
              plant_arm: Optional[ArmModel] = None, plant_hydro: Optional[HydroParams] = None,
              plant_torque=None) -> Run:
    """
    Run the closed loop once.

    :param setup: the experiment's parameters
    :param estimator: ``observer`` or ``filtered_diff``
    :param seed: the noise seed (same seed, same noise sequence for every estimator)
    :param arm: the model the estimator and controller use (default from ``setup``)
    :param plant_arm: the model the plant integrates (default ``arm``: an exact model), in
        the water of ``setup``'s hydrodynamic keys when any is set
    :param plant_hydro: the plant's water instead of ``setup``'s (a mismatch case's)
    :param plant_torque: ``f(q, v) -> N m`` the plant adds to the effort (e.g. unmodelled
        Coulomb friction, :mod:`manip_observer.mismatch`); None: none
    """
    if arm is None:
        arm = load_arm(setup.urdf_path, setup.joints, setup.rotor_inertia, setup.model_params)
    if plant_arm is None:
        # the simulated truth is the URDF's arm; an identified model is the estimators' only
        truth = arm if not setup.model_params else \
            load_arm(setup.urdf_path, arm.joint_names, setup.rotor_inertia)
        plant_arm = truth if setup.plant_mass_scale == 1.0 else \
            scaled_last_link(truth, setup.plant_mass_scale)
    n = arm.nv
    names = arm.joint_names
    every_sample = setup.steps_per(setup.publish_rate, 'publish_rate')
    every_control = setup.steps_per(setup.control_rate, 'control_rate')
    n_steps = int(round(setup.duration * setup.physics_rate))
    most = setup.steps_per_advance()
    # the physics steps where something happens: a sample, a command, the end
    events = sorted(set(range(0, n_steps + 1, every_sample))
                    | set(range(0, n_steps + 1, every_control)) | {n_steps})

    q0 = per_joint(setup.initial_position, names, 'initial_position')
    v0 = per_joint(setup.initial_velocity, names, 'initial_velocity')
    plant = Plant(plant_arm, q0, v0, setup.physics_rate,
                  hydro=setup.hydro() if plant_hydro is None else plant_hydro,
                  extra_torque=plant_torque)
    sensor = setup.sensor(n, seed, plant_arm.lower_limit, plant_arm.upper_limit)
    gains = setup.gains_for(estimator)
    if gains_key(estimator) == 'gains':
        gains = per_joint_or_default(gains, n, PUMA_GAINS)
    pipe = EstimationPipeline(arm, estimator, gains, setup.max_gap,
                              unsafe=setup.allow_unsafe_gains, period=setup.sample_period,
                              options=setup.options_for(estimator))
    spikes_reached = np.zeros(n, dtype=int)
    ctrl = controller_for(setup, arm)
    goal = per_joint(setup.goal_position, names, 'goal_position')
    if not setup.allow_unsafe_gains:
        # the nodes' checks: a study that runs unsafe settings says so (--allow-unsafe-gains)
        check_setup(setup, arm, pipe.estimator, ctrl, goal)

    rec_s: Dict[str, list] = {k: [] for k in ('t', 'qm', 'q', 'v', 've')}
    rec_c: Dict[str, list] = {k: [] for k in ('t', 'q', 'v', 'qd', 'vd', 'tau')}
    tau_applied = plant.holding_torque()   # the arm is held until the first command
    q_meas = v_hat = v_ctrl = d_hat = None
    t_meas = 0.0
    lead = hold_lead(setup.control_rate, setup.hold_compensation)   # s
    max_span = max_extrapolation(lead, setup.sample_period)          # s
    traj = None
    diverged = False
    saturated = 0
    saturation = arm.effort_limit - 1e-12  # N m, a command at its limit
    for i, k in enumerate(events):
        t = k / setup.physics_rate
        if k % every_sample == 0:
            qm = sensor.measure(plant.q)
            est = pipe.add_joint_state(t, names, qm)
            if est is not None:
                spikes_reached += sensor.last_spikes   # a spike the validation let through
                q_meas, v_hat, t_meas = est.q, est.v, t
                d_hat = est.d if setup.disturbance_feedforward else None
                # true_velocity, a reference: the controller gets what a perfect estimator
                # would give it (the estimate is still recorded and scored)
                v_ctrl = plant.v.copy() if setup.true_velocity else v_hat
                if traj is None:
                    traj = setup.desired_trajectory(arm, q_meas, t + setup.move_start, goal)
            rec_s['t'].append(t)
            rec_s['qm'].append(qm)
            rec_s['q'].append(plant.q.copy())
            rec_s['v'].append(plant.v.copy())
            rec_s['ve'].append(v_hat.copy() if v_hat is not None else np.full(n, np.nan))
        if k % every_control == 0 and traj is not None:
            # with hold compensation: at the middle of the command's hold
            _, qd, vd, ad, q_ctrl, v_use = eq6_inputs(traj.sample, t, lead, q_meas, v_ctrl,
                                                      t_meas, max_span)
            try:
                tau, _ = ctrl.compute(q_ctrl, v_use, qd, vd, ad, d_hat)
            except NonFiniteEffort:
                diverged = True
                break
            if lead:
                qd, vd, _ = traj.sample(t)   # the tracking error is taken at the command's time
            saturated += any_true(np.abs(tau) >= saturation)
            pipe.add_effort(t, tau)
            tau_applied = tau
            for key, val in (('t', t), ('q', plant.q.copy()), ('v', plant.v.copy()),
                             ('qd', qd), ('vd', vd), ('tau', tau)):
                rec_c[key].append(val)
        # the effort is held until the next event: up to ``most`` physics periods per RK4 step
        k_next = events[i + 1] if k < n_steps else k
        while k < k_next:
            m = min(most, k_next - k)
            plant.advance(tau_applied, m)
            k += m
            if not all_true(np.abs(plant.v) < DIVERGED_SPEED):   # NaN fails too
                diverged = True
                break
        if diverged:
            break
    return Run(estimator, seed, names,
               np.array(rec_s['t']), np.array(rec_s['qm']), np.array(rec_s['q']),
               np.array(rec_s['v']), np.array(rec_s['ve']),
               np.array(rec_c['t']), np.array(rec_c['q']), np.array(rec_c['v']),
               np.array(rec_c['qd']), np.array(rec_c['vd']), np.array(rec_c['tau']),
               diverged=diverged, saturated=saturated / max(len(rec_c['t']), 1),
               gains=pipe.estimator.gains.tolist(), spikes=sensor.spikes.tolist(),
               spikes_reached=spikes_reached.tolist(), rejected=dict(pipe.rejected),
               events=dict(getattr(pipe, 'events', {})))


def _aggregate(per_seed: List[dict]) -> dict:
    out: Dict[str, object] = {}
    for key in METRIC_KEYS + ('pos_err_max_deg', 'tau_rms'):
        arr = np.array([m[key] for m in per_seed], dtype=float)
        out[key] = arr.mean(axis=0).tolist()
        spread = arr.std(axis=0, ddof=1) if len(arr) > 1 else np.zeros(arr.shape[1])
        out[key + '_std'] = spread.tolist()
        out[key + '_min'] = arr.min(axis=0).tolist()
        out[key + '_max'] = arr.max(axis=0).tolist()
    out['diverged_runs'] = int(sum(m['diverged'] for m in per_seed))
    out['saturated_fraction'] = float(np.mean([m['saturated_fraction'] for m in per_seed]))
    out['per_seed'] = per_seed
    return out


class _Progress:
    """A progress bar on a terminal, one line per phase otherwise."""

    def __init__(self, total: int, quiet: bool = False):
        self.total = total
        self.done = 0
        self.quiet = quiet
        self.bar = None
        if not quiet and sys.stderr.isatty():
            try:
                from tqdm import tqdm
                self.bar = tqdm(total=total, unit='run', file=sys.stderr)
            except ImportError:
                self.bar = None

    def step(self, label: str) -> None:
        self.done += 1
        if self.bar is not None:
            self.bar.set_postfix_str(label)
            self.bar.update(1)
        elif not self.quiet:
            sys.stderr.write(f'run_experiment: [{self.done}/{self.total}] {label}\n')

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def run_experiment(setup: Setup, seed: int = 0, seeds: Optional[int] = None,
                   quiet: bool = False, estimators: Sequence[str] = ESTIMATOR_NAMES,
                   jobs: int = 1) -> dict:
    """
    Run the estimators over seeds ``seed .. seed + seeds - 1`` and return the metrics.

    :param setup: the experiment's parameters
    :param seed: the first noise seed
    :param seeds: how many seeds (default ``setup.seeds``)
    :param quiet: no progress output
    :param estimators: which estimators (default the paper's two)
    :param jobs: parallel processes
    :returns: ``{estimator: aggregated metrics, 'claims': ..., 'setup': ...}`` and the runs of the
        first seed under ``'_runs'`` (not serialised); ``claims`` needs both paper estimators
    """
    seeds = setup.seeds if seeds is None else seeds
    if seeds < 1:
        raise ConfigError(f'seeds: must be >= 1, got {seeds}')
    arm = load_arm(setup.urdf_path, setup.joints, setup.rotor_inertia, setup.model_params)
    return run_seeds({name: setup for name in estimators}, arm.joint_names, seed, seeds,
                     jobs, quiet)


def run_seeds(setups: Dict[str, Setup], joints: Sequence[str], seed: int, seeds: int,
              jobs: int = 1, quiet: bool = False) -> dict:
    """
    Run each estimator on its setup over seeds ``seed .. seed + seeds - 1``; aggregate them.

    :param setups: the setup per estimator (the same one, or one each, as on another arm)
    :param joints: the joint names
    :param seed: the first noise seed
    :param seeds: how many seeds
    :param jobs: parallel processes
    :param quiet: no progress output
    :returns: the form of :func:`run_experiment`; ``setup`` is the first estimator's
    """
    from .study import run_many
    names = list(setups)
    tasks = [(name, setups[name], name, s, s == seed) for s in range(seed, seed + seeds)
             for name in names]
    per: Dict[str, List[dict]] = {name: [] for name in names}
    first_runs: Dict[str, Run] = {}
    seconds = []
    for name, m, run in run_many(tasks, jobs, quiet, 'seed'):
        seconds.append(m.pop('run_seconds'))   # timing is not a result: kept apart
        per[name].append(m)
        if run is not None:
            first_runs[name] = run
    result: Dict[str, object] = {name: _aggregate(per[name]) for name in names}
    result['joints'] = list(joints)
    result['seeds'] = list(range(seed, seed + seeds))
    if 'observer' in per and 'filtered_diff' in per:
        result['claims'] = claims(per['observer'], per['filtered_diff'], list(joints))
    result['run_seconds'] = {'runs': len(seconds), 'mean': float(np.mean(seconds)),
                             'max': float(np.max(seconds)),
                             'over_one_second': int(np.sum(np.array(seconds) > 1.0))}
    first = setups[names[0]]
    result['setup'] = {k: getattr(first, k) for k in first.__dataclass_fields__}
    result['_runs'] = first_runs
    return result


def claims(obs: List[dict], fd: List[dict], joints: Sequence[str]) -> dict:
    """
    Check the paper's claims seed by seed: lower tracking error and less torque chatter.

    :returns: per claim and joint, the number of seeds where the observer is better, and
        whether the claim holds on the mean over seeds
    """
    out = {}
    for key, label in (('pos_err_rms_deg', 'lower position tracking error'),
                       ('vel_err_rms', 'lower velocity tracking error'),
                       ('est_err_rms', 'lower velocity estimation error'),
                       ('dtau_rms', 'less torque chatter')):
        o = np.array([m[key] for m in obs])
        f = np.array([m[key] for m in fd])
        out[key] = {
            'claim': label,
            'seeds_observer_better': (o < f).sum(axis=0).tolist(),
            'seeds': len(obs),
            'holds_on_mean': (o.mean(axis=0) < f.mean(axis=0)).tolist(),
            'ratio_of_means': (o.mean(axis=0) / f.mean(axis=0)).tolist(),
            'joints': list(joints),
        }
    return out


def summary_markdown(result: dict) -> str:
    """Return the result table and the per-claim verdicts as Markdown."""
    joints = result['joints']
    names = [k for k in result if isinstance(result[k], dict) and 'per_seed' in result[k]]
    pair = 'observer' in names and 'filtered_diff' in names
    head = '| metric | joint | ' + ' | '.join(names) + ' |'
    if pair:
        head += ' observer / filtered_diff |'
    lines = [head, '|---|---|' + '---|' * (len(names) + pair)]
    units = {'pos_err_rms_deg': 'deg', 'vel_err_rms': 'rad/s', 'est_err_rms': 'rad/s',
             'dtau_rms': 'N m'}
    for key in METRIC_KEYS:
        for j, name in enumerate(joints):
            cells = [f'{result[e][key][j]:.4g} ± {result[e][key + "_std"][j]:.2g}'
                     for e in names]
            row = f'| {key} ({units[key]}) | {name} | ' + ' | '.join(cells) + ' |'
            if pair:
                ratio = result['observer'][key][j] / result['filtered_diff'][key][j]
                row += f' {ratio:.3f} |'
            lines.append(row)
    n = len(result['seeds'])
    lines += ['', f'Mean ± standard deviation over {n} seeds '
              f'({result["seeds"][0]}..{result["seeds"][-1]}).']
    if 'claims' in result:
        lines += ['', '| paper claim | joint | seeds where the observer is better | '
                  'holds on the mean |', '|---|---|---|---|']
        for c in result['claims'].values():
            for j, name in enumerate(joints):
                lines.append(f'| {c["claim"]} | {name} | {c["seeds_observer_better"][j]} / '
                             f'{c["seeds"]} | {"yes" if c["holds_on_mean"][j] else "no"} |')
    div = ', '.join(f'{e} {result[e]["diverged_runs"]}' for e in names)
    lines += ['', f'Diverged runs: {div}.']
    return '\n'.join(lines) + '\n'


def figures(runs: Dict[str, Run], out: Path) -> List[Path]:
    """
    Draw the counterparts of the paper's Figs. 2-4 for one seed.

    :param runs: ``{estimator: Run}`` of the same seed
    :param out: the folder to write PNGs into
    """
    from .study import _plt, save_figure
    plt = _plt()

    paths = []
    fig, axes = plt.subplots(2, 1, figsize=(8, 6), sharex=True, sharey=True)
    for ax, (name, title) in zip(axes, (('filtered_diff', '(a) numerical differentiation'),
                                        ('observer', '(b) observer'))):
        run = runs[name]
        for j, joint in enumerate(run.joint_names):
            ax.plot(run.t_ctrl, run.tau[:, j], lw=0.7, label=joint)
        ax.set_title(f'Applied torque, {title}')
        ax.set_ylabel('torque (N m)')
        ax.grid(True, lw=0.3)
        ax.legend(loc='upper right')
    axes[-1].set_xlabel('time (s)')
    p = save_figure(fig, out / 'fig2_torques.png')
    paths.append(p)

    for fig_no, name, label in ((3, 'filtered_diff', 'numerical differentiation'),
                                (4, 'observer', 'observer')):
        run = runs[name]
        j = 0
        fig, axes = plt.subplots(2, 2, figsize=(10, 6), sharex=True)
        axes[0, 0].plot(run.t_ctrl, np.rad2deg(run.q_des[:, j]), 'k--', lw=1, label='desired')
        axes[0, 0].plot(run.t_ctrl, np.rad2deg(run.q_true[:, j]), lw=0.8, label='actual')
        axes[0, 0].set_ylabel('position (deg)')
        axes[0, 0].set_title('(a) desired vs. actual position')
        axes[0, 0].legend()
        axes[1, 0].plot(run.t_ctrl, np.rad2deg(run.q_true[:, j] - run.q_des[:, j]), lw=0.8)
        axes[1, 0].set_ylabel('position error (deg)')
        axes[1, 0].set_title('(b) position error')
        axes[0, 1].plot(run.t_ctrl, run.v_des[:, j], 'k--', lw=1, label='desired')
        axes[0, 1].plot(run.t_ctrl, run.v_true[:, j], lw=0.8, label='actual')
        axes[0, 1].plot(run.t_sample, run.v_est[:, j], lw=0.5, alpha=0.6, label='estimate')
        axes[0, 1].set_ylabel('velocity (rad/s)')
        axes[0, 1].set_title('(c) desired vs. actual velocity')
        axes[0, 1].legend()
        axes[1, 1].plot(run.t_ctrl, run.v_true[:, j] - run.v_des[:, j], lw=0.8)
        axes[1, 1].set_ylabel('velocity error (rad/s)')
        axes[1, 1].set_title('(d) velocity error')
        for ax in axes.flat:
            ax.grid(True, lw=0.3)
        for ax in axes[1]:
            ax.set_xlabel('time (s)')
        fig.suptitle(f'Trajectory tracking with the {label}, joint {run.joint_names[j]} '
                     f'(seed {run.seed})')
        p = save_figure(fig, out / f'fig{fig_no}_{name}_joint1.png')
        paths.append(p)
    return paths


def write_results(result: dict, out: Path, with_figures: bool = True) -> List[Path]:
    """Write metrics.json, summary.md and the figures into ``out``; return the paths."""
    out.mkdir(parents=True, exist_ok=True)
    runs = result.get('_runs', {})
    serial = {k: v for k, v in result.items() if not k.startswith('_')}
    paths = [out / 'metrics.json', out / 'summary.md']
    paths[0].write_text(json.dumps(finite_json(serial), indent=1, sort_keys=False) + '\n')
    paths[1].write_text(summary_markdown(result))
    if with_figures and 'observer' in runs and 'filtered_diff' in runs:
        paths += figures(runs, out)
    return paths


def finite_json(value):
    """Return ``value`` with every non-finite float as None (JSON has no inf or NaN)."""
    if isinstance(value, dict):
        return {k: finite_json(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [finite_json(v) for v in value]
    if isinstance(value, float) and not np.isfinite(value):
        return None
    return value


def write_study(result: dict, out: Path, with_figures: bool = True) -> List[Path]:
    """Write a sweep's or noise study's metrics.json, summary.md and figures into ``out``."""
    from . import study
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / 'metrics.json', out / 'summary.md']
    paths[0].write_text(json.dumps(finite_json(result), indent=1) + '\n')
    if result['study'] == 'sweep':
        paths[1].write_text(study.sweep_markdown(result))
        if with_figures:
            paths += study.sweep_figures(result, out)
    elif result['study'] == 'mismatch':
        paths[1].write_text(study.mismatch_markdown(result))
        if with_figures:
            paths += study.mismatch_figures(result, out)
    elif result['study'] == 'identified':
        from . import identified
        paths[1].write_text(identified.identified_markdown(result))
        if with_figures:
            paths.append(identified.identified_figure(result, out))
    else:
        paths[1].write_text(study.noise_markdown(result))
        if with_figures:
            paths += study.noise_figures(result, out)
    return paths


def _best_gains(path: Path) -> Dict[str, Optional[float]]:
    try:
        data = json.loads(path.read_text())
        return {name: (d['best'] or {}).get('gain') for name, d in data['estimators'].items()}
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        raise cli.BadInput(f'--best-from {path}: not a readable sweep metrics.json') from None


def _main(argv: Optional[Sequence[str]]) -> int:
    from . import arms, mismatch, study
    parser = cli.Parser(
        prog='run_experiment',
        description='Offline closed loop of the paper (section V), every estimator on the same '
                    "noise. --study paper (default): the paper's comparison, DIR/metrics.json, "
                    "DIR/summary.md and PNG figures. --study sweep: each estimator's gain swept "
                    'over a decade or more, Pareto figures. --study noise: each estimator at its '
                    'best gain under Student-t, spike, 12-bit and coloured noise. --study all: '
                    "sweep into DIR/sweep, then noise at the sweep's best into DIR/noise. --study "
                    'mismatch: each estimator at its best gain on plants that differ from the '
                    'model (link masses, payload, friction, Coulomb friction, rotor inertia, '
                    'water). --study identified: each of those plants identified from its own '
                    'excitation bag, then every estimator with the identified model, tuned per '
                    'case, in closed loop and on replayed held-out bags. --urdf: the comparison '
                    'on another arm, gains by a stated rule.')
    parser.add_argument('--out', required=True, metavar='DIR', help='output folder')
    parser.add_argument('--study',
                        choices=('paper', 'sweep', 'noise', 'all', 'mismatch', 'identified'),
                        default='paper',
                        help='what to run (default: paper)')
    parser.add_argument('--seed', type=int, default=0, help='first noise seed (default 0)')
    parser.add_argument('--seeds', type=int, default=None,
                        help="number of seeds (default: the YAML's, 10, for paper; "
                             f'{study.STUDY_SEEDS} for the studies)')
    parser.add_argument('--params', default=None, metavar='YAML',
                        help="parameter file (default: the package's manip_observer.yaml)")
    parser.add_argument('--estimators', nargs='+', metavar='NAME', default=None,
                        help='estimators to run (default: observer filtered_diff for paper, '
                             f'all of {" ".join(study.SWEEPS)} for the studies)')
    parser.add_argument('--points', type=int, default=10,
                        help='sweep: gains per estimator (default 10)')
    parser.add_argument('--best-from', metavar='METRICS.json', default=None,
                        help="noise: take each estimator's gain from a sweep's metrics.json "
                             "(default: the parameter file's gains)")
    parser.add_argument('--allow-unsafe-gains', action='store_true',
                        help='run gains the stability check refuses (studies of unstable '
                             'settings; recorded in metrics.json; the nodes refuse them)')
    parser.add_argument('--plant-mass-scale', type=float, default=None, metavar='F',
                        help="the simulated arm's last link is F times heavier than the model "
                             'the estimators and the controller use (a model error; default 1)')
    parser.add_argument('--true-velocity', action='store_true',
                        help="a reference: the controller gets the simulated arm's true "
                             'velocity instead of the estimate (the estimator still runs and '
                             'is scored)')
    parser.add_argument('--hold-compensation', action='store_true',
                        help="eq. (6) at the middle of each command's hold: the measurement "
                             'extrapolated by the velocity fed to the controller, q_d half a '
                             "control period ahead (controller_node's hold_compensation; "
                             "default the paper's eq. 6, or the --params file's value)")
    parser.add_argument('--disturbance-feedforward', action='store_true',
                        help="eq. (6) minus model_kf's model error torque d^ (controller_node's "
                             'disturbance_feedforward; other estimators: eq. 6 alone). The '
                             'identified study runs model_kf both with and without it')
    parser.add_argument('--cases', nargs='+', metavar='CASE', default=None,
                        help='mismatch, identified: the plants to run (default all: '
                             f'{" ".join(mismatch.CASES)})')
    parser.add_argument('--yaml-gains', action='store_true',
                        help="mismatch: each estimator at the parameter file's gains (e.g. the "
                             "paper's K = a = 20, 30) instead of the sweep's best")
    parser.add_argument('--ident-excitation', choices=('task', 'start'), default='task',
                        help="identified: the identification run's excitation centred on the "
                             "task's range (default) or the parameter file's around the start")
    parser.add_argument('--urdf', metavar='PATH', default=None,
                        help='paper study on this arm instead of the PUMA: K_p, K_d, estimator '
                             'gains, start, goal and move by the rule of manip_observer.arms')
    parser.add_argument('--joints', nargs='+', metavar='J', default=None,
                        help='with --urdf: the estimated joints (default every movable joint; '
                             'the others are locked at neutral)')
    parser.add_argument('--bandwidth', type=float, default=None, metavar='W',
                        help='with --urdf: the loop bandwidth omega of the rule, rad/s '
                             f"(default {arms.PUMA_LOOP_BANDWIDTH:.3g}, the PUMA loop's)")
    parser.add_argument('--duration', type=float, default=None, metavar='S',
                        help="length of each run, s (default: the YAML's, 11)")
    parser.add_argument('--trajectory', choices=TRAJECTORIES, default=None,
                        help="the desired trajectory (default: the parameter file's, quintic); "
                             'excitation: the Fourier series for identification')
    parser.add_argument('--model-params', metavar='MODEL.yaml', default=None,
                        help='an identified model (identify_model) for the estimators and the '
                             "controller; the simulated arm stays the URDF's (default: the "
                             "parameter file's model_params, '' = the URDF's values)")
    parser.add_argument('--jobs', type=int, default=study.default_jobs(),
                        help='parallel processes (default: %(default)s)')
    parser.add_argument('--no-figures', action='store_true', help='skip the PNG figures')
    parser.add_argument('--quiet', action='store_true', help='no progress output')
    args = parser.parse_args(argv)
    setup = Setup.from_params(args.params)
    setup.allow_unsafe_gains = bool(args.allow_unsafe_gains)
    setup.true_velocity = bool(args.true_velocity)
    if args.hold_compensation:
        setup.hold_compensation = True
    if args.disturbance_feedforward:
        setup.disturbance_feedforward = True
    if args.model_params is not None:
        setup.model_params = args.model_params
    if setup.model_params:
        load_arm(setup.urdf_path, setup.joints, setup.rotor_inertia, setup.model_params)
    if args.plant_mass_scale is not None:
        if not args.plant_mass_scale > 0.0:
            raise cli.BadInput(f'--plant-mass-scale: must be > 0, got {args.plant_mass_scale}')
        setup.plant_mass_scale = float(args.plant_mass_scale)
    if args.trajectory is not None:
        setup.trajectory = args.trajectory
    if args.seeds is not None and args.seeds < 1:
        raise cli.BadInput(f'--seeds: must be >= 1, got {args.seeds}')
    if args.jobs < 1 or args.points < 2:
        raise cli.BadInput(f'--jobs must be >= 1 and --points >= 2, got {args.jobs}, '
                           f'{args.points}')
    if args.duration is not None:
        if not args.duration > 0.0:
            raise cli.BadInput(f'--duration: must be > 0 s, got {args.duration}')
        setup.duration = float(args.duration)
    if (args.joints or args.bandwidth is not None) and not args.urdf:
        raise cli.BadInput('--joints and --bandwidth: only with --urdf')
    if args.urdf is not None and args.study not in ('paper', 'identified'):
        raise cli.BadInput(f'--urdf: only with --study paper or identified, got --study '
                           f'{args.study}')
    if args.bandwidth is not None and not args.bandwidth > 0.0:
        raise cli.BadInput(f'--bandwidth: must be > 0 rad/s, got {args.bandwidth}')
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise cli.BadInput(f'--out {out}: exists and is not a folder')
    if args.study == 'identified' and args.model_params:
        raise cli.BadInput('--model-params: not with --study identified (it identifies its own '
                           'models)')
    t0 = time.monotonic()
    if args.urdf is not None:
        if not args.urdf:
            raise cli.BadInput('--urdf: empty path')
        setup.urdf_path = args.urdf
        setup.joints = list(args.joints) if args.joints else None
        setup.rotor_inertia = None
        # a bad URDF or joint list: one line, exit 2
        urdf_arm = load_arm(setup.urdf_path, setup.joints)
    if args.study == 'identified':
        from . import identified
        cases, best, rule = args.cases, None, None
        if args.urdf is not None:
            from .mismatch import CASES
            if args.cases and 'water' in args.cases:
                raise cli.BadInput('--cases water: not with --urdf (config/underwater.yaml holds '
                                   "the PUMA links' buoyancy and drag)")
            cases = args.cases or [c for c in CASES if c != 'water']
            setup, rule = arms.arm_base_setup(setup, urdf_arm, identified.ESTIMATORS,
                                              args.bandwidth or arms.PUMA_LOOP_BANDWIDTH)
            best = rule['estimator_gains']
        res = identified.identified_study(setup, cases, out, args.seed,
                                          args.seeds or identified.SEEDS, args.jobs,
                                          args.quiet, ident_excitation=args.ident_excitation,
                                          best=best,
                                          feedforward=setup.disturbance_feedforward)
        if rule is not None:
            res['rule'] = rule   # the summary's first line, and metrics.json
        paths = write_study(res, out, not args.no_figures)
        text = identified.identified_markdown(res)
    elif args.urdf is not None:
        names = study.check_estimators(args.estimators or list(study.SWEEPS))
        result = arms.compare(setup, names, args.seed, args.seeds or study.STUDY_SEEDS,
                              args.bandwidth or arms.PUMA_LOOP_BANDWIDTH, args.jobs, args.quiet)
        paths = write_results(result, out, with_figures=not args.no_figures)
        text = arms.rule_markdown(result) + '\n' + summary_markdown(result)
        paths[1].write_text(text)
    elif args.study == 'mismatch':
        names = study.check_estimators(args.estimators or list(study.SWEEPS))
        best = {} if args.yaml_gains else study.documented_best()
        if args.best_from:
            best.update({n: g for n, g in _best_gains(Path(args.best_from)).items()
                         if g is not None})
        res = study.mismatch_study(setup, names, best, args.cases, args.seed,
                                   args.seeds or study.STUDY_SEEDS, args.jobs, args.quiet)
        paths = write_study(res, out, not args.no_figures)
        text = study.mismatch_markdown(res)
    elif args.study == 'paper':
        names = study.check_estimators(args.estimators or ESTIMATOR_NAMES)
        result = run_experiment(setup, args.seed, args.seeds, quiet=args.quiet,
                                estimators=names, jobs=args.jobs)
        paths = write_results(result, out, with_figures=not args.no_figures)
        text = summary_markdown(result)
    else:
        names = study.check_estimators(args.estimators or list(study.SWEEPS))
        seeds = args.seeds or study.STUDY_SEEDS
        paths, text = [], ''
        best: Dict[str, Optional[float]] = {}
        if args.best_from:
            best = _best_gains(Path(args.best_from))
        if args.study in ('sweep', 'all'):
            res = study.sweep(setup, names, args.seed, seeds, args.points, args.jobs, args.quiet)
            where = out / 'sweep' if args.study == 'all' else out
            paths += write_study(res, where, not args.no_figures)
            text += study.sweep_markdown(res)
            best = {n: (d['best'] or {}).get('gain') for n, d in res['estimators'].items()}
        if args.study in ('noise', 'all'):
            res = study.noise_study(setup, names, best, args.seed, seeds, args.jobs, args.quiet)
            where = out / 'noise' if args.study == 'all' else out
            paths += write_study(res, where, not args.no_figures)
            text += study.noise_markdown(res)
    if not args.quiet:
        sys.stdout.write(text)
        sys.stdout.write(f'\nwrote {", ".join(str(p) for p in paths)} '
                         f'in {time.monotonic() - t0:.1f} s\n')
    return 0


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Console entry point of ``run_experiment``."""
    return cli.run('run_experiment', _main, argv, bad_input=(ConfigError, ModelError))


if __name__ == '__main__':
    sys.exit(main())
