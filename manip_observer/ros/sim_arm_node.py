"""
The simulated arm: eq. (1) integrated under the latest effort command, potentiometer output.

Time runs on the node's ROS clock. Physics steps lie on a fixed grid t_k = t_origin + k / f_p
(``physics_rate`` f_p), samples on every m-th step (m = f_p / ``publish_rate``), so the stamps
form an exact 150 Hz grid. On each timer tick at clock time T every sample due by T is
integrated to and published, stamped with its sample time. An effort command received at time
t holds (zero-order) from the first physics step starting at or after t; before the first
command the arm is held by gravity compensation g(q) (in water: g(q) less the buoyancy). The
steps that start before a command's receipt are integrated when it arrives (their input is
final then), so that a tick integrates only the rest before it publishes.

It fails like a hydraulic arm whose valves close: when no command has arrived for
``command_timeout`` s (or while a second publisher sends commands) the joints are locked where
they are (``on_timeout: hold``; ``zero`` applies zero effort instead) until a fresh command
from a single publisher arrives. ``joint_states_true`` reports the effort actually applied
(g(q) while locked). Its status goes to ``/diagnostics`` every second.
"""

from collections import Counter, deque
import math
import time
from typing import Optional

import numpy as np
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rosgraph_msgs.msg import Clock as ClockMsg
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, Header

from .diagnostics import ERROR, Health, log_final, OK, WARN
from .messages import LOCKSTEP_ORIGIN_NS, now_ns, ns_to_stamp, raw_subscription
from .parameters import declare, declare_shared, declare_water, load_arm_from_params
from .qos import QOS_DEPTH, stream_qos
from .run import run_node
from ..bag.bagfile import stamp_to_ns
from ..bag.cdr import encode_joint_state
from ..config.params import per_joint_or_default, PUMA_INITIAL
from ..config.tables import NODES, ParamError
from ..core.controller import ABSURD_EFFORT_SHARE, beyond_limit, limit_effort, usable_limit
from ..core.hydro import HydroParams
from ..core.model import ModelError, per_joint
from ..core.plant import Plant
from ..core.sensor import NOISE_DEFAULTS, Potentiometer
from ..core.validation import check_effort

PROG = 'sim_arm_node'
SUMMARY = """\
Simulated arm (node sim_arm): integrates the arm's dynamics (RK4, fixed step) under the latest
effort command from effort_controller/commands (std_msgs/Float64MultiArray, joints order) and
publishes joint_states (noisy potentiometer positions, stamped with the sample time) and
joint_states_true (noise-free position, velocity and applied effort, same stamp)."""
#: every parameter of the node (:mod:`manip_observer.config.tables`)
PARAMS = NODES['sim_arm']


class TimingStats:
    """Achieved publish period (wall time between ticks that published) and its jitter."""

    def __init__(self, nominal: float):
        """
        Start empty.

        :param nominal: the nominal period (s)
        """
        self.nominal = nominal
        self.ticks = 0
        self.samples = 0
        self.late_ticks = 0     # ticks that had to publish more than one sample
        self._last: Optional[int] = None
        self._n = 0
        self._mean = 0.0
        self._m2 = 0.0
        self.max_dev = 0.0      # s, largest |period - nominal|
        self.max_latency = 0.0  # s, largest (publish time - sample stamp)
        self._lat_sum = 0.0

    def record(self, tick_ns: int, stamp_ns: int, published: int) -> None:
        """
        Record one timer tick.

        :param tick_ns: the clock time of the tick (ns)
        :param stamp_ns: the stamp of the last sample it published (ns)
        :param published: how many samples it published
        """
        self.ticks += 1
        self.samples += published
        self.late_ticks += published > 1
        latency = (tick_ns - stamp_ns) * 1e-9
        self._lat_sum += latency
        self.max_latency = max(self.max_latency, latency)
        if self._last is not None:
            period = (tick_ns - self._last) * 1e-9
            self._n += 1
            delta = period - self._mean
            self._mean += delta / self._n
            self._m2 += delta * (period - self._mean)
            self.max_dev = max(self.max_dev, abs(period - self.nominal))
        self._last = tick_ns

    def summary(self) -> dict:
        """Return the statistics: periods in s (mean, std = jitter, max deviation)."""
        return {
            'ticks': self.ticks, 'samples': self.samples, 'late_ticks': self.late_ticks,
            'nominal_period': self.nominal,
            'mean_period': self._mean if self._n else float('nan'),
            'jitter_std': math.sqrt(self._m2 / self._n) if self._n else float('nan'),
            'max_period_deviation': self.max_dev,
            'mean_latency': self._lat_sum / self.ticks if self.ticks else float('nan'),
            'max_latency': self.max_latency,
        }


