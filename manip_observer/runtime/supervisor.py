"""
The controller's watchdog: what eq. (6) is fed, and whether it commands at all (no ROS).

Modes, and what moves between them (``t`` is the controller's clock, inputs are aged by their
receipt time):

- ``waiting``: no estimate yet; nothing is commanded (the arm holds itself).
- ``tracking``: measurement and estimate fresh; eq. (6) on the desired trajectory.
- ``degraded`` (``on_stale_estimate: continue``) / ``holding`` (``hold``, the default): the
  estimate is older than ``input_timeout`` but the measurements are fresh; the velocity comes
  from the controller's own filtered differentiation of the measurements. Holding replaces
  the trajectory by a smooth stop from the desired state (velocity and acceleration
  continuous: the torque does not step by K_d q'), and the arm is brought to rest there.
  A second controller on the effort topic also holds.
- ``braking``: the measurements are older than ``input_timeout`` (or the sensor is stuck):
  eq. (6) on the state propagated through the model under the commands sent, towards a stop,
  for at most ``hold_timeout`` s; then
- ``fault``: nothing is commanded until :meth:`Supervisor.reset` (the arm's own command
  time-out then holds it).
- ``damped`` (the runaway guard): the loop ran away while tracking, i.e. ``runaway_saturation``
  commands at an effort limit within ``runaway_window`` s, or the envelope of eq. (6)'s
  feedback torque growing by ``runaway_growth`` from window to window, twice, past
  ``runaway_floor`` of the effort limit. Eq. (6) then runs at ``hold_gain_scale`` gains
  towards a smooth stop; should it run away there too, braking follows. After
  ``runaway_calm`` s without either sign the move is re-planned and tracked again at the
  reduced gains; the ``runaway_trips``-th trip latches the fault.
When fresh data returns, the move is re-planned from the arm's state (q, v, 0) to the goal,
time-scaled to the URDF velocity limits and half the effort limits. Every command's change
is limited to ``max_effort_rate``.

Goals given while the arm runs (:meth:`Supervisor.submit`: a joint trajectory, a position, or
none for a stop) replace the trajectory from its desired state at their start time, checked
against the limits by :mod:`manip_observer.core.goals`; they are taken while the controller
follows the user's move (tracking or degraded), and refused while it waits for its first
estimate or holds the arm. The goal of the re-plans is where the latest goal ends.
"""

from collections import Counter, deque
from dataclasses import dataclass, replace
from typing import Callable, List, Optional, Sequence, Tuple

import numpy as np

from .pipeline import EstimationPipeline, Guards
from ..core.controller import ComputedTorqueController, eq6_inputs, limit_effort, max_extrapolation
from ..core.goals import check_goal, GoalError, JointGoal, Limits, rest_goal
from ..core.model import ArmModel, per_joint
from ..core.monitors import StuckDetector
from ..core.safety import acceleration_limit
from ..core.sensor import NOMINAL_NOISE_STDDEV_DEG
from ..core.trajectory import QuinticTrajectory, stopping, time_scaled
from ..estimators import NOMINAL_PERIOD

MODES = ('waiting', 'tracking', 'degraded', 'holding', 'braking', 'fault', 'damped')


#: modes in which the controller is holding the arm rather than following the user's move
HOLD_MODES = ('holding', 'braking', 'fault', 'damped')
#: a command within this share of an effort limit counts as at the limit
SATURATION_SHARE = 0.99
ON_STALE = ('hold', 'continue')


#: 1/s: the default max_effort_rate is this many effort limits per second
DEFAULT_EFFORT_RATE = 50.0


#: the share of the URDF effort limits a goal's feed-forward may take (the rest is feedback's)
GOAL_EFFORT_SHARE = 0.8
#: modes in which goals are taken
GOAL_MODES = ('tracking', 'degraded')


#: s, a longer gap between measurements restarts the fallback filter
FALLBACK_MAX_GAP = 0.25


