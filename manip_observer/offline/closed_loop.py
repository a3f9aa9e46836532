"""
The paper's closed-loop comparison (section V), offline, without ROS.

The plant (RK4 at ``physics_rate``), the potentiometer (``publish_rate``), the estimator (one
:class:`~manip_observer.runtime.pipeline.EstimationPipeline`, exactly as observer_node runs it) and
    the eq. (6) controller (``control_rate``, estimate held between samples) share one time base:
    physics steps. With ``max_physics_step`` > 0 the plant takes one RK4 step from each event (a
    sample, a command) to the next, up to that long, instead of one per physics period: the effort
    is held over it either way. Both estimators see the same noise sequence for a given seed.

``run_experiment --out DIR [--seed N] [--seeds M] [--params YAML]`` writes ``DIR/metrics.json``,
``DIR/summary.md`` and the figures ``fig2_torques.png``, ``fig3_filtered_diff_joint1.png``,
``fig4_observer_joint1.png``.
"""

from dataclasses import dataclass, field
import math
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence

import numpy as np

from .mismatch import scale_links
from ..config.params import (ConfigError, estimator_options, gains_key, load_arm,
                             load_params_files, node_params, per_joint_or_default,
                             pipeline_settings, PUMA_KD, PUMA_KP)
from ..config.paths import paper_params
from ..config.tables import CONTROLLER, default, GUARDS, OBSERVER, SHARED, SIM_ARM, WATER
from ..core.blas import one_blas_thread
from ..core.controller import (ComputedTorqueController, eq6_inputs, hold_lead, max_extrapolation,
                               NonFiniteEffort)
from ..core.hydro import HydroParams, modelled_water
from ..core.model import ArmModel, per_joint
from ..core.plant import Plant
from ..core.safety import check_estimate_noise, check_pd_gains, check_within_limits
from ..core.sensor import NOMINAL_NOISE_STDDEV_DEG, Potentiometer
from ..core.trajectory import (excitation, excitation_coefficients, ExcitationError,
                               ExcitationSettings, QuinticTrajectory, TRAJECTORIES)
from ..core.validation import all_true, any_true, DEFAULT_MAX_GAP
from ..estimators import estimator_settings

