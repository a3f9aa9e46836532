"""
The velocity estimator node: joint_states (+ effort commands) -> joint_states_estimated.

Every message goes through :class:`~manip_observer.runtime.pipeline.EstimationPipeline`, the one
validation and estimation path the bag replay and the offline experiment use too. Effort
commands hold from their receipt time on the node's ROS clock; joint states are taken at their
``header.stamp``. Joints are matched by name: any order, extra joints ignored.

The pipeline's guards (:class:`~manip_observer.runtime.pipeline.Guards`) are the node's parameters:
positions outside the URDF limits and outliers are rejected and counted, efforts clamped to
the URDF limits, a stale effort hands over to the kinematic fallback, an estimate beyond
``max_velocity`` restarts the estimator, a stuck sensor is an ERROR on ``/diagnostics``. Gains
whose noise torque through the controller's K_d (``kd``) would exceed half the effort limit
are refused.

A managed (lifecycle) node, ``~/change_state`` and ``~/get_state``: configure reads the URDF
and the parameters and builds the pipeline, cleanup drops it; ``autostart`` goes to active by
itself. An inactive observer publishes nothing but goes on estimating, so that it publishes a
settled estimate from its activation on (a lockstep arm's clock waits for the estimates: a
lockstep run needs it active).
"""

from collections import deque
import math
from typing import Callable, List, Optional

from rcl_interfaces.msg import SetParametersResult
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, Header

from .common import (declare, declare_guards, declare_shared, ERROR, Health,
                     load_arm_from_params, log_final, now_ns, ns_to_seconds, OK, QOS_DEPTH,
                     raw_subscription, ReceivedJointState, run_node, stamp_to_ns,
                     stamp_to_seconds, stream_qos, WARN)
from .managed import ManagedNode
from ..bag.cdr import encode_joint_state
from ..config.params import (controller_defaults, estimator_options, GAINS_KEY, gains_key, LIVE_KD,
                             LIVE_KP, MODEL_KF_OPTIONS, per_joint_or_default, PUMA_GAINS)
from ..config.tables import NODES
from ..core.model import ModelError, per_joint
from ..core.monitors import SourceTracker
from ..core.safety import check_estimate_noise
from ..core.validation import HINTS
from ..estimators import make_estimator
from ..runtime.loop_margin import check_delay_margin, LINEAR_ESTIMATORS
from ..runtime.pipeline import EstimationPipeline

PROG = 'observer_node'
SUMMARY = """\
Joint-velocity estimator (node observer): subscribes joint_states (sensor_msgs/JointState,
positions) and effort_controller/commands (std_msgs/Float64MultiArray, joints order), publishes
joint_states_estimated (position = the measured position used, velocity = the estimate, same
stamp as the measurement; effort = model_kf's model error torque d^, empty for the other
estimators). Works with any serial-chain URDF; joints are matched by name."""
#: every parameter of the node (:mod:`manip_observer.config.tables`)
PARAMS = NODES['observer']