class LockstepTimeout(RuntimeError):
    """A lockstep step waited past lockstep_timeout: the run ends, failed, with this line."""


def _steady_ns() -> int:
    return time.monotonic_ns()


class SimArmNode(Node):
    """The simulated arm, its potentiometers, and the zero-order-held effort input."""

    def __init__(self, **kwargs):
        """
        Create the node from its parameters.

        :param kwargs: passed to ``rclpy.node.Node`` (e.g. ``context``, ``parameter_overrides``)
        :raises ModelError: on an unusable URDF or joint list
        :raises ParamError: on a bad parameter value
        """
        super().__init__('sim_arm', **kwargs)
        self.arm = load_arm_from_params(self, use_model_params=False)
        arm = self.arm
        n = arm.nv
        spec = {s.name: s for s in PARAMS}
        publish_rate = declare(self, spec['publish_rate'])
        physics_rate = declare(self, spec['physics_rate'])
        ratio = physics_rate / publish_rate
        self.steps_per_sample = int(round(ratio))
        if self.steps_per_sample < 1 or abs(ratio - self.steps_per_sample) > 1e-9:
            raise ParamError(f'parameter physics_rate: {physics_rate:g} Hz is not an integer '
                             f'multiple of publish_rate {publish_rate:g} Hz')
        self.publish_rate = publish_rate
        self.physics_rate = physics_rate
        noise = declare(self, spec['noise_stddev_deg'])
        if noise is None:
            noise = declare_shared(self, 'position_noise_stddev_deg')  # degrees
        bits = declare(self, spec['quantization_bits'])
        seed = declare(self, spec['seed'])
        q0_default = np.clip(np.zeros(n), arm.lower_limit, arm.upper_limit)
        q0 = declare(self, spec['initial_position'], q0_default.tolist())
        v0 = declare(self, spec['initial_velocity'], [0.0] * n)
        q0 = per_joint_or_default(q0, n, PUMA_INITIAL)
        q0 = q0_default if q0 is None else per_joint(q0, arm.joint_names, 'initial_position')
        v0 = per_joint(per_joint_or_default(v0, n, PUMA_INITIAL), arm.joint_names,
                       'initial_velocity', default=0.0)
        low = high = None
        if bits:
            low, high = arm.lower_limit, arm.upper_limit
            if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high))
                    and np.all(high > low)):
                raise ParamError('parameter quantization_bits: needs finite URDF joint limits '
                                 'as the potentiometer range')
        self.command_timeout_ns = int(declare(self, spec['command_timeout']) * 1e9)
        self.wait_for_subscribers = int(declare(self, spec['wait_for_subscribers']))
        self.start_timeout_ns = int(declare(self, spec['start_timeout']) * 1e9)
        self.on_timeout = declare(self, spec['on_timeout'])
        noise_keys = {k: declare(self, spec[k]) for k in ('noise_model', *NOISE_DEFAULTS)}
        try:
            self.sensor = Potentiometer(n, noise, seed=seed, bits=bits, low=low, high=high,
                                        sample_rate=publish_rate, **noise_keys)
        except ValueError as exc:
            raise ParamError(f'parameter {exc}') from None
        # the simulated arm's water (model_water is not its)
        hydro = HydroParams.from_mapping(declare_water(self))
        try:
            self.plant = Plant(arm, q0, v0, physics_rate, hydro=hydro)
        except ModelError as exc:
            raise ParamError(f'parameter {exc}') from None

        self.rejected: Counter = Counter()
        self._commands: deque = deque()   # (receipt ns, tau) not yet applied
        self._tau: Optional[np.ndarray] = None  # the command in force, None before the first
        self.applied = self.plant.holding_torque()  # N m, over the last step
        self._step = 0                     # physics steps done
        self._sample = 0                   # samples published (sample i is step i*m)
        self.last_command = None           # (receipt ns, first step it was applied to)
        self.locked = ''                   # why the joints are locked (valves closed), if so
        self.second_controller = ''        # set while a second publisher sends commands
        self.events: Counter = Counter()   # timeouts, locks and releases

        self.pub_meas = self.create_publisher(JointState, 'joint_states', stream_qos())
        self.pub_true = self.create_publisher(JointState, 'joint_states_true', QOS_DEPTH)
        self.sub_cmd = raw_subscription(self, Float64MultiArray, 'effort_controller/commands',
                                        self._on_command, stream_qos(), self._unreadable)
        # an outside torque on the joints (a test input: a push, a current, a collision), added
        # to the actuators' effort from its receipt on, until the next one ([] ends it)
        self.disturbance = np.zeros(n)   # N m, joint order
        self.sub_disturbance = raw_subscription(
            self, Float64MultiArray, '~/disturbance_effort', self._on_disturbance, QOS_DEPTH,
            self._unreadable)
        timer_period = 1.0 / publish_rate  # seconds
        self.timing = TimingStats(timer_period)
        self.lockstep = declare(self, spec['lockstep'])
        if self.lockstep:
            self._lockstep_init(spec)
        else:
            self._origin_ns = now_ns(self)  # the physics grid starts with the timer ...
            self.started = self.wait_for_subscribers == 0  # ... or once the subscribers match
            self.timer = self.create_timer(timer_period, self._on_tick)
        graph_period = 0.1  # seconds between checks of the command topic's publishers
        self.graph_timer = self.create_timer(graph_period, self._check_publishers)
        self.health = Health(self, publish_rate, self._health)
        self.get_logger().info(
            f'{arm.source}: joints {", ".join(arm.joint_names)}; physics {physics_rate:g} Hz, '
            f'{self.plant.describe_step()}, joint_states {publish_rate:g} Hz, '
            f'noise {noise:g} deg, q0 {q0.tolist()}; '
            f'{"in water" if self.plant.water is not None else "in air"}')

    # -- time grid -----------------------------------------------------------------------------
    def step_time_ns(self, k: int) -> int:
        """Return the clock time (ns) at which physics step ``k`` starts."""
        return self._origin_ns + int(round(k * 1e9 / self.physics_rate))

    def sample_time_ns(self, i: int) -> int:
        """Return the clock time (ns) of sample ``i`` (1 is the first one published)."""
        return self.step_time_ns(i * self.steps_per_sample)

    # -- callbacks -----------------------------------------------------------------------------
    def _on_command(self, data) -> None:
        """Take an effort command's data (N m, joint order)."""
        t = self._now_ns if self.lockstep else now_ns(self)
        verdict = check_effort(data, self.arm.nv)
        if not verdict.ok:
            self._reject(verdict.reason, f'{verdict.detail} ignored; the previous command holds')
            return
        tau = verdict.q
        beyond = beyond_limit(tau, self.arm.effort_limit)
        if beyond.any():
            # absurd, not a saturating controller's: refused, the previous command holds
            limit = usable_limit(self.arm.effort_limit)
            worst = int(np.argmax(np.where(beyond, np.abs(tau) / limit, 0.0)))
            self._reject('beyond_effort_limit', (
                f'effort {tau[worst]:.4g} N m on {self.arm.joint_names[worst]}, beyond its URDF '
                f'limit {limit[worst]:g} N m by more than {ABSURD_EFFORT_SHARE:.0%}: ignored; '
                'the previous command holds'))
            return
        if self.lockstep:
            # counted once taken: a refused one (another publisher's) is none the ticks wait for
            self._commands_received += 1
        self._commands.append((t, limit_effort(tau, self.arm.effort_limit)))
        self._integrate_ahead(t)

    # -- lockstep: the arm owns the clock ------------------------------------------------------
    def _lockstep_init(self, spec: dict) -> None:
        self.tick_rate = declare(self, spec['control_rate'])  # Hz
        self.lockstep_end_ns = int(round(declare(self, spec['lockstep_duration']) * 1e9))
        self.lockstep_timeout_ns = int(round(declare(self, spec['lockstep_timeout']) * 1e9))
        # simulated time starts at 1 s (a zero stamp is refused) on both clocks' grids
        self._origin_ns = LOCKSTEP_ORIGIN_NS
        self._now_ns = self._origin_ns
        self._tick = int(math.ceil(self._origin_ns * 1e-9 * self.tick_rate - 1e-9))
        self._awaiting: Optional[tuple] = None   # (what, stamp ns, wall ns at start)
        self._acked: dict = {}                    # tick stamp ns -> commanded
        self._estimated: set = set()              # sample stamps whose estimate is out
        self._commands_received = 0
        self._commands_expected = 0
        self.started = False
        self.done = False
        self._start_wait_since: Optional[int] = None   # wall ns, the first look for subscribers
        self.pub_clock = self.create_publisher(ClockMsg, '/clock', QOS_DEPTH)
        self.sub_ack = self.create_subscription(Header, 'lockstep/ack', self._on_ack, QOS_DEPTH)
        self.sub_est = self.create_subscription(JointState, 'joint_states_estimated',
                                                self._on_estimate, stream_qos())
        # a sample the observer refused: no estimate comes, the step goes on
        self.sub_refused = self.create_subscription(Header, 'lockstep/sample_ack',
                                                    self._on_refused, QOS_DEPTH)
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        period = 0.0005  # seconds: how often a blocked step looks again (wall time)
        self.timer = self.create_timer(period, self._on_lockstep, clock=steady)

    def _on_ack(self, msg: Header) -> None:
        self._acked[stamp_to_ns(msg.stamp)] = msg.frame_id == 'commanded'

    def _on_estimate(self, msg: JointState) -> None:
        self._estimated.add(stamp_to_ns(msg.header.stamp))

    def _on_refused(self, msg: Header) -> None:
        self._estimated.add(stamp_to_ns(msg.stamp))

    def _tick_ns(self, j: int) -> int:
        return int(round(j * 1e9 / self.tick_rate))

    def _blocked(self) -> bool:
        """Return whether the step waited for is still out; end the run on its time-out."""
        what, stamp, since = self._awaiting
        if what == 'estimate':
            ok = stamp in self._estimated
        else:
            ok = stamp in self._acked and self._commands_received >= self._commands_expected + (
                1 if self._acked[stamp] else 0)
        if ok:
            if what == 'ack' and self._acked.pop(stamp):
                self._commands_expected += 1
            self._estimated.discard(stamp)
            self._awaiting = None
            return False
        wall = _steady_ns()
        if wall - since > self.lockstep_timeout_ns:
            detail = ('no joint_states_estimated for the sample' if what == 'estimate' else
                      'no acknowledgement (lockstep/ack) of the control tick')
            raise LockstepTimeout(
                f'lockstep: {detail} at {stamp * 1e-9:.4f} s within lockstep_timeout '
                f'{self.lockstep_timeout_ns * 1e-9:g} s (do observer_node and controller_node '
                'run with use_sim_time and lockstep, and does wait_for_subscribers count '
                'them?)')
        return True

    def _on_lockstep(self) -> None:
        if not self.started:
            matched = self.pub_meas.get_subscription_count()
            wanted = max(1, self.wait_for_subscribers)
            if matched < wanted:
                # start_timeout bounds the wait here too: started short, the run goes on until
                # a step waits past lockstep_timeout for a node that is not there
                wall = _steady_ns()
                if self._start_wait_since is None:
                    self._start_wait_since = wall
                if wall - self._start_wait_since < self.start_timeout_ns:
                    return
                self.get_logger().warn(
                    f'starting with {matched} of {wanted} joint_states subscribers after '
                    f'start_timeout {self.start_timeout_ns * 1e-9:g} s')
            if self.count_publishers('/clock') > 1:
                raise LockstepTimeout('lockstep: another node publishes /clock (play_bag '
                                      '--clock?); the lockstep arm owns the clock')
            self.started = True
        for _ in range(64):   # a bounded batch of steps per callback: the executor stays live
            if self.done or (self._awaiting is not None and self._blocked()):
                return
            t_sample = self.sample_time_ns(self._sample + 1)
            t_tick = self._tick_ns(self._tick)
            t_next = min(t_sample, t_tick)
            if self.lockstep_end_ns and t_next - self._origin_ns > self.lockstep_end_ns:
                self.done = True
                self.get_logger().info(f'lockstep: done at {self._now_ns * 1e-9:.4f} s '
                                       f'({self._sample} samples)')
                return
            if t_next == t_sample:
                self._integrate_to((self._sample + 1) * self.steps_per_sample)
            else:
                self._integrate_to_time(t_next)
            self._now_ns = t_next
            self.pub_clock.publish(ClockMsg(clock=ns_to_stamp(t_next)))
            if t_next == t_sample:
                self._sample += 1
                self._publish(t_sample)
                self.health.tick(1)
                self._awaiting = ('estimate', t_sample, _steady_ns())
                if t_tick == t_sample:
                    continue   # the tick at the same time comes once the estimate is out
            else:
                self._tick += 1
                self._awaiting = ('ack', t_tick, _steady_ns())

    def _integrate_to_time(self, t_ns: int) -> None:
        # the physics steps that start before t_ns (a tick falls between two steps' starts)
        k = self._step
        while self.step_time_ns(k) < t_ns:
            k += 1
        self._integrate_to(k)

    def _integrate_ahead(self, now: int) -> None:
        """
        Integrate the physics steps whose input is final at clock time ``now`` (ns).

        A step that starts before ``now`` takes the command received last at or before its
        start: every such command is queued already (receipt times are this callback's clock,
        later callbacks read later ones), so the step is the same whenever it is integrated.
        Done at each command's receipt, up to the next sample, it leaves the tick fewer steps
        to integrate before it publishes (the samples' stamps, states and efforts unchanged).
        """
        if not self.started:
            return
        k_end = (self._sample + 1) * self.steps_per_sample  # the next sample's step
        while k_end > self._step and self.step_time_ns(k_end - 1) >= now:
            k_end -= 1
        self._integrate_to(k_end)

    def _on_disturbance(self, data) -> None:
        """Take an outside torque (N m, joint order; empty: none)."""
        if len(data) == 0:
            data = np.zeros(self.arm.nv)
        verdict = check_effort(data, self.arm.nv)
        if not verdict.ok:
            self._reject('disturbance_' + verdict.reason, f'{verdict.detail} (disturbance) '
                         'ignored; the previous one holds')
            return
        if self.started:
            self._integrate_ahead(self._now_ns if self.lockstep else now_ns(self))
        self.disturbance = np.array(verdict.q, dtype=float)
        self.events['disturbance'] += 1

    def _unreadable(self, topic: str) -> None:
        self._reject('unreadable', f'{topic}: bytes no CDR reader takes; the previous command '
                     'holds')

    def _reject(self, reason: str, message: str) -> None:
        self.rejected[reason] += 1
        self.get_logger().warn(f'{message} ({sum(self.rejected.values())} rejected so far)',
                               throttle_duration_sec=1.0)

    def _start_when_subscribed(self, now: int) -> bool:
        """Start the arm once ``wait_for_subscribers`` match (or on ``start_timeout``)."""
        matched = self.pub_meas.get_subscription_count()
        waited = now - self._origin_ns
        if matched < self.wait_for_subscribers and waited < self.start_timeout_ns:
            return False
        if matched < self.wait_for_subscribers:
            self.get_logger().warn(
                f'starting with {matched} of {self.wait_for_subscribers} joint_states '
                f'subscribers after start_timeout {self.start_timeout_ns * 1e-9:g} s')
        # the time grid starts here (nothing was published before), kept in phase with the
        # timer: the ticks so far are whole sample periods after the old origin, so sample 1
        # falls due on the next tick, as it does when the arm starts at once
        period_ns = 1e9 / self.publish_rate
        self._origin_ns += int(round((now - self._origin_ns) // period_ns * period_ns))
        self.started = True
        return True

    def _on_tick(self) -> None:
        now = now_ns(self)
        if not self.started and not self._start_when_subscribed(now):
            return
        published = 0
        while self.sample_time_ns(self._sample + 1) <= now:
            self._sample += 1
            self._integrate_to(self._sample * self.steps_per_sample)
            self._publish(self.sample_time_ns(self._sample))
            published += 1
        self.health.tick(published)
        if published:
            self.timing.record(now, self.sample_time_ns(self._sample), published)

    def _integrate_to(self, k_end: int) -> None:
        plant = self.plant
        while self._step < k_end:
            t_k = self.step_time_ns(self._step)
            fresh = False
            while self._commands and self._commands[0][0] <= t_k:
                t_cmd, self._tau = self._commands.popleft()
                self.last_command = (t_cmd, self._step)
                fresh = True
            tau = self._tau if self._tau is not None else plant.holding_torque()
            why = self._why_not_commanded(t_k)
            if why and why != self.locked:
                self._lock(why)
            elif self.locked and not why and fresh:
                self._release()
            if self.locked and self.on_timeout == 'hold':
                # valves closed: the joints stay where they are, the actuators hold g(q)
                plant.v = np.zeros_like(plant.v)
                self.applied = plant.holding_torque()
            else:
                if self.locked:
                    tau = np.zeros_like(tau)
                plant.step(tau + self.disturbance)
                self.applied = tau   # the actuators' effort (the disturbance is not theirs)
            self._step += 1

    def _why_not_commanded(self, t_k: int) -> str:
        if self.second_controller:
            return self.second_controller
        if self.last_command is None or self.command_timeout_ns <= 0:
            return ''
        if t_k - self.last_command[0] > self.command_timeout_ns:
            return f'no command for {self.command_timeout_ns * 1e-9:g} s'
        return ''

    def _lock(self, why: str) -> None:
        self.locked = why
        self.events['locked'] += 1
        action = 'joints locked' if self.on_timeout == 'hold' else 'zero effort'
        self.get_logger().error(f'{why}: {action} until a fresh command from one controller')

    def _release(self) -> None:
        self.get_logger().info(f'commands again: released ({self.locked} before)')
        self.locked = ''
        self.events['released'] += 1

    def _check_publishers(self) -> None:
        count = self.count_publishers(self.sub_cmd.topic_name)
        if count > 1 and not self.second_controller:
            self.second_controller = f'{count} publishers on {self.sub_cmd.topic_name}'
            self.events['second_controller'] += 1
        elif count <= 1:
            self.second_controller = ''

    def _health(self):
        values = {'locked': self.locked or 'no', 'events': dict(self.events),
                  'rejected_commands': dict(self.rejected)}
        if self.last_command is not None:
            values['command_age_s'] = f'{(now_ns(self) - self.last_command[0]) * 1e-9:.3f}'
        if self.locked:
            return ERROR, self.locked, values
        if self.rejected:
            return WARN, 'commands rejected', values
        return OK, 'running', values

    def _publish(self, stamp_ns: int) -> None:
        # serialized by the package's CDR encoder: the bytes rclpy would send, at a third of
        # its cost
        names = self.arm.joint_names
        q = self.plant.q
        self.pub_meas.publish(encode_joint_state(stamp_ns, names, self.sensor.measure(q)))
        self.pub_true.publish(encode_joint_state(stamp_ns, names, q, self.plant.v, self.applied))

    # -- reporting -----------------------------------------------------------------------------
    def timing_stats(self) -> dict:
        """Return the achieved publish period and jitter (see :class:`TimingStats`)."""
        return self.timing.summary()

    def destroy_node(self):
        """Log the timing statistics and the rejected commands, then destroy the node."""
        s = self.timing_stats()
        if s['ticks']:
            log_final(
                self, f'published {s["samples"]} samples; period {s["mean_period"] * 1e3:.3f} ms '
                f'(nominal {s["nominal_period"] * 1e3:.3f}), jitter {s["jitter_std"] * 1e3:.3f} '
                f'ms std, {s["max_period_deviation"] * 1e3:.3f} ms max; {s["late_ticks"]} late '
                f'ticks; rejected commands {dict(self.rejected) or 0}; events '
                f'{dict(self.events) or 0}; {self.health.closing()}')
        return super().destroy_node()


def main(args=None) -> int:
    """Run the sim_arm node; ``args`` is the command line without the program name."""
    return run_node(PROG, SimArmNode, SUMMARY, PARAMS, args)


if __name__ == '__main__':
    import sys
    sys.exit(main())
