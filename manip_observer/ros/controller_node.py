"""
The trajectory-tracking controller of eq. (6) as a node.

    tau = H(q) q_d'' + C(q, v) q_d' + F q_d' + g(q) - K_d (v - q_d') - K_p (q - q_d)      (6)

q is the latest ``joint_states`` measurement, v the latest ``joint_states_estimated`` velocity
(held between estimates). The controller starts on the first estimate: the rest-to-rest quintic
move runs from the measured position then to ``goal_position``, starting ``move_start`` seconds
later. Commands are limited to the URDF effort limits; a non-finite one is never sent. With
``disturbance_feedforward`` the estimate's ``effort`` field (model_kf's model error torque d^)
is subtracted while tracking on fresh estimates, capped at ``max_disturbance``.

A watchdog (:mod:`manip_observer.runtime.supervisor`) ages both inputs by their receipt time: a
stale estimate makes the controller hold (or continue on its own filtered differentiation), stale
measurements or a stuck sensor make it brake for ``hold_timeout`` and then stop commanding until
``~/reset`` (std_srvs/Trigger). A second publisher on the effort topic holds the arm; a joint that
two sources publish on ``joint_states`` is flagged and only its first source used. The node's
status goes to ``/diagnostics`` every second.

Goals while it runs: ``~/joint_trajectory`` (trajectory_msgs/JointTrajectory; joints by name,
points through which a C^2 path runs from the desired state in force, an empty one a smooth
stop; :mod:`manip_observer.core.goals`) and ``goal_position`` set as a parameter. A goal that
is malformed or leaves the limits is refused whole: one log line with the reason, counted, the
latest refusal on ``/diagnostics``, the arm going on with what it was doing.

A managed (lifecycle) node, ``~/change_state`` and ``~/get_state``: configure reads the URDF
and the parameters and checks them; activate holds the measured position (the rate limiter
starting afresh) and follows goals (the first activation: the start-up move on the first
estimate); deactivate brings the arm to rest under the watchdog and then sends nothing (a
forward effort controller keeps its last command: stopping mid-move is no stop), cleanup
undoes configure. ``autostart`` goes to active by itself. While inactive, goals and parameter
changes are refused with the reason, and a lockstep controller still acknowledges every tick
(in every state: the arm's clock waits for it). The command publisher is a plain one, not a
lifecycle publisher: commands go on after deactivate until the arm is at rest.
"""

from collections import Counter, deque
from dataclasses import fields
import math
from typing import Callable, Optional

import numpy as np
from rcl_interfaces.msg import SetParametersResult
from rclpy.lifecycle import LifecycleState, TransitionCallbackReturn
from rclpy.parameter import Parameter
from rosgraph_msgs.msg import Clock as ClockMsg
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, Header
from std_srvs.srv import Trigger
from trajectory_msgs.msg import JointTrajectory

from .diagnostics import ERROR, Health, log_final, OK, WARN
from .managed import ManagedNode
from .messages import (LOCKSTEP_ORIGIN_NS, now_ns, ns_to_stamp, raw_subscription, read_joint_state,
                       ReceivedJointState, stamp_to_seconds)
from .parameters import declare, declare_guards, declare_shared, load_arm_from_params
from .qos import QOS_DEPTH, stream_qos
from .run import run_node
from ..bag.bagfile import stamp_to_ns
from ..bag.cdr import encode_float64_multi_array, encode_joint_state
from ..config.params import (controller_defaults, LIVE_KD, LIVE_KP, per_joint_or_default,
                             PUMA_GAINS, PUMA_GOAL)
from ..config.tables import NODES, ParamError
from ..core.clock import ns_to_seconds
from ..core.controller import (ComputedTorqueController, disturbance_limit, hold_lead,
                               NonFiniteEffort)
from ..core.goals import GoalError, parse_goal
from ..core.model import per_joint
from ..core.monitors import SourceTracker
from ..core.safety import check_estimate_noise, check_pd_gains, check_within_limits
from ..core.trajectory import (excitation, excitation_coefficients, ExcitationError,
                               ExcitationSettings, QuinticTrajectory)
from ..core.validation import JointStateValidator
from ..estimators import FilteredDifferentiator
from ..runtime.loop_margin import check_delay_margin, check_input_timeout
from ..runtime.supervisor import (DEFAULT_EFFORT_RATE, GOAL_MODES, HOLD_MODES, Supervisor,
                                  WatchdogSettings)

PROG = 'controller_node'
SUMMARY = """\
Computed-torque trajectory tracking, eq. (6) (node controller): joint_states (measured q) and
joint_states_estimated (velocity estimate) in; effort_controller/commands
(std_msgs/Float64MultiArray, joints order, limited to the URDF effort limits) and
desired_joint_states (q_d, q_d', feed-forward effort) out, at control_rate. Starts on the first
estimate with a rest-to-rest quintic move from the measured position to goal_position; then
goals on ~/joint_trajectory (trajectory_msgs/JointTrajectory) or goal_position. A managed
node (~/change_state, ~/get_state); autostart takes it to active."""
#: every parameter of the node (:mod:`manip_observer.config.tables`)
PARAMS = NODES['controller']
#: the parameters that may change while the node runs (in the active state only)
TUNABLE = frozenset(p.name for p in PARAMS if not p.read_only)


