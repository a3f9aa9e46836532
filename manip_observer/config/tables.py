"""
The nodes' parameters as plain data: one table per node, the one source of every default.

Each :class:`Param` gives a parameter's name, type, default, range, choices and description.
``manip_observer.ros`` turns them into ParameterDescriptors; the offline tools (``replay_bag``,
``identify_model``, ``run_experiment``) check a parameter file against the same tables
(:func:`check_section`), so a file the nodes refuse, they refuse too, with the same line.
``docs/parameters.md`` is :func:`markdown` (``scripts/make_parameters_doc.py`` writes it).
"""

from dataclasses import dataclass
import math
from typing import Any, Dict, Mapping, Optional, Sequence, Tuple

from ..core.hydro import SEA_WATER_DENSITY
from ..core.sensor import NOISE_DEFAULTS, NOISE_MODELS
from ..core.trajectory import TRAJECTORIES
from ..core.validation import DEFAULT_MAX_GAP
from ..estimators import (estimator_settings, ESTIMATORS, NOMINAL_NOISE_STDDEV_DEG,
                          NOMINAL_PERIOD, Setting)
from ..runtime.loop_margin import MAX_LOOP_DELAY
from ..runtime.pipeline import EFFORT_SOURCES, Guards
from ..runtime.supervisor import GOAL_EFFORT_SHARE, ON_STALE, WatchdogSettings

#: the parameter types, as ``ros2 param describe`` names them
TYPES = ('bool', 'integer', 'double', 'string', 'double[]', 'string[]', 'integer[]')
#: what the sim arm does when commands time out: lock the joints, or apply zero effort
ON_TIMEOUT = ('hold', 'zero')


class ParamError(ValueError):
    """A parameter value a node or tool cannot start with; the message is one line."""


@dataclass(frozen=True)
class Param:
    """
    One node parameter: its type, default, description, range and choices.

    ``default`` None (or an empty list) leaves the parameter unset unless it is given; the
    node then works out the value (``default_doc`` says how, for ``--help`` and the docs).
    """

    name: str
    kind: str   # one of TYPES
    description: str
    default: Any = None
    read_only: bool = True
    low: Optional[float] = None    # inclusive range of a scalar
    high: Optional[float] = None
    default_doc: str = ''
    choices: Tuple[str, ...] = ()

    def help_line(self) -> str:
        """Return this parameter's line of the ``--help`` text."""
        default = self.default_doc or repr(self.default)
        rng = ''
        if self.low is not None and self.high is not None:
            rng = f', range [{self.low:g}, {self.high:g}]'
        mode = 'read-only' if self.read_only else 'tunable'
        return (f'  {self.name} ({self.kind}, {mode}{rng}; '
                f'default {default})\n      {self.description}')


def check(param: Param, value: Any) -> Any:
    """
    Return ``value`` checked against ``param``'s type, range and choices.

    The lines are the nodes' own: ``parameter NAME: ...``.

    :raises ParamError: on a value of the wrong type, out of range or not one of the choices
    """
    kind = param.kind
    scalar = kind.rstrip('[]')
    items = value if kind.endswith('[]') else [value]
    if kind.endswith('[]') and not isinstance(value, (list, tuple)):
        raise ParamError(f'parameter {param.name}: expected a {kind} value')
    for item in items:
        ok = {'bool': isinstance(item, bool),
              'integer': isinstance(item, int) and not isinstance(item, bool),
              'double': isinstance(item, float),
              'string': isinstance(item, str)}[scalar]
        if not ok:
            hint = ' (write 1.0, not 1)' if scalar == 'double' and isinstance(item, int) else ''
            raise ParamError(f'parameter {param.name}: expected a {kind} value{hint}')
    if param.low is not None and param.high is not None and not kind.endswith('[]'):
        if not (math.isfinite(value) and param.low <= value <= param.high):
            raise ParamError(f'parameter {param.name}: {value!r} is outside '
                             f'[{param.low:g}, {param.high:g}]')
    if param.choices and value not in param.choices:
        raise ParamError(f'parameter {param.name}: {value!r} is not one of '
                         f'{", ".join(param.choices)}')
    return list(value) if kind.endswith('[]') else value


def check_section(params: Sequence[Param], values: Mapping[str, Any]) -> Dict[str, Any]:
    """
    Check a parameter file's values of one node against its table.

    Keys the table does not hold are passed through unchecked (a node ignores them too).

    :param params: the node's table
    :param values: the merged ``/**`` and node sections
    :returns: the values, checked
    :raises ParamError: on the first bad value
    """
    table = {p.name: p for p in params}
    return {k: (check(table[k], v) if k in table and v is not None else v)
            for k, v in values.items()}