#: the model's state is propagated in steps no longer than this while braking (s)
_PROPAGATION_STEP = 1e-3


@dataclass
class WatchdogSettings:
    """The watchdog's parameters (the node's ``input_timeout`` and friends)."""

    input_timeout: float = 0.05           # s
    on_stale_estimate: str = 'hold'       # 'hold' | 'continue'
    hold_timeout: float = 0.2             # s of braking before the fault latches
    max_effort_rate: Optional[Sequence[float]] = None  # N m/s; None: 50 x effort limit
    stuck_timeout: float = 0.5            # s; 0 disables the stuck-sensor check
    noise_stddev: float = np.radians(NOMINAL_NOISE_STDDEV_DEG)  # rad, the sensor's sigma
    min_stop_duration: float = 0.25       # s, the shortest stop
    hold_gain_scale: float = 0.5          # K_p and K_d scale while holding or braking
    # s: eq. (6) is evaluated this far ahead, on the measurement and velocity extrapolated to
    # then (controller.hold_lead: half a control period with hold_compensation); 0: off
    hold_lead: float = 0.0
    # cancel the estimator's model error torque d^ (the estimate's effort field, model_kf)
    # while tracking on fresh estimates; never while holding, braking or degraded
    disturbance_feedforward: bool = False
    # the runaway guard (see the module's docstring); 0 saturated commands disables it
    runaway_saturation: int = 10          # commands at an effort limit within the window
    runaway_window: float = 0.25          # s
    runaway_growth: float = 1.25          # envelope ratio of one window to the one before
    runaway_floor: float = 0.1            # of the effort limit: smaller envelopes are calm
    runaway_calm: float = 2.0             # s without a sign before tracking again
    runaway_trips: int = 3                # the trip that latches the fault


@dataclass
class Command:
    """What one control tick sends: the limited effort and the desired state."""

    tau: np.ndarray     # N m
    qd: np.ndarray      # rad
    vd: np.ndarray      # rad/s
    ff: np.ndarray      # N m, the feed-forward part
    lead: float = 0.0   # s, how far after the tick qd and vd are (hold compensation)


class RunawayGuard:
    """
    The signs of a loop running away, from the commands it sends.

    Two signs: ``runaway_saturation`` commands at an effort limit (within
    :data:`SATURATION_SHARE`) within ``runaway_window`` s, or the peak of the feedback torque
    (the command less its feed-forward) growing by ``runaway_growth`` from one window to the
    next twice in a row, past ``runaway_floor`` of the effort limit.
    """

    def __init__(self, effort_limit: np.ndarray, settings: WatchdogSettings):
        """
        Create the guard.

        :param effort_limit: N m per joint (0 or inf: none)
        :param settings: the ``runaway_*`` fields
        """
        limit = np.asarray(effort_limit, dtype=float)
        self.limit = np.where(np.isfinite(limit) & (limit > 0), limit, np.inf)
        self._at_limit = SATURATION_SHARE * self.limit   # N m: a command this large is at it
        self.s = settings
        self.saturated: deque = deque()   # s, the times of commands at a limit
        self.clear()

    def clear(self) -> None:
        """Forget the windows seen so far (after a re-plan or a reset)."""
        self.saturated = deque()
        self._window_start: Optional[float] = None
        self._peak = np.zeros_like(self.limit)
        self._previous: Optional[np.ndarray] = None
        self._rises = 0

    def update(self, t: float, tau: np.ndarray, feedback: np.ndarray) -> str:
        """
        Take one command; return what is running away ('' when nothing).

        :param t: s, the tick
        :param tau: N m, the command sent
        :param feedback: N m, its feedback part (tau less the feed-forward)
        """
        s = self.s
        if s.runaway_saturation <= 0:
            return ''
        if np.any(np.abs(tau) >= self._at_limit):
            self.saturated.append(t)
        while self.saturated and self.saturated[0] < t - s.runaway_window:
            self.saturated.popleft()
        if len(self.saturated) >= s.runaway_saturation:
            self.saturated.clear()
            return (f'{s.runaway_saturation} commands at an effort limit within '
                    f'{s.runaway_window:g} s')
        if self._window_start is None:
            self._window_start = t
        if t - self._window_start >= s.runaway_window:
            peak, prev = self._peak, self._previous
            big = peak > s.runaway_floor * self.limit
            rising = prev is not None and bool(np.any(big & (peak > s.runaway_growth * prev)))
            self._rises = self._rises + 1 if rising else 0
            self._previous, self._peak, self._window_start = peak, np.zeros_like(peak), t
            if self._rises >= 2:
                self._rises = 0
                j = int(np.argmax(peak / self.limit))
                return (f'feedback torque growing ({prev[j]:.3g} -> {peak[j]:.3g} N m on joint '
                        f'{j} over {s.runaway_window:g} s windows)')
        self._peak = np.maximum(self._peak, np.abs(feedback))
        return ''