class ObserverNode(ManagedNode):
    """Estimate joint velocities from joint_states and the effort commands."""

    def __init__(self, **kwargs):
        """
        Create the managed node; with ``autostart`` configure and activate it.

        :param kwargs: passed to ``rclpy.node.Node`` (e.g. ``context``, ``parameter_overrides``)
        :raises ModelError: with ``autostart``, on an unusable URDF, joint list, estimator name
            or gains
        :raises ParamError: with ``autostart``, on a bad parameter value
        """
        #: called with each published estimate's serialized message, after its publication
        #: (a controller in this process: ControllerNode.take_estimates_in_memory)
        self.estimate_sinks: List[Callable[[bytes], None]] = []
        super().__init__('observer', **kwargs)
        self.pipeline: Optional[EstimationPipeline] = None   # from configure to cleanup
        self.published = 0
        self.estimated = 0   # samples estimated, published or not (inactive)
        self.add_on_set_parameters_callback(self._check_parameters)
        self.add_post_set_parameters_callback(self._apply_parameters)
        self._start()

    def _cleanup(self) -> None:
        self.pipeline = None

    def _configure(self) -> None:
        self.arm = load_arm_from_params(self, description=self.description())
        spec = {s.name: s for s in PARAMS}
        name = declare(self, spec['estimator'])
        self.sample_period = declare_shared(self, 'sample_period')  # s
        sigma_deg = declare_shared(self, 'position_noise_stddev_deg')  # degrees
        steady_state = declare(self, spec['kalman_steady_state'])
        options = {'position_noise_stddev_deg': sigma_deg, 'kalman_steady_state': steady_state,
                   'friction_step': declare(self, spec['friction_step'])}
        for key in MODEL_KF_OPTIONS:
            options[key] = declare(self, spec[key])
        options = estimator_options(name, options)
        self.gains_key = gains_key(name)
        defaults = make_estimator(name, self.arm, period=self.sample_period,
                                  **options).default_gains()
        gains = None
        for key in sorted(set(GAINS_KEY.values())):
            if key == self.gains_key:
                gains = declare(self, spec[key], defaults.tolist())
            else:
                declare(self, spec[key])
        if self.gains_key == 'gains':
            gains = per_joint_or_default(gains, self.arm.nv, PUMA_GAINS)
        max_gap = declare(self, spec['max_gap'])
        self.effort_source = declare(self, spec['effort_source'])
        self.sigma = math.radians(sigma_deg)  # rad
        guards = declare_guards(self, self.arm, self.sigma,
                                effort_timeout=declare(self, spec['effort_timeout']),
                                stuck_timeout=declare(self, spec['stuck_timeout']))
        kp_default, kd_default, _ = controller_defaults(self.arm)
        kd = per_joint_or_default(declare(self, spec['kd'], list(kd_default)), self.arm.nv,
                                  LIVE_KD)
        self.kd = per_joint(kd or kd_default, self.arm.joint_names, 'kd')
        kp = per_joint_or_default(declare(self, spec['kp'], list(kp_default)), self.arm.nv,
                                  LIVE_KP)
        self.kp = per_joint(kp or kp_default, self.arm.joint_names, 'kp')
        self.control_rate = declare(self, spec['control_rate'])  # Hz
        self.max_loop_delay = declare_shared(self, 'max_loop_delay')  # s
        self.pipeline = EstimationPipeline(self.arm, name, gains, max_gap,
                                           period=self.sample_period, guards=guards,
                                           options=options, effort_source=self.effort_source)
        self._check_noise(self.pipeline.estimator)
        effective = self.pipeline.estimator.gains.tolist()
        if gains is None or list(gains) != effective:
            # make the parameter say what is used (e.g. the PUMA's values on another arm)
            self.set_parameters([Parameter(self.gains_key, Parameter.Type.DOUBLE_ARRAY,
                                           effective)])
        self.sources = SourceTracker(self.arm.joint_names)
        self._hinted: set = set()   # rejection reasons whose fix has been logged

        self.lockstep = declare(self, spec['lockstep'])
        self._acks: deque = deque()      # (tick s, commanded) not yet matched
        self._cmds: deque = deque()      # commands not yet matched to their tick
        self._samples: deque = deque()   # samples waiting for their ticks' acknowledgements
        self._acked_until: Optional[float] = None   # s, the latest tick acknowledged
        if self.lockstep:
            self.sub_ack = self.create_subscription(Header, 'lockstep/ack', self._on_ack,
                                                    QOS_DEPTH)
            # a sample refused (no estimate) is acknowledged there: the arm's clock waits for
            # each sample's estimate, and a refusal must not stop it
            self.pub_sample_ack = self.create_publisher(Header, 'lockstep/sample_ack',
                                                        QOS_DEPTH)
        self.pub = self.create_publisher(JointState, 'joint_states_estimated', stream_qos())
        # the streams raw, read and written by the package's CDR code: no message objects
        self.sub_js = raw_subscription(self, JointState, 'joint_states', self._on_joint_state,
                                       stream_qos(), self._unreadable, with_info=True)
        self.sub_cmd = None
        if self.effort_source == 'command':
            self.sub_cmd = raw_subscription(self, Float64MultiArray, 'effort_controller/commands',
                                            self._on_command, stream_qos(), self._unreadable)
        # s, receipt times of the latest accepted commands (what the tests rebuild the run from)
        self.effort_times: deque = deque(maxlen=10000)
        self.health = Health(self, 1.0 / self.sample_period, self._health)
        note = self.pipeline.estimator.describe()
        self.get_logger().info(
            f'{self.arm.source}: joints {", ".join(self.arm.joint_names)}; estimator {name}, '
            f'gains {effective}{"; " + note if note else ""}; effort from {self.effort_source}')

    # -- parameters ----------------------------------------------------------------------------
    def _check_parameters(self, params) -> SetParametersResult:
        if self._configuring or self.pipeline is None:
            # configure's own, or set for the next configure: checked there
            return SetParametersResult(successful=True)
        for p in params:
            if p.name == self.gains_key:
                try:
                    est = self.pipeline.estimator
                    trial = type(est)(self.arm, list(p.value or []), period=self.sample_period,
                                      **est.settings)
                    self._check_noise(trial)
                except ModelError as exc:
                    return SetParametersResult(successful=False, reason=str(exc))
        return SetParametersResult(successful=True)

    def _apply_parameters(self, params) -> None:
        if self._configuring or self.pipeline is None:
            return
        for p in params:
            if p.name == self.gains_key:
                est = self.pipeline.estimator
                est.set_gains(list(p.value or []), self.sample_period)
                note = est.describe()
                self.get_logger().info(f'gains now {est.gains.tolist()}'
                                       + (f'; {note}' if note else ''))

    def _check_noise(self, est) -> None:
        check_estimate_noise(self.arm, est, self.kd, self.sigma, self.sample_period)
        if est.name in LINEAR_ESTIMATORS:
            check_delay_margin(f'{est.name} gains {est.gains.tolist()}', self.arm, self.kp,
                               self.kd, est.name, est.gains, self.sample_period,
                               self.control_rate, self.sigma, self.max_loop_delay)

    # -- messages ------------------------------------------------------------------------------
    # -- lockstep: efforts at their ticks, samples once every tick before them is in --------
    def _on_ack(self, msg: Header) -> None:
        self._acks.append((stamp_to_seconds(msg.stamp), msg.frame_id == 'commanded'))
        self._match_commands()

    def _match_commands(self) -> None:
        # the k-th command is the k-th commanded tick's (both topics keep their order)
        while self._acks and (not self._acks[0][1] or self._cmds):
            t, commanded = self._acks.popleft()
            if commanded:
                self._add_effort(t, self._cmds.popleft())
            self._acked_until = t
        self._drain_samples()

    def _drain_samples(self) -> None:
        rate = self.control_rate
        while self._samples:
            msg, info = self._samples[0]
            t = stamp_to_seconds(msg.header.stamp)
            last_tick = (math.ceil(t * rate - 1e-6) - 1) / rate   # s, the last tick before t
            if self._acked_until is None or self._acked_until < last_tick - 1e-9:
                return
            self._samples.popleft()
            self._take_joint_state(msg, info)

    def _on_command(self, data) -> None:
        """Take an effort command's data (N m, joint order)."""
        if self.lockstep:
            tau = self.pipeline.checked_effort(data)
            if tau is None:
                # refused (another publisher's: the controller sends none such), it is no
                # tick's command: the k-th taken stays the k-th commanded tick's
                self._warn_rejected()
                return
            self._cmds.append(tau)
            self._match_commands()
            return
        self._add_effort(ns_to_seconds(now_ns(self)), data)

    def _unreadable(self, topic: str) -> None:
        self.pipeline.reject('unreadable', f'{topic}: bytes no CDR reader takes')
        self._warn_rejected()

    def _add_effort(self, t: float, data) -> None:
        if self.pipeline.add_effort(t, data):
            self.effort_times.append(t)
        else:
            self._warn_rejected()

    def _on_joint_state(self, msg: ReceivedJointState, info: dict) -> None:
        if self.lockstep:
            self._samples.append((msg, info))
            self._drain_samples()
            return
        self._take_joint_state(msg, info)

    def _take_joint_state(self, msg: ReceivedJointState, info: dict) -> None:
        received = ns_to_seconds(now_ns(self))
        if self.lockstep:
            # received when it was sampled: this node's own clock follows /clock through
            # rclpy's best-effort, depth-1 subscription, which can lag the arm's or have
            # taken nothing yet (time 0: the first samples out by more than max_clock_skew),
            # and what the estimator takes must not depend on it
            received = stamp_to_seconds(msg.header.stamp)
        doubled = self.sources.update(received, info.get('publication_sequence_number'),
                                      msg.name)
        if doubled:
            self.get_logger().error(f'joint_states: joint {", ".join(doubled)} published by '
                                    'more than one source', throttle_duration_sec=1.0)
        est = self.pipeline.add_joint_state(stamp_to_seconds(msg.header.stamp), msg.name,
                                            msg.position, received, msg.effort)
        if est is None:
            self._warn_rejected()
            if self.lockstep:
                self.pub_sample_ack.publish(Header(stamp=msg.header.stamp, frame_id='refused'))
            return
        self.estimated += 1
        if est.restart:
            self.get_logger().info(f'estimator restarted ({est.restart}) at {est.t:.6f} s')
        if not self.active:
            return   # estimating on, publishing nothing
        # effort: the model error torque d^ of an estimator that has one (model_kf), which the
        # controller can cancel (its disturbance_feedforward); empty otherwise
        data = encode_joint_state(stamp_to_ns(msg.header.stamp), self.arm.joint_names, est.q,
                                  est.v, () if est.d is None else est.d)
        self.pub.publish(data)
        for sink in self.estimate_sinks:
            sink(data)
        self.published += 1
        self.health.tick()

    def _warn_rejected(self) -> None:
        reason = self.pipeline.last_rejection.split(' ')[0]
        if reason in HINTS and reason not in self._hinted:
            self._hinted.add(reason)
            self.get_logger().error(f'joint_states {reason}: {HINTS[reason]}')
        rejected = self.pipeline.rejected
        self.get_logger().warn(
            f'rejected: {self.pipeline.last_rejection} ({sum(rejected.values())} so far: '
            f'{dict(rejected)})', throttle_duration_sec=1.0)

    def _health(self):
        pipe = self.pipeline
        values = {'estimates': self.published, 'rejected': dict(pipe.rejected),
                  'events': dict(pipe.events), 'estimator': pipe.estimator.name,
                  'effort_stale': pipe.effort_stale}
        if pipe.stuck.stuck:
            return ERROR, f'stuck sensor on {", ".join(pipe.stuck.stuck)}', values
        if self.sources.flagged:
            return ERROR, f'two sources publish {", ".join(self.sources.flagged)}', values
        if pipe.past_limit:
            return WARN, f'past the URDF limits: {pipe.past_limit}', values
        if pipe.effort_stale:
            return WARN, 'no fresh effort: kinematic fallback', values
        if pipe.rejected:
            return WARN, f'{sum(pipe.rejected.values())} rejected', values
        if not self.active:
            return OK, f'{self.state_label}: estimating, publishing nothing', values
        return OK, 'running', values

    def on_activate(self, state):
        """Publish the estimates."""
        self.health.expect(1.0 / self.sample_period)
        self.get_logger().info('active: publishing joint_states_estimated')
        return super().on_activate(state)

    def on_deactivate(self, state):
        """Publish nothing (the estimator runs on)."""
        self.health.expect(0.0)   # no output expected: the rate is not checked
        self.get_logger().info('inactive: publishing nothing')
        return super().on_deactivate(state)

    def destroy_node(self):
        """Log what was estimated and rejected, then destroy the node."""
        if self.pipeline is None:   # never configured, or cleaned up
            log_final(self, f'published {self.published} estimates; {self.state_label}')
            return super().destroy_node()
        log_final(self, f'published {self.published} estimates; rejected '
                  f'{dict(self.pipeline.rejected) or 0}; events '
                  f'{dict(self.pipeline.events) or 0}; {self.health.closing()}')
        return super().destroy_node()


def main(args=None) -> int:
    """Run the observer node; ``args`` is the command line without the program name."""
    return run_node(PROG, ObserverNode, SUMMARY, PARAMS, args)


if __name__ == '__main__':
    import sys
    sys.exit(main())