def default(params: Sequence[Param], name: str) -> Any:
    """Return the default of the parameter ``name`` of a table."""
    return {p.name: p for p in params}[name].default


#: the parameters every node shares (the ``/**`` section of the parameter file)
SHARED = (
    Param('joints', 'string[]',
          'the estimated joints, in the order of every vector and effort command; '
          'URDF joints outside the list are locked at neutral',
          default_doc='every movable joint of the URDF, in URDF order'),
    Param('urdf_path', 'string',
          "the arm's URDF file; '' for the shipped PUMA-560 links 2-3", default=''),
    Param('rotor_inertia', 'double[]',
          'kg m^2 per joint (or one for all), reflected rotor inertia added to H',
          default_doc='[4.71, 0.83] on the shipped PUMA URDF, 0 on any other'),
    Param('sample_period', 'double',
          "s, the sensor's sample interval Delta that estimator gains are checked against",
          NOMINAL_PERIOD, low=1e-6, high=10.0, default_doc='1/150 (150 Hz)'),
    Param('position_noise_stddev_deg', 'double',
          "degrees, the sensor's position noise sigma (Kalman filters and gain checks use "
          "it; the sim arm's noise_stddev_deg follows it unless set)", NOMINAL_NOISE_STDDEV_DEG,
          low=0.0, high=90.0),
    Param('max_loop_delay', 'double',
          "s: the extra delay (beyond a sample's age, the command hold and 2 ms of transport) "
          'the live loop must take twice over: kp, kd and estimator gains whose delay margin is '
          'smaller are refused, at start and on a change; 0 = not checked (offline only)',
          MAX_LOOP_DELAY, low=0.0, high=1.0),
    Param('model_params', 'string',
          'a MODEL.yaml written by identify_model (identified inertials, rotor inertia, '
          "friction, net weight); '' = the URDF's own values; the sim arm (the simulated "
          'truth) ignores it', default=''),
    Param('control_rate', 'double',
          "Hz, the controller's rate: its timer (every step with control_trigger timer, holds "
          "otherwise) and a lockstep arm's control ticks; the observer's delay-margin check "
          "takes the controller's own value", 250.0, low=1.0, high=10000.0),
    Param('lockstep', 'bool',
          'a lockstep loop (launch.sh --lockstep): the arm owns the clock, publishing /clock '
          'at each sample and control tick, and advances past a tick only once the controller '
          'has acknowledged it (lockstep/ack) and past a sample only once its estimate is out '
          '(or the observer has refused it on lockstep/sample_ack); the controller ticks on '
          'that clock and acknowledges every tick; the observer times each command by its '
          "tick's acknowledgement and takes a sample once every tick before it is "
          'acknowledged; every node but the arm runs on use_sim_time. A run is then the same '
          'on any machine', False),
)


#: the water around the arm (hydro.Hydrodynamics), shared: the simulated arm's truth, and the
#: estimators' and controller's model with ``model_water``. Per link = per joint of `joints`,
#: points in that joint's frame; all off when unset (config/underwater.yaml sets them)
WATER = (
    Param('model_water', 'bool',
          "the observer's and the controller's model carries the water below (added mass in H "
          'and C, buoyancy in g, the drag in psi and the feed-forward), as the simulated arm '
          'integrates it; false: the dry URDF (the water is their model error); the sim arm '
          'ignores it', False),
    Param('water_density', 'double',
          'kg/m^3, density of the surrounding water', SEA_WATER_DENSITY,
          low=0.0, high=2000.0),
    Param('buoyancy_volume', 'double[]',
          'm^3 per link (or one for all), displaced volume V: buoyancy rho g V upward at '
          'buoyancy_center', default_doc='none (no buoyancy)'),
    Param('buoyancy_center', 'double[]',
          'm, x y z per link flattened (or one x y z for all), centre of buoyancy in the '
          "link's joint frame; the added mass sits there too", default_doc='the joint'),
    Param('added_mass', 'double[]',
          'kg per link (or one for all), water moving with the link: adds inertia at '
          'buoyancy_center, no weight', default_doc='none'),
    Param('drag_linear', 'double[]',
          'N s/m per link (or one for all), d_l of the drag F = -(d_l + d_q |v|) v at '
          'drag_point', default_doc='none'),
    Param('drag_quadratic', 'double[]',
          'N s^2/m^2 per link (or one for all), d_q of the drag at drag_point',
          default_doc='none'),
    Param('drag_point', 'double[]',
          'm, x y z per link flattened (or one x y z for all), where the drag acts, in the '
          "link's joint frame", default_doc='the joint'),
)