class Supervisor:
    """Feed eq. (6) with fresh inputs, hold or brake on stale ones, latch a fault."""

    def __init__(self, arm: ArmModel, controller: ComputedTorqueController,
                 goal: Optional[np.ndarray], move_start: float, move_duration: float,
                 settings: Optional[WatchdogSettings] = None,
                 fallback_gains: Optional[Sequence[float]] = None,
                 guards: Optional[Guards] = None, period: float = NOMINAL_PERIOD,
                 trajectory_factory: Optional[Callable] = None,
                 goal_effort_share: float = GOAL_EFFORT_SHARE):
        """
        Create the watchdog.

        :param arm: the model (limits, forward dynamics of the braking state)
        :param controller: eq. (6)
        :param goal: rad per joint, the end of the move; None: hold the first position
        :param move_start: s after the first estimate at which the move starts
        :param move_duration: s, the move's duration (also the shortest re-plan)
        :param settings: the watchdog's parameters
        :param fallback_gains: 1/s, a of the controller's own filtered differentiation
        :param guards: the measurement checks (limits, outlier gate, stamps) of the
            controller's own estimation pipeline; its stuck-sensor check is the watchdog's
        :param period: s, the sample interval the fallback gains are checked at
        :param trajectory_factory: ``f(q_start, t0)`` giving the trajectory to run from the
            first estimate on (e.g. the excitation); default the quintic move to ``goal``. A
            re-plan (a reset, fresh inputs after a stop) goes to ``goal`` (None: holds)
        :param goal_effort_share: the share of the effort limits a submitted goal may need
        """
        self.arm = arm.fork()
        self.controller = controller
        self.s = s = settings or WatchdogSettings()
        if s.on_stale_estimate not in ON_STALE:
            raise ValueError(f'on_stale_estimate: {s.on_stale_estimate!r} is not one of '
                             f'{", ".join(ON_STALE)}')
        self.goal = None if goal is None else np.asarray(goal, dtype=float)
        self.move_start = float(move_start)
        self.move_duration = float(move_duration)
        self.trajectory_factory = trajectory_factory
        limit = np.where(arm.effort_limit > 0, arm.effort_limit, np.inf)
        rate = DEFAULT_EFFORT_RATE * limit if s.max_effort_rate is None else \
            per_joint(s.max_effort_rate, arm.joint_names, 'max_effort_rate')
        self.max_effort_rate = np.where(np.isfinite(rate) & (rate > 0), rate, np.inf)
        self.v_max = np.where(np.isfinite(arm.velocity_limit) & (arm.velocity_limit > 0),
                              arm.velocity_limit, 2.0)
        self.a_max = acceleration_limit(arm)
        # the measurements go through the package's one validation path, whose kinematic
        # estimate is the fallback velocity
        guards = replace(guards or Guards(noise_stddev=s.noise_stddev), stuck_timeout=0.0)
        self.measure = EstimationPipeline(arm, 'filtered_diff', fallback_gains,
                                          max_gap=FALLBACK_MAX_GAP, period=period,
                                          guards=guards)
        self.v_fallback = np.zeros(arm.nv)
        self.stuck = StuckDetector(arm, s.stuck_timeout, still_band=max(6 * s.noise_stddev,
                                                                        2e-3))
        self.mode = 'waiting'
        self.reason = ''
        self.transitions: Counter = Counter()
        self.log: List[Tuple[float, str, str, str]] = []   # (t, from, to, why)
        self.trajectory: Optional[QuinticTrajectory] = None
        self.q: Optional[np.ndarray] = None       # rad, latest measurement
        self.v_est: Optional[np.ndarray] = None   # rad/s, latest estimate
        self.d_est: Optional[np.ndarray] = None   # N m, its model error torque (model_kf)
        self.t_meas: Optional[float] = None       # s, receipt of the latest measurement
        self.t_est: Optional[float] = None
        self.tau_prev: Optional[np.ndarray] = None
        self.t_prev: Optional[float] = None
        self.external_hold = ''                   # why something outside holds the arm
        self._brake_start = 0.0
        self._shadow: Optional[Tuple[np.ndarray, np.ndarray]] = None
        self._v_used: Optional[np.ndarray] = None
        self._hold: tuple = (None, None)   # (controller, its scaled copy for the hold modes)
        self._max_span = max_extrapolation(s.hold_lead, period)   # s, hold compensation's
        self.goal_limits = Limits.of(arm, goal_effort_share)
        self.pending: Optional[Tuple[float, Optional[JointGoal]]] = None   # (start s, goal)
        self.notes: List[str] = []   # goals dropped at their start (for the node's log)
        self.runaway = RunawayGuard(arm.effort_limit, s)
        self.trips = 0            # runaway trips since the start (or the last reset)
        self._calm_since = 0.0    # s, the last sign of a runaway while damped

    # -- inputs --------------------------------------------------------------------------------
    def on_measurement(self, t: float, stamp: float, names: Sequence[str],
                       positions: Sequence[float], received: Optional[float] = None) -> bool:
        """
        Take a joint-state sample through the validation path; return whether it was accepted.

        :param t: s, its receipt time on the controller's clock
        :param stamp: s, its sample time
        :param names: the message's joint names
        :param positions: rad, the message's positions
        :param received: s, the receipt time for the stamp checks (None: not checked)
        """
        est = self.measure.add_joint_state(stamp, names, positions, received)
        if est is None:
            return False
        self.q = est.q
        self.v_fallback = est.v
        self.t_meas = t
        if self.mode in ('tracking', 'degraded', 'holding', 'braking', 'damped'):
            # only while this controller commands the arm: its commands are what drives it
            v_used = self.v_est if self._fresh(self.t_est, t) else est.v
            # no command yet: None, the detector's g(q), computed only if it is needed
            self.stuck.update(stamp, self.q, v_used, self.tau_prev)
        return True

    def on_estimate(self, t: float, v: np.ndarray, d: Optional[np.ndarray] = None) -> None:
        """
        Take a validated velocity estimate; the first one starts the move.

        :param t: s, its receipt time
        :param v: rad/s per joint
        :param d: N m per joint, the estimator's model error torque (finite), or None
        """
        self.v_est = np.asarray(v, dtype=float)
        self.d_est = None if d is None else np.asarray(d, dtype=float)
        self.t_est = t
        if self.mode == 'waiting' and self.q is not None:
            goal = self.q.copy() if self.goal is None else self.goal
            if self.trajectory_factory is not None:
                self.trajectory = self.trajectory_factory(self.q.copy(), t + self.move_start)
            else:
                self.trajectory = QuinticTrajectory(self.q.copy(), goal, t + self.move_start,
                                                    self.move_duration)
            self._enter(t, 'tracking', 'first estimate')

    def reset(self, t: float) -> Tuple[bool, str]:
        """
        Clear a latched fault; the move is re-planned from the arm's state.

        :param t: s, now
        :returns: (done, message)
        """
        if self.mode != 'fault':
            return False, f'no fault to reset (mode {self.mode})'
        if not self._fresh(self.t_meas, t) or not self._fresh(self.t_est, t):
            return False, 'inputs are still stale: joint_states and joint_states_estimated ' \
                'must arrive within input_timeout before a reset'
        self.stuck.stuck = []
        self.stuck.reset()
        self.trips = 0
        self.runaway.clear()
        self.tau_prev = None
        self._replan(t, self.v_est)
        self._enter(t, 'tracking', 'reset')
        return True, "fault cleared; re-planned from the arm's state"

    # -- goals ---------------------------------------------------------------------------------
    def _refuse_in_mode(self) -> None:
        if self.mode == 'waiting':
            raise GoalError('no desired state yet (waiting for the first estimate)')
        if self.mode not in GOAL_MODES:
            raise GoalError(f'the watchdog holds the arm ({self.mode}: {self.reason})')

    def submit(self, t: float, goal: Optional[JointGoal], t_start: Optional[float] = None) -> str:
        """
        Take a goal: a trajectory from the desired state at its start, or a stop (None).

        It replaces the trajectory in force (and any goal still to start) at ``t_start``;
        until then the arm goes on with what it was doing.

        :param t: s, now
        :param goal: the checked goal (:func:`~manip_observer.core.goals.parse_goal`), or None
            for a smooth stop where the desired state is
        :param t_start: s, when it starts (None or past: now)
        :returns: what was accepted, one line
        :raises GoalError: when it is refused (the arm goes on with what it was doing)
        """
        self._refuse_in_mode()
        start = t if t_start is None or t_start < t else float(t_start)
        traj = self._goal_trajectory(start, goal)   # checked now, so a refusal is immediate
        if start > t:
            self.pending = (start, goal)
            return f'starts in {start - t:.3f} s'
        self.pending = None
        self._install(traj)
        return 'started'

    def submit_position(self, t: float, q: np.ndarray) -> str:
        """
        Take a goal position: a move from the present desired state to rest at ``q``.

        Its duration is the longer of ``move_duration`` and the shortest time-scaled move
        within the URDF velocity limits and half the effort limits.

        :param t: s, now
        :param q: rad per joint
        :returns: what was accepted, one line
        :raises GoalError: when it is refused
        """
        self._refuse_in_mode()
        qd, vd, _ = self._desired_state(t)
        duration = time_scaled(qd, np.asarray(q, dtype=float), t, self.v_max, self.a_max, vd,
                               min_duration=self.move_duration).duration
        self.submit(t, rest_goal(self.arm.joint_names, q, duration))
        return f'a move of {duration:.3f} s'

    def _goal_trajectory(self, start: float, goal: Optional[JointGoal]):
        state = self._desired_state(start)
        if goal is None:
            return stopping(*state, start, self.a_max, self.s.min_stop_duration)
        return check_goal(self.arm, goal, start, state, self.goal_limits, self.a_max,
                          self.trajectory)

    def _install(self, traj) -> None:
        self.trajectory = traj
        self.goal = np.array(traj.q_goal, dtype=float)   # where re-plans go

    def _start_pending(self, t: float) -> None:
        start, goal = self.pending
        if t < start:
            return
        self.pending = None
        if self.mode not in GOAL_MODES:
            self.notes.append(f'the goal due at {start:.3f} s dropped: the watchdog holds the '
                              f'arm ({self.mode}: {self.reason})')
            return
        try:
            self._install(self._goal_trajectory(start, goal))
        except GoalError as exc:
            # the trajectory was re-planned since the goal was taken: from there it does not fit
            self.notes.append(f'the goal due at {start:.3f} s dropped: {exc}')

    def hold_here(self, t: float) -> str:
        """
        Hold the measured position from ``t`` (an activation): the rate limiter starts afresh.

        Before the first estimate nothing changes (the start-up move starts on it); a latched
        fault stays latched.

        :param t: s, now
        :returns: what it did, one line ('' when nothing)
        """
        if self.mode == 'waiting' or self.q is None:
            return ''
        if self.mode == 'fault':
            return 'the fault stays latched: ~/reset to go on'
        q = self.q.copy()
        self.trajectory = QuinticTrajectory(q, q, t, 1e-3)   # at rest at q from t on
        self.goal = q.copy()
        self.pending = None
        self.tau_prev, self.t_prev = None, None
        self.stuck.reset()
        self.runaway.clear()
        self._enter(t, 'tracking', 'activated: holding the measured position')
        return f'holding the measured position {np.round(q, 4).tolist()} rad'

    # -- the tick ------------------------------------------------------------------------------
    def _fresh(self, t_in: Optional[float], t: float) -> bool:
        return t_in is not None and t - t_in <= self.s.input_timeout

    def _enter(self, t: float, mode: str, why: str) -> None:
        if mode == self.mode:
            return
        self.log.append((t, self.mode, mode, why))
        self.transitions[f'{self.mode}->{mode}'] += 1
        self.mode, self.reason = mode, why

    def _desired_state(self, t: float) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self.trajectory.sample(t)

    def _stop(self, t: float) -> None:
        qd, vd, ad = self._desired_state(t)
        self.trajectory = stopping(qd, vd, ad, t, self.a_max, self.s.min_stop_duration)

    def _replan(self, t: float, v: np.ndarray) -> None:
        if self.trajectory is not None and t < self.trajectory.t0:
            return  # the move has not started: the arm is held at its start until then
        goal = self.q.copy() if self.goal is None else self.goal
        self.trajectory = time_scaled(self.q.copy(), goal, t, self.v_max, self.a_max, v,
                                      min_duration=self.move_duration)

    def _propagate(self, t: float) -> Tuple[np.ndarray, np.ndarray]:
        q, v = self._shadow
        tau = self.tau_prev if self.tau_prev is not None else self.arm.gravity(q)
        span = max(0.0, t - (self.t_prev if self.t_prev is not None else t))
        steps = max(1, int(np.ceil(span / _PROPAGATION_STEP)))
        h = span / steps
        for _ in range(steps):
            v = v + h * self.arm.forward_dynamics(q, v, tau)
            q = q + h * v
        self._shadow = (q, v)
        return q, v

    def tick(self, t: float) -> Optional[Command]:
        """
        Run one control step at ``t`` (s); return the command, or None to send nothing.

        :raises manip_observer.core.controller.NonFiniteEffort: when eq. (6) is not finite
        """
        if self.mode in ('waiting', 'fault'):
            return None
        if self.pending is not None:
            self._start_pending(t)
        meas_ok = self._fresh(self.t_meas, t) and not self.stuck.stuck
        lead = self.s.hold_lead
        est_ok = self._fresh(self.t_est, t)
        if not meas_ok:
            if self.mode != 'braking':
                why = (f'stuck sensor on {", ".join(self.stuck.stuck)}' if self.stuck.stuck
                       else f'joint_states older than {self.s.input_timeout:g} s')
                self._shadow = (self.q.copy(), (self._v_used if self._v_used is not None
                                                else np.zeros(self.arm.nv)).copy())
                self._brake_start = t
                self._stop(t)
                self._enter(t, 'braking', why)
            if t - self._brake_start > self.s.hold_timeout:
                self._enter(t, 'fault', f'no fresh joint_states within hold_timeout '
                            f'{self.s.hold_timeout:g} s of braking ({self.reason})')
                self.t_prev = t
                return None
            q, v = self._propagate(t)
        else:
            q = self.q
            v = self.v_est if est_ok else self.v_fallback
            if self.mode == 'braking':
                # fresh data before the fault latched: re-plan from where the arm is
                if est_ok:
                    self._replan(t, v)
                else:
                    self._stop_at_arm(t, v)
                self._enter(t, 'tracking' if est_ok else 'holding', 'joint_states fresh again')
            if self.external_hold:
                if self.mode != 'holding':
                    self._stop(t)
                    self._enter(t, 'holding', self.external_hold)
            elif not est_ok and self.mode == 'tracking':
                why = f'joint_states_estimated older than {self.s.input_timeout:g} s'
                if self.s.on_stale_estimate == 'hold':
                    self._stop(t)
                    self._enter(t, 'holding', why)
                else:
                    self._enter(t, 'degraded', why)
            elif est_ok and self.mode in ('holding', 'degraded'):
                self._replan(t, v)
                self._enter(t, 'tracking', 'joint_states_estimated fresh again')
            elif self.mode == 'damped' and est_ok and t - self._calm_since >= self.s.runaway_calm:
                self._replan(t, v)
                self.runaway.clear()
                self._enter(t, 'tracking', f'calm for {self.s.runaway_calm:g} s after a runaway '
                            f'(trip {self.trips}): tracking again at the reduced gains')
        self._v_used = v
        # hold compensation (while the measurements are fresh): measurement, estimate and
        # desired state at the middle of the hold; not carried further than two samples past
        # the lead (samples lost)
        t_des, qd, vd, ad, q, v = eq6_inputs(self._desired_state, t, lead if meas_ok else 0.0,
                                             q, v, self.t_meas, self._max_span)
        ctrl = self.controller
        if (self.mode in HOLD_MODES or self.trips) and self.s.hold_gain_scale != 1.0:
            ctrl = self._hold_controller()
        d = None
        if (self.s.disturbance_feedforward and self.mode == 'tracking' and est_ok and meas_ok
                and self.d_est is not None):
            d = self.d_est
        tau, ff = ctrl.compute(q, v, qd, vd, ad, d)
        tau = self._rate_limited(t, tau, q)
        self.tau_prev, self.t_prev = tau, t
        sign = self.runaway.update(t, tau, tau - ff)
        if sign and self.mode in ('tracking', 'degraded', 'damped'):
            self._on_runaway(t, sign)
            if self.mode == 'fault':
                return None
        return Command(tau, qd, vd, ff, t_des - t)

    def _on_runaway(self, t: float, sign: str) -> None:
        self._calm_since = t
        self.trips += 1
        if self.trips >= self.s.runaway_trips:
            self._enter(t, 'fault', f'runaway (trip {self.trips} of {self.s.runaway_trips}): '
                        f'{sign}; ~/reset to go on')
            return
        if self.mode == 'damped':
            self.log.append((t, 'damped', 'damped', f'runaway (trip {self.trips}): {sign}'))
            return
        self._stop(t)
        self._enter(t, 'damped', f'runaway (trip {self.trips}): {sign}')

    def _hold_controller(self) -> ComputedTorqueController:
        c = self.controller
        if self._hold[0] is not c:
            scale = self.s.hold_gain_scale
            self._hold = (c, ComputedTorqueController(self.arm, c.kp * scale, c.kd * scale))
        return self._hold[1]

    def _stop_at_arm(self, t: float, v: np.ndarray) -> None:
        self.trajectory = stopping(self.q.copy(), v, np.zeros_like(v), t, self.a_max,
                                   self.s.min_stop_duration)

    def _rate_limited(self, t: float, tau: np.ndarray, q: np.ndarray) -> np.ndarray:
        prev = self.tau_prev if self.tau_prev is not None else self.arm.gravity(q)
        dt = t - self.t_prev if self.t_prev is not None else 0.0
        if dt <= 0.0:
            dt = 1.0 / 250.0 if self.t_prev is None else 0.0
        step = self.max_effort_rate * dt
        return limit_effort(np.clip(tau, prev - step, prev + step), self.arm.effort_limit)

    @property
    def holding(self) -> bool:
        """Return whether the watchdog holds the arm (holding, braking or fault)."""
        return self.mode in HOLD_MODES