ESTIMATOR_NAMES = ('observer', 'filtered_diff')
#: the observer section's keys that set the estimation pipeline, beyond the estimators' gains
PIPELINE_KEYS = (*(p.name for p in GUARDS), 'effort_source', 'effort_timeout', 'stuck_timeout',
                 'max_gap')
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
    physics_rate: float = default(SIM_ARM, 'physics_rate')  # Hz
    # s: the plant's RK4 step between two events (sample, command) spans up to this many
    # physics periods; 0: one RK4 step per physics period (the live sim arm's)
    max_physics_step: float = 0.0
    # the plant's RK4 sub-steps by its stiffness (core.plant); False: none, one RK4 step per
    # advance however stiff the arm (tests of the rule)
    stability_rule: bool = True
    publish_rate: float = default(SIM_ARM, 'publish_rate')  # Hz, the potentiometer sampling
    control_rate: float = default(SHARED, 'control_rate')  # Hz
    # eq. (6) at the middle of the command's hold: q and the velocity it is fed extrapolated
    # to then, q_d at then (controller_node's hold_compensation); False: the paper's eq. (6)
    hold_compensation: bool = default(CONTROLLER, 'hold_compensation')
    # controller_node's disturbance_feedforward; an estimator without one: eq. (6) alone
    disturbance_feedforward: bool = default(CONTROLLER, 'disturbance_feedforward')
    noise_stddev_deg: float = NOMINAL_NOISE_STDDEV_DEG  # degrees, the simulated sensor's sigma
    position_noise_stddev_deg: float = NOMINAL_NOISE_STDDEV_DEG  # degrees, the estimators' sigma
    sample_period: float = default(SHARED, 'sample_period')
    allow_unsafe_gains: bool = False    # run gains the stability check refuses (studies)
    quantization_bits: int = default(SIM_ARM, 'quantization_bits')
    initial_position: List[float] = field(default_factory=lambda: [0.0, 0.0])   # rad
    initial_velocity: List[float] = field(default_factory=lambda: [0.0, 0.0])   # rad/s
    gains: Optional[List[float]] = None  # 1/s, K of the observer and a of the filter
    kalman_gains: Optional[List[float]] = None      # rad^2/s^5, jerk spectral density S
    kalman_steady_state: bool = default(OBSERVER, 'kalman_steady_state')
    friction_step: str = default(OBSERVER, 'friction_step')  # explicit | implicit | auto
    levant_gains: Optional[List[float]] = None      # rad/s^3, Lipschitz constant L
    full_order_gains: Optional[List[float]] = None  # 1/s, bandwidth w
    model_kf_gains: Optional[List[float]] = None    # N^2 m^2/s, disturbance density S
    model_kf_correlation_time: float = default(OBSERVER, 'model_kf_correlation_time')
    model_kf_dynamics: bool = default(OBSERVER, 'model_kf_dynamics')
    # the registered estimators' parameters that have no field above (an estimator's gains and
    # options from its class, ``estimators.ESTIMATORS``): {parameter: value}
    estimator_params: Dict[str, Any] = field(default_factory=dict)
    noise_model: str = default(SIM_ARM, 'noise_model')  # gaussian | student_t | spikes | coloured
    student_t_dof: float = default(SIM_ARM, 'student_t_dof')
    spike_probability: float = default(SIM_ARM, 'spike_probability')  # per sample and joint
    spike_amplitude_sigma: float = default(SIM_ARM, 'spike_amplitude_sigma')
    coloured_cutoff_hz: float = default(SIM_ARM, 'coloured_cutoff_hz')  # Hz
    plant_mass_scale: float = 1.0       # the simulated forearm's mass and inertia (model error)
    true_velocity: bool = False         # the controller gets the plant's velocity (reference)
    # the water around the simulated arm (hydro.HydroParams; per link, all off when unset)
    # and, with model_water, in the estimators' and controller's model too
    model_water: bool = default(WATER, 'model_water')
    water_density: float = default(WATER, 'water_density')  # kg/m^3
    buoyancy_volume: Optional[List[float]] = None   # m^3 per link
    buoyancy_center: Optional[List[float]] = None   # m, x y z per link in its joint frame
    added_mass: Optional[List[float]] = None        # kg per link
    drag_linear: Optional[List[float]] = None       # N s/m per link
    drag_quadratic: Optional[List[float]] = None    # N s^2/m^2 per link
    drag_point: Optional[List[float]] = None        # m, x y z per link in its joint frame
    max_gap: float = DEFAULT_MAX_GAP     # s
    # the observer's guards and effort source (observer_node's, from its section)
    effort_source: str = default(OBSERVER, 'effort_source')  # command | joint_states
    effort_timeout: float = default(OBSERVER, 'effort_timeout')  # s
    stuck_timeout: float = default(OBSERVER, 'stuck_timeout')    # s
    max_velocity: Optional[List[float]] = None  # rad/s per joint; None: the URDF limits
    max_clock_skew: float = default(GUARDS, 'max_clock_skew')    # s
    position_margin: float = default(GUARDS, 'position_margin')  # rad
    limit_overshoot: float = default(GUARDS, 'limit_overshoot')  # rad
    outlier_sigmas: float = default(GUARDS, 'outlier_sigmas')
    reacquire_samples: int = default(GUARDS, 'reacquire_samples')
    kp: List[float] = field(default_factory=lambda: [100.0, 500.0])  # N m/rad
    kd: List[float] = field(default_factory=lambda: [55.0, 48.0])    # N m s/rad
    goal_position: List[float] = field(default_factory=lambda: [1.0, 1.5])  # rad
    move_start: float = default(CONTROLLER, 'move_start')  # s after the first estimate
    move_duration: float = default(CONTROLLER, 'move_duration')  # s
    trajectory: str = default(CONTROLLER, 'trajectory')
    excitation_base_frequency: float = default(CONTROLLER, 'excitation_base_frequency')  # Hz
    excitation_harmonics: int = default(CONTROLLER, 'excitation_harmonics')
    excitation_amplitude: List[float] = field(
        default_factory=lambda: list(default(CONTROLLER, 'excitation_amplitude')))  # rad
    excitation_seed: int = default(CONTROLLER, 'excitation_seed')
    excitation_blend: float = default(CONTROLLER, 'excitation_blend')  # s
    excitation_limit_share: float = default(CONTROLLER, 'excitation_limit_share')
    excitation_coefficients: Optional[List[float]] = None  # rad; None: from the seed
    seeds: int = 10

    @classmethod
    def from_params(cls, path: 'Optional[str | Sequence[str]]' = None) -> 'Setup':
        """
        Read the setup from a ROS 2 parameter file (the paper's, config/paper.yaml, by default).

        :param path: the YAML file, or files applied in order (an overlay after its base)
        :raises ConfigError: on an unreadable file or a value of the wrong type
        """
        paths = [path] if isinstance(path, (str, Path)) else list(path or [])
        params = load_params_files(paths or [paper_params()])
        where = ', '.join(map(str, paths)) or 'parameters'   # for the messages
        merged: Dict[str, object] = {}
        for node in ('sim_arm', 'observer', 'controller'):
            merged.update(node_params(params, node))
        # the estimation pipeline's keys are the observer's (the controller declares the
        # measurement checks too, for its own pipeline)
        observer = node_params(params, 'observer')
        merged.update({k: observer[k] for k in PIPELINE_KEYS if k in observer})
        merged.update(node_params(params, 'run_experiment'))
        known = cls.__dataclass_fields__
        own = {s.name for s in estimator_settings() if not s.shared}
        kwargs: Dict[str, Any] = {'estimator_params': {}}
        for key, value in merged.items():
            if key in known:
                kwargs[key] = value
            elif key in own:
                kwargs['estimator_params'][key] = value
        if 'noise_stddev_deg' not in merged and 'position_noise_stddev_deg' in merged:
            kwargs['noise_stddev_deg'] = merged['position_noise_stddev_deg']  # it follows
        setup = cls(**kwargs)
        for key in ('hold_compensation', 'disturbance_feedforward', 'model_water'):
            if not isinstance(getattr(setup, key), bool):
                raise ConfigError(f'{where}: {key} must be true or false, got '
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
            raise ConfigError(f'{where}: duration, max_physics_step, seeds, '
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

    def model_arm(self) -> ArmModel:
        """
        Return the estimators' and the controller's model of this run.

        The URDF's (``model_params``' when set), in the water of the hydrodynamic keys with
        ``model_water``; the plant's water is :meth:`hydro` either way.

        :raises ModelError: on an unusable URDF or model file, or model_water without water
        """
        return load_arm(self.urdf_path, self.joints, self.rotor_inertia, self.model_params,
                        water=modelled_water(vars(self)))

    def hydro(self) -> HydroParams:
        """Return the water around the simulated arm (no term acting when none is set)."""
        keys = HydroParams.__dataclass_fields__
        return HydroParams.from_mapping({k: getattr(self, k) for k in keys})

    def observer_section(self) -> dict:
        """Return the observer's parameters of this run (the pipeline's settings' source)."""
        keys = {p.name for p in SHARED + GUARDS + OBSERVER} & set(self.__dataclass_fields__)
        return {**self.estimator_params, **{k: getattr(self, k) for k in keys}}

    def gains_for(self, estimator: str) -> Optional[List[float]]:
        """Return the configured gains of ``estimator`` (None: the estimator's default)."""
        key = gains_key(estimator)
        values = getattr(self, key, None) if key in self.__dataclass_fields__ \
            else self.estimator_params.get(key)
        return [float(v) for v in values] if values else None

    def options_for(self, estimator: str) -> dict:
        """Return the estimator's own settings (its ``OPTIONS`` this setup has fields of)."""
        return estimator_options(estimator, self.observer_section())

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
    diverged_joint: str = ''  # the fastest joint when the run stopped diverged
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
            'diverged_joint': self.diverged_joint,
            'gains': list(self.gains),
            'spikes': list(self.spikes),
            'spikes_reaching_estimator': list(self.spikes_reached),
            'rejected': dict(self.rejected),
            'events': dict(self.events),
        }


def _fastest(v: np.ndarray, names: List[str]) -> str:
    """Return the joint of the largest |v| (a NaN or inf counts as the largest)."""
    speed = np.where(np.isfinite(v), np.abs(v), np.inf)
    return names[int(np.argmax(speed))]


def scaled_last_link(arm: ArmModel, mass_scale: float) -> ArmModel:
    """
    Return a copy of ``arm`` whose last link (the PUMA's forearm) is ``mass_scale`` times heavier.

    Mass and rotational inertia are scaled, the centre of mass kept: a payload the estimator's
    and controller's model do not know about. Friction and rotor inertia are unchanged.

    :param arm: the nominal model
    :param mass_scale: > 0
    :raises ConfigError: on a non-positive scale
    """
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
    :raises manip_observer.core.safety.SafetyError: sampled-loop instability, noise torque above
        half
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
    Run the closed loop once, with one BLAS thread (see :mod:`manip_observer.core.blas`).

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
        Coulomb friction, :mod:`manip_observer.offline.mismatch`); None: none
    """
    if arm is None:
        arm = setup.model_arm()
    if plant_arm is None:
        # the simulated truth is the URDF's dry arm (the plant adds the water itself); an
        # identified or wet model is the estimators' only
        truth = arm if not (setup.model_params or setup.model_water) else \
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
                  extra_torque=plant_torque, stability_rule=setup.stability_rule)
    sensor = setup.sensor(n, seed, plant_arm.lower_limit, plant_arm.upper_limit)
    pipe = pipeline_settings(arm, setup.observer_section(), estimator=estimator,
                             unsafe=setup.allow_unsafe_gains).build(arm)
    # joint_states' effort field: the effort the arm applies, measured at each sample (joint
    # torque sensors); the commands then reach the plant only
    effort_measured = pipe.effort_source == 'joint_states'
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
            est = pipe.add_joint_state(t, names, qm,
                                       effort=tau_applied if effort_measured else None)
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
            if not effort_measured:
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
               diverged=diverged, diverged_joint=_fastest(plant.v, names) if diverged else '',
               saturated=saturated / max(len(rec_c['t']), 1),
               gains=pipe.estimator.gains.tolist(), spikes=sensor.spikes.tolist(),
               spikes_reached=spikes_reached.tolist(), rejected=dict(pipe.rejected),
               events=dict(getattr(pipe, 'events', {})))