#: the runaway guard's parameters (WatchdogSettings' fields of the same names)
RUNAWAY_KEYS = tuple(f.name for f in fields(WatchdogSettings) if f.name.startswith('runaway_'))


#: s; a measurement older than the last one by more than this is taken as a restart
MAX_BACKWARD = 1.0


#: rad/s: a deactivated controller stops commanding once every joint's velocity estimate is
#: below this (three times the observer's noise at rest on the PUMA), REST_SETTLE s after the
#: end of its stop
REST_SPEED = 0.05
REST_SETTLE = 0.1   # s
#: s after the stop's end at which a deactivated controller stops commanding in any case
STOP_TIMEOUT = 2.0


class ControllerNode(ManagedNode):
    """Track the quintic move with eq. (6) on the measured position and estimated velocity."""

    def __init__(self, **kwargs):
        """
        Create the managed node; with ``autostart`` configure and activate it.

        :param kwargs: passed to ``rclpy.node.Node`` (e.g. ``context``, ``parameter_overrides``)
        :raises ModelError: with ``autostart``, on an unusable URDF, joint list or per-joint list
        :raises ParamError: with ``autostart``, on a bad parameter value
        """
        # the estimates from an observer in this process (take_estimates_in_memory), not
        # from the topic; set before the configure that autostart runs in __init__
        self.estimates_in_memory = False
        # a handed-over estimate whose sample this node's joint_states have not brought yet
        self._pending_estimate: Optional[ReceivedJointState] = None
        super().__init__('controller', **kwargs)
        self.supervisor: Optional[Supervisor] = None   # from configure to cleanup
        # (the stop's end, the latest end) in s while a deactivated controller brings the arm
        # to rest: it commands until then
        self._stopping: Optional[tuple] = None
        self.published = 0
        # commands of control_trigger estimate's timer: steps with no fresh estimate to drive
        # them (holds, stale inputs), at control_rate
        self.quiet_steps = 0
        spec = {s.name: s for s in PARAMS}
        self._stamps = [None, None]   # s: the latest sample's and estimate's stamps
        # s: the latest sample whose measurement, and whose estimate, is taken or refused (a
        # lockstep tick waits for both)
        self._settled = [None, None]
        # lockstep: estimates that came before their sample's joint_states, taken after it
        self._early: deque = deque()
        self.lockstep = declare(self, spec['lockstep'])
        if self.lockstep:
            # ticks on the lockstep arm's /clock: each tick at its own time, acknowledged in
            # every state (the arm's clock waits for the acknowledgement), so these outlive a
            # cleanup
            self.control_rate = declare(self, spec['control_rate'])
            self._next_tick: Optional[int] = None   # ns
            self._clock_ns: Optional[int] = None    # ns, the latest /clock
            self._first_sample: Optional[float] = None  # s
            # configured before the arm's clock began: the arm's first sample comes to this
            # node (the arm starts once its wait_for_subscribers match), and the first tick it
            # is due at waits for it, whichever of /clock and joint_states is taken first
            self._from_first_sample = False
            self.pub_ack = self.create_publisher(Header, 'lockstep/ack', QOS_DEPTH)
            self.sub_clock = self.create_subscription(ClockMsg, '/clock', self._on_clock,
                                                      QOS_DEPTH)
            self.sub_refused = self.create_subscription(Header, 'lockstep/sample_ack',
                                                        self._on_refused_sample, QOS_DEPTH)
        self.add_on_set_parameters_callback(self._check_parameters)
        self.add_post_set_parameters_callback(self._apply_parameters)
        self._start()

    # -- the lifecycle ------------------------------------------------------------------------
    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Hold the present position (the rate limiter reset), then follow goals."""
        t = ns_to_seconds(now_ns(self))
        if self._stopping is not None:
            # still bringing the arm to rest after a deactivate: the stop goes on, commanded
            held = 'the stop in progress goes on'
        else:
            held = self.supervisor.hold_here(t)
        self._stopping = None
        super().on_activate(state)
        self.health.expect(self.loop_rate)
        self._log_transitions()
        self.get_logger().info('active: ' + (held or 'the start-up move on the first estimate'))
        return TransitionCallbackReturn.SUCCESS

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Bring the arm to rest under supervision, then send no more commands."""
        self._stop_commanding('deactivate')
        return TransitionCallbackReturn.SUCCESS

    def _cleanup(self) -> None:
        self._stopping = None
        self.supervisor = None
        self._stamps = [None, None]   # lockstep ticks wait for no input while unconfigured
        self._settled = [None, None]
        self._pending_estimate = None
        self._early.clear()
        self._from_first_sample = False

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Bring an active arm to rest as deactivate does; nothing is commanded after that."""
        if self.active:
            self._stop_commanding('shutdown')
        return super().on_shutdown(state)

    def _stop_commanding(self, why: str) -> None:
        t = ns_to_seconds(now_ns(self))
        self.active = False
        self.health.expect(0.0)   # no commands expected: the rate is not checked
        sup = self.supervisor
        if sup.mode in ('waiting', 'fault') or self._at_rest(t):
            self._stopping = None
            self.get_logger().info(f'{why}: the arm at rest; no more commands')
            return
        if sup.mode in GOAL_MODES:
            sup.submit(t, None)   # a smooth stop from the desired state
        # else the watchdog's own stop (holding, braking, damped) is in force
        end = max(t, sup.trajectory.t_end)
        self._stopping = (end, end + STOP_TIMEOUT)
        self.get_logger().info(f'{why}: bringing the arm to rest by {end - t:.3f} s from now; '
                               'commands until then')

    def _at_rest(self, t: float) -> bool:
        sup = self.supervisor
        v = sup.v_est if sup.v_est is not None else sup.v_fallback
        return (sup.trajectory is None or t >= sup.trajectory.t_end + REST_SETTLE) and \
            bool(np.all(np.abs(v) < REST_SPEED))

    def _inactive_tick(self, t: float) -> bool:
        """Return whether an inactive controller still commands at ``t`` (bringing it to rest)."""
        if self._stopping is None:
            return False
        end, latest = self._stopping
        if t >= end and (self._at_rest(t) or t >= latest):
            self._stopping = None
            if t >= latest and not self._at_rest(t):
                self.get_logger().error(f'inactive: the arm not at rest {STOP_TIMEOUT:g} s after '
                                        'its stop; no more commands anyway')
            else:
                self.get_logger().info('inactive: the arm at rest; no more commands')
            return False
        return True

    def _configure(self) -> None:
        arm = self.arm = load_arm_from_params(
            self, description=self.description(), description_is_arm=self.description_is_arm)
        n = arm.nv
        spec = {s.name: s for s in PARAMS}
        kp_default, kd_default, goal_default = controller_defaults(arm)
        kp = per_joint_or_default(declare(self, spec['kp'], list(kp_default)), n, LIVE_KP)
        kd = per_joint_or_default(declare(self, spec['kd'], list(kd_default)), n, LIVE_KD)
        max_disturbance = declare(self, spec['max_disturbance'],
                                  disturbance_limit(arm.effort_limit).tolist())
        try:
            self.controller = ComputedTorqueController(arm, kp or kp_default, kd or kd_default,
                                                       max_disturbance)
        except ValueError as exc:
            raise ParamError(f'parameter {exc}') from None
        for name, used, given in (('kp', self.controller.kp, kp),
                                  ('kd', self.controller.kd, kd)):
            if given is None or list(given) != used.tolist():
                # make the parameter say what is used (e.g. the PUMA's values on another arm)
                self.set_parameters([Parameter(name, Parameter.Type.DOUBLE_ARRAY, used.tolist())])
        self.control_rate = declare(self, spec['control_rate'])
        self.trigger = declare(self, spec['control_trigger'])
        self._last_event_tick: Optional[int] = None   # ns, the latest estimate-driven step
        goal = per_joint_or_default(declare(self, spec['goal_position'], list(goal_default)), n,
                                    PUMA_GOAL)
        self.goal: Optional[np.ndarray] = None
        if goal:
            self.goal = per_joint(goal, arm.joint_names, 'goal_position')
        # the start-up move runs once: configured again, the controller holds where it finds
        # the arm (its last position is the operator's, not the start's)
        start_goal = None if self.configured_once else self.goal
        self.move_start = declare(self, spec['move_start'])
        self.move_duration = declare(self, spec['move_duration'])
        self.sample_period = declare_shared(self, 'sample_period')  # s
        # Hz at which commands change: the timer's, or the estimates' (one step per sample)
        self.loop_rate = (self.control_rate if self.trigger == 'timer'
                          else 1.0 / self.sample_period)
        sigma = math.radians(declare_shared(self, 'position_noise_stddev_deg'))  # rad
        self.sigma = sigma
        settings = WatchdogSettings(
            input_timeout=declare(self, spec['input_timeout']),
            on_stale_estimate=declare(self, spec['on_stale_estimate']),
            hold_timeout=declare(self, spec['hold_timeout']),
            max_effort_rate=declare(self, spec['max_effort_rate'],
                                    (DEFAULT_EFFORT_RATE * arm.effort_limit).tolist()),
            stuck_timeout=declare(self, spec['stuck_timeout']), noise_stddev=sigma,
            hold_gain_scale=declare(self, spec['hold_gain_scale']),
            hold_lead=hold_lead(self.loop_rate, declare(self, spec['hold_compensation'])),
            disturbance_feedforward=declare(self, spec['disturbance_feedforward']),
            **{k: declare(self, spec[k]) for k in RUNAWAY_KEYS})
        self.max_loop_delay = declare_shared(self, 'max_loop_delay')  # s
        self._settings = settings
        if settings.input_timeout <= self.sample_period:
            raise ParamError(f'parameter input_timeout: {settings.input_timeout:g} s is not '
                             f'longer than one sample_period ({self.sample_period:.4g} s)')
        fallback = per_joint_or_default(declare(
            self, spec['fallback_gains'], FilteredDifferentiator(arm).default_gains().tolist()),
            n, PUMA_GAINS)
        # the fallback filter's gains, checked once; its noise is what K_d sees on a stale estimate
        self._fallback = FilteredDifferentiator(arm, fallback, period=self.sample_period)
        self.fallback_gains = self._fallback.gains
        if self.goal is not None:
            check_within_limits('goal_position', arm, self.goal)
        self._check_gains(self.controller)
        guards = declare_guards(self, arm, sigma)
        self.trajectory_kind = declare(self, spec['trajectory'])
        harmonics = declare(self, spec['excitation_harmonics'])
        try:
            coefficients = excitation_coefficients(
                declare(self, spec['excitation_coefficients']), n, harmonics)
        except ExcitationError as exc:
            raise ParamError(f'parameter {exc}') from None
        self.excitation = ExcitationSettings(
            base_frequency=declare(self, spec['excitation_base_frequency']),
            harmonics=harmonics, amplitude=declare(self, spec['excitation_amplitude']),
            seed=declare(self, spec['excitation_seed']),
            blend=declare(self, spec['excitation_blend']),
            limit_share=declare(self, spec['excitation_limit_share']),
            coefficients=coefficients)
        factory = (self._excitation if self.trajectory_kind == 'excitation'
                   and not self.configured_once else None)
        self.allow_partial = declare(self, spec['allow_partial_joints_goal'])
        self.supervisor = Supervisor(arm, self.controller, start_goal, self.move_start,
                                     self.move_duration, settings, self.fallback_gains,
                                     guards, self.sample_period, trajectory_factory=factory,
                                     goal_effort_share=declare(self, spec['goal_effort_share']))
        self.goals: Counter = Counter()   # goals accepted and refused
        self.last_refusal = ''   # the latest refusal's line
        self._est = JointStateValidator(arm.joint_names, MAX_BACKWARD)
        self.sources = SourceTracker(arm.joint_names)
        self.rejected: Counter = Counter()
        # the loop's delay, measured at each tick: the age of the sample and of the estimate it
        # uses (tick time less their stamps), reported per /diagnostics window
        self._stamps = [None, None]   # s: the latest sample's and estimate's stamps
        self._settled = [None, None]
        self._ages: tuple = ([], [])
        self._logged = 0   # transitions of the supervisor already logged

        self.pub_cmd = self.create_publisher(
            Float64MultiArray, 'effort_controller/commands', stream_qos())
        self.pub_des = self.create_publisher(JointState, 'desired_joint_states', QOS_DEPTH)
        # the streams raw, read and written by the package's CDR code: no message objects
        self.sub_js = raw_subscription(self, JointState, 'joint_states', self._on_joint_state,
                                       stream_qos(), self._unreadable, with_info=True)
        self.sub_est = None
        if not self.estimates_in_memory:
            self.sub_est = raw_subscription(self, JointState, 'joint_states_estimated',
                                            self._on_estimate, stream_qos(), self._unreadable)
        self.srv_reset = self.create_service(Trigger, '~/reset', self._on_reset)
        self.sub_goal = self.create_subscription(JointTrajectory, '~/joint_trajectory',
                                                 self._on_trajectory, QOS_DEPTH)
        timer_period = 1.0 / self.control_rate  # seconds
        self.lockstep = declare(self, spec['lockstep'])
        if self.lockstep and self.trigger != 'timer':
            # the lockstep arm stops its clock at the ticks of control_rate: they are the steps
            self.get_logger().info('lockstep: a control step at each tick of the clock at '
                                   f'{self.control_rate:g} Hz (control_trigger {self.trigger} '
                                   'is for wall-clock runs)')
            self.trigger = 'timer'
            self.loop_rate = self.control_rate
        if self.lockstep:
            self._first_sample = None   # s, of this configuration's first sample
            self._from_first_sample = self._clock_ns is None
        elif self.trigger == 'estimate':
            # the timer steps only while no estimate drives the loop (holds, stale inputs)
            self.timer = self.create_timer(timer_period, self._on_quiet_tick)
        else:
            self.timer = self.create_timer(timer_period, self._on_tick)
        graph_period = 0.1  # seconds between checks of the effort topic's publishers
        self.graph_timer = self.create_timer(graph_period, self._check_publishers)
        self.health = Health(self, self.loop_rate, self._health)
        self.get_logger().info(
            f'URDF from {self.urdf_from}: joints {", ".join(arm.joint_names)}; '
            + ('the water in the model; ' if arm.water is not None else '')
            + f'kp {self.controller.kp.tolist()}'
            f', kd {self.controller.kd.tolist()}, '
            + (f'{self.control_rate:g} Hz' if self.trigger == 'timer'
               else 'a step on each estimate'))

    def _excitation(self, q_start: np.ndarray, t0: float):
        try:
            traj = excitation(self.arm, q_start, t0, self.excitation)
        except ExcitationError as exc:
            self.get_logger().error(f'trajectory excitation: {exc}; holding the start position')
            return QuinticTrajectory(q_start, q_start, t0, self.move_duration)
        self.get_logger().info(
            f'excitation: {traj.harmonics} harmonics of {traj.base_frequency:g} Hz, scaled by '
            f'{traj.scale:.3g} into the limits, from {t0:.3f} s')
        return traj

    # -- parameters ----------------------------------------------------------------------------
    def _gains_after(self, params) -> ComputedTorqueController:
        kp, kd = self.controller.kp, self.controller.kd
        for p in params:
            if p.name == 'kp':
                kp = list(p.value or [])
            elif p.name == 'kd':
                kd = list(p.value or [])
        return ComputedTorqueController(self.arm, kp, kd, self.controller.max_disturbance)

    def _check_gains(self, controller: ComputedTorqueController) -> None:
        check_pd_gains(self.arm, controller.kp, controller.kd, self.loop_rate)
        check_estimate_noise(self.arm, self._fallback, controller.kd, self.sigma,
                             self.sample_period)
        # the loops this node closes on its own filtered differentiation, on its timer (at
        # control_rate whatever the trigger): holding (at hold_gain_scale) and, with
        # on_stale_estimate continue, tracking on it
        s = self._settings   # the supervisor's own (it is built after the first check)
        loops = [('holding on the fallback filtered_diff', s.hold_gain_scale)]
        if s.on_stale_estimate == 'continue':
            loops.append(('tracking on the fallback filtered_diff', 1.0))
        for what, scale in loops:
            check_delay_margin(f'{what} (gains {self.fallback_gains.tolist()})', self.arm,
                               controller.kp * scale, controller.kd * scale, 'filtered_diff',
                               self.fallback_gains, self.sample_period, self.control_rate,
                               self.sigma, self.max_loop_delay)
        if self.max_loop_delay > 0.0:
            # an input is used until it is input_timeout old: the loop must take that delay.
            # The observer's estimator is not known here; the fallback filtered_diff at full
            # gains lags more than the observer at the same gain, and the observer node holds
            # its own loop to 2 x max_loop_delay
            check_input_timeout(f'tracking on the fallback filtered_diff (gains '
                                f'{self.fallback_gains.tolist()})', self.arm, controller.kp,
                                controller.kd, 'filtered_diff', self.fallback_gains,
                                self.sample_period, self.control_rate, self.sigma,
                                s.input_timeout)

    def _check_parameters(self, params) -> SetParametersResult:
        if self._configuring or self.supervisor is None:
            # configure's own, or set for the next configure: checked there
            return SetParametersResult(successful=True)
        own = [p.name for p in params if p.name in TUNABLE]
        if own and not self.active:
            return SetParametersResult(successful=False, reason=(
                f'{", ".join(own)}: the controller is {self.state_label}; parameters are '
                'taken in the active state'))
        try:
            if any(p.name in ('kp', 'kd') for p in params):
                self._check_gains(self._gains_after(params))
            for p in params:
                if p.name == 'goal_position':
                    # last: the move starts once every other value is taken
                    self._goal_position(p.value)
        except (ValueError, TypeError) as exc:  # ModelError, GoalError are ValueErrors
            return SetParametersResult(successful=False, reason=str(exc).splitlines()[0])
        return SetParametersResult(successful=True)

    def _goal_position(self, value) -> None:
        """Start a move to a goal_position set while running; raise ValueError to refuse it."""
        n = self.arm.nv
        values = list(value or [])
        q = per_joint(values * n if len(values) == 1 else values, self.arm.joint_names,
                      'goal_position')
        try:
            check_within_limits('goal_position', self.arm, q)
            what = self.supervisor.submit_position(ns_to_seconds(now_ns(self)), q)
        except GoalError as exc:
            self._refuse_goal(f'goal_position: {exc}')
            raise
        except ValueError as exc:
            self._refuse_goal(str(exc))
            raise
        self.goals['accepted'] += 1
        self.get_logger().info(f'goal_position {q.tolist()}: {what}')

    def _apply_parameters(self, params) -> None:
        if self._configuring or self.supervisor is None:
            return
        for p in params:
            if p.name == 'allow_partial_joints_goal':
                self.allow_partial = p.value
        if any(p.name in ('kp', 'kd') for p in params):
            self.controller = self._gains_after(params)
            self.supervisor.controller = self.controller
            self.get_logger().info(f'kp now {self.controller.kp.tolist()}, '
                                   f'kd {self.controller.kd.tolist()}')

    # -- messages ------------------------------------------------------------------------------
    def _on_joint_state(self, msg: ReceivedJointState, info: dict) -> None:
        t = ns_to_seconds(now_ns(self))
        if self.lockstep:
            t = stamp_to_seconds(msg.header.stamp)   # received when it was sampled
        doubled = self.sources.update(t, info.get('publication_sequence_number'), msg.name)
        if doubled:
            self._reject('joint_states_two_sources',
                         f'joint {", ".join(doubled)} published by more than one source')
        sup = self.supervisor
        stamp = stamp_to_seconds(msg.header.stamp)
        if sup.on_measurement(t, stamp, msg.name, msg.position, t):
            self._stamps[0] = stamp
            if self.lockstep:
                self._settle(0, stamp)
            pending = self._pending_estimate
            if pending is not None and stamp_to_seconds(pending.header.stamp) <= stamp:
                self._pending_estimate = None
                self._on_estimate(pending)
        else:
            reason, _, detail = sup.measure.last_rejection.partition(' ')
            self._reject('joint_states_' + reason, detail.strip('()'))
            if self.lockstep:
                self._settle(0, stamp)   # refused, but the tick need not wait for it
        while self._early and stamp_to_seconds(self._early[0].header.stamp) <= stamp:
            self._on_estimate(self._early.popleft())

    def take_estimates_in_memory(self) -> Callable[[bytes], None]:
        """
        Take the estimates from a callable instead of the topic; return that callable.

        For an observer in this process on the same single-threaded executor: it hands each
        estimate's serialized message over as it publishes it, and the command follows at
        once, without a middleware hop and an executor wake-up between (or, when this node has
        not taken that sample's joint_states yet, as soon as it has). The subscription to
        joint_states_estimated is removed (now and at every later configure).
        """
        self.estimates_in_memory = True
        if self.sub_est is not None:
            self.destroy_subscription(self.sub_est)
            subs = self._own.get('subscriptions', [])
            if self.sub_est in subs:
                subs.remove(self.sub_est)   # destroyed already: not again at cleanup
            self.sub_est = None
        return self._on_estimate_bytes

    def _on_estimate_bytes(self, raw: bytes) -> None:
        if self.supervisor is None:
            return   # unconfigured: as the topic's subscription, which exists from configure
        msg = read_joint_state(raw)
        if msg is None:
            self._unreadable('joint_states_estimated')
            return
        latest = self._stamps[0]
        if latest is None or stamp_to_seconds(msg.header.stamp) > latest:
            # handed over inside the observer's callback for a sample whose joint_states this
            # node has not taken yet: the step waits for it, so that q and v are of one sample
            self._pending_estimate = msg
            return
        self._on_estimate(msg)

    def _settle(self, which: int, stamp: float) -> None:
        # lockstep: the sample's measurement (0) or estimate (1) is taken or refused
        if self._settled[which] is None or stamp > self._settled[which]:
            self._settled[which] = stamp
        if which == 0 and self._first_sample is None:
            self._first_sample = stamp
        self._run_due_ticks()

    def _on_refused_sample(self, msg: Header) -> None:
        # lockstep: the observer refused this sample, no estimate of it comes
        if self.supervisor is not None:
            self._settle(1, stamp_to_seconds(msg.stamp))

    def _on_estimate(self, msg: ReceivedJointState) -> None:
        if self.lockstep and (self._settled[0] is None or
                              stamp_to_seconds(msg.header.stamp) > self._settled[0]):
            # lockstep: the estimate before its sample's joint_states (two topics, no order
            # between them): taken once that sample is, so that a run is the same whichever
            # comes first (the first estimate starts the move from the measured position)
            self._early.append(msg)
            return
        verdict = self._est.check(stamp_to_seconds(msg.header.stamp), msg.name, msg.velocity)
        if not verdict.ok:
            self._reject('estimate_' + verdict.reason, verdict.detail)
            if self.lockstep:
                self._settle(1, stamp_to_seconds(msg.header.stamp))
            return
        stamp = stamp_to_seconds(msg.header.stamp)
        latest = self._stamps[0]
        if latest is not None and stamp < latest - self.supervisor.s.input_timeout:
            # the estimate of a sample long superseded (delivered late, or replayed): it must
            # not count as fresh, nor start a re-plan from a stale velocity
            self._reject('estimate_stale', f'its sample is {latest - stamp:.3f} s older than '
                         'the latest joint_states')
            return
        d = None
        if self.supervisor.s.disturbance_feedforward:
            d = self._disturbance(msg)
        t_ns = now_ns(self)
        self.supervisor.on_estimate(stamp if self.lockstep else ns_to_seconds(t_ns),
                                    verdict.q, d)
        self._stamps[1] = stamp
        if self.lockstep:
            self._settle(1, stamp)
        elif self.trigger == 'estimate':
            self._last_event_tick = t_ns
            self._on_tick(t_ns)
        self._log_transitions()

    def _on_quiet_tick(self) -> None:
        t_ns = now_ns(self)
        last = self._last_event_tick
        if last is not None and t_ns - last < 1.5e9 * self.sample_period:
            return   # the estimates drive the loop
        if self._on_tick(t_ns):
            self.quiet_steps += 1

    def _disturbance(self, msg: ReceivedJointState) -> Optional[np.ndarray]:
        """Return the estimate's effort field (d^, N m) in joint order, or None, counted."""
        if len(msg.effort) == 0:
            # an estimator without a disturbance state: eq. (6) alone, said once
            if not self.rejected['disturbance_missing']:
                self.get_logger().warn('disturbance_feedforward: joint_states_estimated has '
                                       'no effort (is the estimator model_kf?); eq. (6) alone')
            self.rejected['disturbance_missing'] += 1
            return None
        d = self._est.in_model_order(msg.name, msg.effort)
        if d is None:
            self._reject('disturbance_length', f'{len(msg.effort)} efforts for '
                         f'{len(msg.name)} names')
            return None
        if not np.isfinite(d).all():
            self._reject('disturbance_non_finite', 'an effort of joint_states_estimated is '
                         'not finite')
            return None
        over = np.abs(d) > self.controller.max_disturbance
        if over.any():
            # finite but beyond the cap: limited (by the controller), and counted
            self._reject('disturbance_capped', ', '.join(
                f'{self.arm.joint_names[j]} {d[j]:.4g} N m' for j in np.flatnonzero(over)))
        return d

    def _unreadable(self, topic: str) -> None:
        self._reject(f'{topic.strip("/").replace("/", "_")}_unreadable',
                     'bytes no CDR reader takes')

    def _reject(self, reason: str, detail: str) -> None:
        self.rejected[reason] += 1
        self.get_logger().warn(f'{reason} ({detail}); {sum(self.rejected.values())} rejected '
                               f'so far', throttle_duration_sec=1.0)

    def _log_transitions(self) -> None:
        sup = self.supervisor
        for note in sup.notes:
            self._refuse_goal(note)
        sup.notes.clear()
        for _, old, new, why in sup.log[self._logged:]:
            text = f'{old} -> {new}: {why}'
            # one call site per severity: rclpy refuses a site whose severity changes
            if new == 'fault':
                self.get_logger().error(text + '; call ~/reset (std_srvs/Trigger) to resume')
            elif new in ('braking', 'damped'):
                self.get_logger().error(text)
            elif new in ('holding', 'degraded'):
                self.get_logger().warn(text)
            else:
                self.get_logger().info(text)
        self._logged = len(sup.log)

    def _check_publishers(self) -> None:
        if not self.active and self._stopping is None:
            return   # not commanding: another controller may drive the arm
        count = self.count_publishers(self.pub_cmd.topic_name)
        sup = self.supervisor
        if count > 1 and not sup.external_hold:
            sup.external_hold = f'{count} publishers on {self.pub_cmd.topic_name}'
            self.rejected['second_controller'] += 1
            self.get_logger().error(f'{sup.external_hold}: another controller drives this arm; '
                                    'holding until it is gone')
        elif count <= 1 and sup.external_hold:
            self.get_logger().info(f'{self.pub_cmd.topic_name}: the other publisher is gone')
            sup.external_hold = ''

    def _on_trajectory(self, msg: JointTrajectory) -> None:
        if not self.active:
            self._refuse_goal(f'joint_trajectory: the controller is {self.state_label}; '
                              'goals are taken in the active state')
            return
        t = ns_to_seconds(now_ns(self))
        stamp = stamp_to_seconds(msg.header.stamp)
        start = stamp if stamp > 0.0 else None   # zero: now
        try:
            if msg.points:
                goal = parse_goal(self.arm.joint_names, list(msg.joint_names), [
                    (p.positions, p.velocities, p.accelerations,
                     p.time_from_start.sec + 1e-9 * p.time_from_start.nanosec)
                    for p in msg.points], self.allow_partial)
                what = self.supervisor.submit(t, goal, start)
                text = (f'{len(msg.points)} points over {goal.duration:.3f} s of '
                        f'{", ".join(msg.joint_names)}: {what}')
            else:
                what = self.supervisor.submit(t, None, start)
                text = f'empty: a stop, {what}'
        except GoalError as exc:
            self._refuse_goal(f'joint_trajectory: {exc}')
            return
        self.goals['accepted'] += 1
        self.get_logger().info(f'joint_trajectory accepted ({text})')

    def _refuse_goal(self, why: str) -> None:
        self.goals['refused'] += 1
        self.last_refusal = why
        self.get_logger().warn(f'{why}: refused ({self.goals["refused"]} so far)')

    def _on_reset(self, request, response):
        if not self.active:
            response.success = False
            response.message = f'the controller is {self.state_label}: ~/reset is for the ' \
                'active state'
            return response
        done, message = self.supervisor.reset(ns_to_seconds(now_ns(self)))
        self._log_transitions()
        response.success, response.message = done, message
        self.get_logger().info(f'~/reset: {message}')
        return response

    def _on_clock(self, msg: ClockMsg) -> None:
        self._clock_ns = max(self._clock_ns or 0, stamp_to_ns(msg.clock))
        self._run_due_ticks()

    def _inputs_of(self, tick_ns: int) -> bool:
        """Return whether the sample due at a lockstep tick and its estimate are here."""
        ts = self.sample_period
        due = math.floor(tick_ns * 1e-9 / ts + 1e-6) * ts     # s, the latest sample at the tick
        if self._settled[0] is None:
            if self._from_first_sample:
                # no sample is due before the first one, one period after the origin
                return due < LOCKSTEP_ORIGIN_NS * 1e-9 + 0.5 * ts
            # configured on a running arm: ticks wait for nothing until a sample is taken
            return True
        if due < self._first_sample - 1e-9:
            return True
        return all(s is not None and s >= due - 1e-9 for s in self._settled)

    def _run_due_ticks(self) -> None:
        if self._clock_ns is None:
            return
        period = 1e9 / self.control_rate
        if self._next_tick is None:
            self._next_tick = int(round(math.ceil(self._clock_ns / period - 1e-9) * period))
        while self._next_tick <= self._clock_ns and self._inputs_of(self._next_tick):
            tick = self._next_tick
            commanded = self._on_tick(tick)
            self.pub_ack.publish(Header(stamp=ns_to_stamp(tick),
                                        frame_id='commanded' if commanded else 'idle'))
            self._next_tick = int(round((round(tick / period) + 1) * period))

    def _on_tick(self, t_ns: Optional[int] = None) -> bool:
        """Run one control tick at ``t_ns`` (default now); return whether it commanded."""
        t_ns = now_ns(self) if t_ns is None else t_ns
        if self.supervisor is None or (not self.active
                                       and not self._inactive_tick(ns_to_seconds(t_ns))):
            return False
        try:
            with np.errstate(over='ignore', invalid='ignore'):  # a non-finite tau is refused
                cmd = self.supervisor.tick(ns_to_seconds(t_ns))
        except NonFiniteEffort as exc:
            self.rejected['non_finite_effort'] += 1
            self.get_logger().error(f'{exc}: not sent ({self.rejected["non_finite_effort"]} '
                                    'so far)', throttle_duration_sec=1.0)
            return False
        finally:
            self._log_transitions()
        t_tick = ns_to_seconds(t_ns)
        for ages, stamp in zip(self._ages, self._stamps):
            if stamp is not None:
                ages.append(t_tick - stamp)
        if cmd is None:
            return False  # not started, or a latched fault: nothing is commanded
        self.pub_cmd.publish(encode_float64_multi_array(cmd.tau))
        # stamped at the time qd is for (later than now by the hold compensation's lead)
        self.pub_des.publish(encode_joint_state(t_ns + int(round(cmd.lead * 1e9)),
                                                self.arm.joint_names, cmd.qd, cmd.vd, cmd.ff))
        self.published += 1
        self.health.tick()
        return True

    def _health(self):
        sup = self.supervisor
        t = ns_to_seconds(now_ns(self))
        age = {name: f'{t - t_in:.3f}' if t_in is not None else 'never'
               for name, t_in in (('joint_states_age_s', sup.t_meas),
                                  ('estimate_age_s', sup.t_est))}
        values = dict(age, mode=sup.mode, commands=self.published, quiet_steps=self.quiet_steps,
                      rejected=dict(self.rejected), transitions=dict(sup.transitions),
                      runaway_trips=sup.trips, goals_accepted=self.goals['accepted'],
                      goals_refused=self.goals['refused'],
                      last_goal_refusal=self.last_refusal or 'none',
                      lifecycle=self.state_label)
        for name, ages in zip(('sample_age', 'estimate_age'), self._ages):
            if ages:
                p50, p99 = np.percentile(ages, [50.0, 99.0]) * 1e3
                values[f'{name}_ms'] = f'p50 {p50:.1f} p99 {p99:.1f} max {max(ages) * 1e3:.1f}'
            ages.clear()
        if not self.active:
            return OK, (f'{self.state_label}, bringing the arm to rest' if self._stopping
                        else f'{self.state_label}: no commands'), values
        if sup.mode in HOLD_MODES:
            return ERROR, f'{sup.mode}: {sup.reason}', values
        if sup.mode == 'degraded' or self.rejected:
            return WARN, sup.reason if sup.mode == 'degraded' else 'rejections', values
        return OK, sup.mode, values

    @property
    def q(self) -> Optional[np.ndarray]:
        """Return the latest accepted measurement (rad), None before the first."""
        return self.supervisor.q

    @property
    def trajectory(self):
        """Return the desired trajectory in force (a QuinticTrajectory), None before the start."""
        return self.supervisor.trajectory

    def destroy_node(self):
        """Log what was sent and rejected, then destroy the node."""
        sup = self.supervisor
        if sup is None:   # never configured, or cleaned up
            log_final(self, f'sent {self.published} commands; {self.state_label}')
            return super().destroy_node()
        log_final(self, f'sent {self.published} commands ({self.quiet_steps} on the quiet timer); '
                  f'rejected {dict(self.rejected) or 0}; '
                  f'watchdog {dict(sup.transitions) or 0}, mode {sup.mode}; '
                  f'{self.health.closing()}')
        return super().destroy_node()


def main(args=None) -> int:
    """Run the controller node; ``args`` is the command line without the program name."""
    return run_node(PROG, ControllerNode, SUMMARY, PARAMS, args)


if __name__ == '__main__':
    import sys
    sys.exit(main())