#: the managed nodes' (observer, controller) start
AUTOSTART = Param('autostart', 'bool',
                  'configure and activate at start (a managed node: ~/change_state, '
                  '~/get_state); false: it waits unconfigured for configure and activate', True)
#: the URDF as robot_state_publisher shares it, instead of urdf_path (observer, controller)
DESCRIPTION = (
    Param('robot_description', 'string',
          "the URDF as text, read at configure instead of urdf_path's file ('' = urdf_path); "
          "urdf_path's URDF stays the arm's own: a description with more movable joints (a "
          'gripper) needs joints', default=''),
    Param('robot_description_topic', 'bool',
          'take the URDF from the latched /robot_description topic (std_msgs/String, '
          "robot_state_publisher's) at configure instead; with autostart the node configures "
          'once it has arrived', False),
    Param('robot_description_wait', 'double',
          's: with urdf_path and robot_description empty, configure waits this long for the '
          'latched /robot_description topic and takes it; none by then: the shipped PUMA '
          "(the simulated demo's model, with a WARN); 0 = no wait", 2.0, low=0.0, high=60.0),
)


#: the measurement checks of :class:`~manip_observer.runtime.pipeline.Guards`, declared by every
#: node that takes joint_states (the observer and the controller)
GUARDS = (
    Param('max_velocity', 'double[]',
          'rad/s per joint (or one for all): a larger estimate restarts the estimator '
          "from a least-squares slope; also the outlier gate's speed",
          default_doc='the URDF velocity limits'),
    Param('max_clock_skew', 'double',
          's: a joint_states stamp farther than this from its receipt time is rejected; '
          '0 = not checked', Guards.max_clock_skew, low=0.0, high=3600.0),
    Param('position_margin', 'double',
          'rad: a position farther outside the URDF limits is rejected', Guards.position_margin,
          low=0.0, high=100.0),
    Param('limit_overshoot', 'double',
          'rad past position_margin that a sample is still taken (flagged past_limit, WARN) '
          'when it continues an accepted history: an arm pushed past a limit stays seen; at '
          'start it is refused', Guards.limit_overshoot, low=0.0, high=100.0),
    Param('outlier_sigmas', 'double',
          'k: a sample farther from the prediction than max_velocity x Delta + k sigma is '
          'an outlier; 0 = no gate', Guards.outlier_sigmas, low=0.0, high=1e6),
    Param('reacquire_samples', 'integer',
          'consecutive, mutually consistent outliers after which the estimator restarts '
          'on them (the arm really moved)', Guards.reacquire_samples, low=1, high=10000),
)


#: the stuck-sensor check of the nodes that take joint_states (observer and controller)
STUCK_TIMEOUT = Param('stuck_timeout', 'double',
                      's: a joint driven to move whose measurement stays still this long is a '
                      'stuck sensor (ERROR on /diagnostics; the controller also brakes and '
                      'latches a fault); 0 = off', 0.5, low=0.0, high=60.0)


#: sim_arm_node's own parameters
SIM_ARM = (
    Param('publish_rate', 'double',
          'Hz, potentiometer sampling rate of joint_states', 150.0, low=1.0, high=10000.0),
    Param('physics_rate', 'double',
          'Hz, integration rate; an integer multiple of publish_rate', 1500.0,
          low=1.0, high=1.0e6),
    Param('noise_stddev_deg', 'double',
          'degrees, sigma of the zero-mean Gaussian position noise',
          low=0.0, high=90.0, default_doc='position_noise_stddev_deg'),
    Param('quantization_bits', 'integer',
          'A/D bits over the URDF joint range, applied after the noise; 0 = none', 0,
          low=0, high=32),
    # the noise model and its own keys (sensor.Potentiometer)
    Param('noise_model', 'string',
          f'position noise: {" | ".join(NOISE_MODELS)}, each of sigma noise_stddev_deg',
          'gaussian', choices=NOISE_MODELS),
    Param('student_t_dof', 'double',
          'student_t: degrees of freedom (> 2), heavier tails when lower',
          NOISE_DEFAULTS['student_t_dof'], low=2.001, high=1.0e6),
    Param('spike_probability', 'double',
          'spikes: chance of a spike per sample and joint',
          NOISE_DEFAULTS['spike_probability'], low=0.0, high=1.0),
    Param('spike_amplitude_sigma', 'double',
          'spikes: the size of a spike (sign random), in sigmas',
          NOISE_DEFAULTS['spike_amplitude_sigma'], low=0.0, high=1.0e6),
    Param('coloured_cutoff_hz', 'double',
          'coloured: Hz, corner of the first-order low-pass that shapes the noise',
          NOISE_DEFAULTS['coloured_cutoff_hz'], low=1e-3, high=1.0e5),
    Param('seed', 'integer', 'random seed of the noise', 0,
          low=0, high=2**31 - 1),
    Param('initial_position', 'double[]',
          'rad per joint (or one for all), the state at start',
          default_doc='0 per joint, clipped into the URDF limits'),
    Param('initial_velocity', 'double[]',
          'rad/s per joint (or one for all), the state at start', default_doc='0'),
    Param('command_timeout', 'double',
          's without a command after which on_timeout applies; 0 = never', 0.1,
          low=0.0, high=3600.0),
    Param('wait_for_subscribers', 'integer',
          'the arm starts (its time grid, physics and first sample) only once joint_states '
          'has this many subscriptions matched, so that none of them misses the first '
          'samples (launch.sh: 3, the observer, controller and recorder); 0 = at once; '
          'after start_timeout s it starts anyway, with a warning', 0, low=0, high=1000),
    Param('start_timeout', 'double',
          's, the longest wait for wait_for_subscribers', 10.0, low=0.0, high=3600.0),
    Param('on_timeout', 'string',
          'hold | zero: lock the joints where they are (valves closed) or apply zero '
          'effort, when commands time out or a second controller publishes', 'hold',
          choices=ON_TIMEOUT),
    # a lockstep run (the shared lockstep): when the arm's clock stops, and how long it waits
    Param('lockstep_duration', 'double',
          's of simulated time after which the lockstep arm stops the clock; 0 = never', 0.0,
          low=0.0, high=1e6),
    Param('lockstep_timeout', 'double',
          's of wall time a lockstep step waits for an estimate or an acknowledgement before '
          'the run ends as failed', 5.0, low=0.01, high=3600.0),
)


def estimator_param(setting: Setting) -> Param:
    """Return the parameter of an estimator's setting (its gains or an option)."""
    return Param(setting.name, setting.kind, setting.description, setting.default,
                 read_only=setting.read_only, low=setting.low, high=setting.high,
                 default_doc=setting.default_doc, choices=setting.choices)


def estimator_params() -> Tuple[Param, ...]:
    """
    Return the observer's parameters of the registered estimators: gains and options.

    Generated from the classes (:func:`~manip_observer.estimators.estimator_settings`); the
    shared parameters they read (``position_noise_stddev_deg``) are :data:`SHARED`'s.
    """
    return tuple(estimator_param(s) for s in estimator_settings() if not s.shared)


def observer_table() -> Tuple[Param, ...]:
    """Return observer_node's own parameters for the estimators registered now."""
    return (
        AUTOSTART,
        *DESCRIPTION,
        Param('estimator', 'string',
              f'the velocity estimator: {" | ".join(ESTIMATORS)}', 'observer',
              choices=tuple(ESTIMATORS)),
        *estimator_params(),
        Param('effort_source', 'string',
              'where the effort the model uses comes from: command (the effort_controller/'
              "commands topic) | joint_states (the measurement's effort field, e.g. joint "
              'torque sensors or motor currents; a sample without it is rejected)', 'command',
              choices=EFFORT_SOURCES),
        Param('max_gap', 'double',
              's: a longer gap between samples, or a longer backward jump, restarts the '
              'estimator', DEFAULT_MAX_GAP, low=1e-4, high=3600.0),
        Param('effort_timeout', 'double',
              's: an effort command older than this is no longer taken as applied (the '
              'kinematic fallback estimates, flagged); 0 = never', Guards.effort_timeout,
              low=0.0, high=3600.0),
        STUCK_TIMEOUT,
    )


#: observer_node's own parameters
OBSERVER = observer_table()


#: controller_node's own parameters
CONTROLLER = (
    AUTOSTART,
    *DESCRIPTION,
    Param('kp', 'double[]',
          'N m/rad per joint (or one for all), K_p of eq. (6), > 0', read_only=False,
          default_doc="[100.0, 120.0] on the shipped PUMA URDF (the paper's [100, 500] leave "
          "the elbow 9 ms of delay margin: config/paper.yaml); otherwise m w^2 at each joint's "
          'lightest effective inertia m, w = 8 rad/s'),
    Param('kd', 'double[]',
          'N m s/rad per joint (or one for all), K_d of eq. (6), >= 0', read_only=False,
          default_doc="[55.0, 18.0] on the shipped PUMA URDF (the paper's [55, 48]: "
          'config/paper.yaml); otherwise 2 zeta m w, zeta = 0.8'),
    Param('control_trigger', 'string',
          'what starts a control step: timer (every 1/control_rate s) or estimate (on each '
          'accepted estimate, as soon as it arrives; the timer then runs only when no estimate '
          'came for 1.5 sample periods: holds, stale inputs). With lockstep: the timer',
          'estimate',
          choices=('timer', 'estimate')),
    Param('hold_compensation', 'bool',
          "evaluate eq. (6) at the middle of the command's hold (half a control period "
          'ahead): the latest measurement and estimate carried to then with the desired '
          "acceleration, q_d at then; false: the paper's eq. (6) on the latest measurement",
          False),
    Param('disturbance_feedforward', 'bool',
          "cancel the estimator's model error torque: the effort field of "
          'joint_states_estimated (model_kf publishes its disturbance estimate d^ there) '
          'is subtracted from the command while tracking on fresh estimates; an estimate '
          'without one is tracked by eq. (6) alone', False),
    Param('max_disturbance', 'double[]',
          'N m per joint (or one for all), >= 0: the cap of the disturbance feed-forward',
          default_doc='0.2 x the URDF effort limit'),
    Param('goal_position', 'double[]',
          'rad per joint (or one for all), the end of the quintic move; set while running, '
          'a move to it from the present desired state (refused outside the limits)',
          read_only=False,
          default_doc='[1.0, 1.5] on the shipped PUMA URDF, the start position (hold) '
          'otherwise'),
    Param('allow_partial_joints_goal', 'bool',
          '~/joint_trajectory: take a goal for a subset of the joints (the others continue '
          'what they were doing); false: refuse it', False, read_only=False),
    Param('goal_effort_share', 'double',
          "the share of the URDF effort limits a goal's inverse dynamics (gravity and "
          'friction included) may need along its path; the rest is left to the feedback',
          GOAL_EFFORT_SHARE, low=0.05, high=1.0),
    Param('move_start', 'double',
          's after the first estimate at which the move starts', 1.0, low=0.0, high=3600.0),
    Param('move_duration', 'double', 's, duration T of the quintic move', 3.0,
          low=1e-3, high=3600.0),
    Param('trajectory', 'string',
          f'{" | ".join(TRAJECTORIES)}: the rest-to-rest move to goal_position, or the '
          'excitation for identification (a Fourier series per joint inside the URDF '
          'limits, from move_start on; goal_position is not used)', 'quintic',
          choices=TRAJECTORIES),
    Param('excitation_base_frequency', 'double',
          'Hz, excitation: the base frequency f (period 1 / f)', 0.2, low=1e-3, high=50.0),
    Param('excitation_harmonics', 'integer',
          'excitation: the harmonics 1 .. L of f', 5, low=1, high=50),
    Param('excitation_amplitude', 'double[]',
          'rad per joint (or one for all), excitation: the peak of the series before it '
          'is scaled into the limits', [0.5]),
    Param('excitation_seed', 'integer',
          "excitation: the seed of the series' random coefficients", 0, low=0,
          high=2**31 - 1),
    Param('excitation_coefficients', 'double[]',
          'rad, excitation: the series given instead of the seed, per joint a_1 .. a_L '
          'then b_1 .. b_L (L = excitation_harmonics), joints after each other',
          default_doc='unset: random from excitation_seed, peak excitation_amplitude'),
    Param('excitation_blend', 'double',
          's, excitation: the time over which the series is blended in from rest', 2.0,
          low=1e-3, high=3600.0),
    Param('excitation_limit_share', 'double',
          'excitation: the share of the URDF velocity and effort limits (feed-forward) it '
          'may use', 0.8, low=0.01, high=1.0),
    Param('input_timeout', 'double',
          's: an input older than this is stale (must exceed one sample_period, and with '
          'max_loop_delay > 0 not exceed the extra delay the loop on the fallback '
          'filtered_diff takes at kp, kd)', 0.05,
          low=1e-4, high=10.0),
    Param('on_stale_estimate', 'string',
          f'{" | ".join(ON_STALE)}: on a stale estimate (fresh measurements) bring the arm '
          'to rest (hold) or go on tracking on the own filtered differentiation '
          '(continue)', 'hold', choices=ON_STALE),
    Param('hold_timeout', 'double',
          's of braking on the model-propagated state when joint_states are stale; then '
          'nothing is commanded until ~/reset', 0.2, low=0.0, high=10.0),
    Param('fallback_gains', 'double[]',
          '1/s per joint (or one for all), a of the own filtered differentiation used on '
          'a stale estimate', default_doc='[20.0, 30.0] on a two-joint arm, 20 otherwise'),
    Param('max_effort_rate', 'double[]',
          'N m/s per joint (or one for all), the largest change of the command',
          default_doc='50 x the URDF effort limit'),
    STUCK_TIMEOUT,
    Param('runaway_saturation', 'integer',
          'runaway guard: this many commands at an effort limit (99 %) within runaway_window '
          'trip it; 0 = no guard', WatchdogSettings.runaway_saturation, low=0, high=100000),
    Param('runaway_window', 'double',
          's, runaway guard: the window of the saturation count and of the feedback envelope',
          WatchdogSettings.runaway_window, low=0.01, high=10.0),
    Param('runaway_growth', 'double',
          "runaway guard: a feedback envelope this many times the previous window's, twice in "
          'a row, trips it', WatchdogSettings.runaway_growth, low=1.01, high=100.0),
    Param('runaway_floor', 'double',
          'runaway guard: share of the effort limit below which a feedback envelope is calm',
          WatchdogSettings.runaway_floor, low=0.0, high=1.0),
    Param('runaway_calm', 'double',
          's, runaway guard: without a sign for this long the damped arm tracks again, at '
          'hold_gain_scale gains', WatchdogSettings.runaway_calm, low=0.0, high=3600.0),
    Param('runaway_trips', 'integer',
          'runaway guard: the trip that latches the fault (~/reset clears it)',
          WatchdogSettings.runaway_trips, low=1, high=1000),
    Param('hold_gain_scale', 'double',
          'the share of K_p and K_d used while holding or braking: a loop of lower '
          'bandwidth keeps its phase margin with the lagging fallback velocity', 0.5,
          low=0.01, high=1.0),
)


#: every node's whole table, by node name (the sections of the parameter file)
NODES: Dict[str, Tuple[Param, ...]] = {
    'sim_arm': SHARED + WATER + SIM_ARM,
    'observer': SHARED + WATER + GUARDS + OBSERVER,
    'controller': SHARED + WATER + GUARDS + CONTROLLER,
}

#: the keys a shared ``/**`` section may set: every node declares them
ANY_NODE = SHARED + WATER


def _rows(table: Sequence[Param]) -> list:
    lines = ['| name | type | default | range / choices | tunable | description |',
             '|---|---|---|---|---|---|']
    for p in table:
        dflt = p.default_doc or ('unset' if p.default in (None, [], ()) else repr(p.default))
        rng = (f'[{p.low:g}, {p.high:g}]' if p.low is not None and p.high is not None
               else ' \\| '.join(p.choices))
        text = p.description.replace('|', '\\|')
        lines.append(f'| `{p.name}` | {p.kind} | {dflt.replace("|", chr(92) + "|")} | {rng} | '
                     f'{"no" if p.read_only else "yes"} | {text} |')
    return lines


def markdown() -> str:
    """Return docs/parameters.md: every node's parameters, one table each."""
    lines = ['# Parameters', '',
             'Generated from `manip_observer/config/tables.py` by '
             '`scripts/make_parameters_doc.py`; do not edit by hand. The parameter file '
             '`config/manip_observer.yaml` sets them per node (`/**` for the shared ones); '
             '`replay_bag`, `identify_model` and `run_experiment` read the same file and check '
             'it against the same tables.', '']
    for title, table in (('Shared by every node (`/**`)', SHARED),
                         ("The water (`/**`, or the sim arm's section for the simulated "
                          'water alone)', WATER),
                         ('Measurement checks (observer and controller)', GUARDS),
                         ('sim_arm', SIM_ARM), ('observer', OBSERVER),
                         ('controller', CONTROLLER)):
        lines += [f'## {title}', ''] + _rows(table) + ['']
    return '\n'.join(lines)
