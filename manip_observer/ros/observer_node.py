"""
The velocity estimator node: joint_states (+ effort commands) -> joint_states_estimated.

Every message goes through :class:`~manip_observer.runtime.pipeline.EstimationPipeline`, the one
validation and estimation path the bag replay and the offline experiment use too. Effort
commands hold from their receipt time on the node's ROS clock; joint states are taken at their
``header.stamp``. Joints are matched by name: any order, extra joints ignored.

The pipeline's guards (:class:`~manip_observer.runtime.pipeline.Guards`) are the node's parameters:
positions outside the URDF limits and outliers are rejected and counted, efforts clamped to
the URDF limits, a stale effort hands over to the kinematic fallback, an estimate beyond
``max_velocity`` restarts the estimator, a stuck sensor is an ERROR on ``/diagnostics``. The
pipeline's settings are :func:`~manip_observer.config.params.pipeline_settings` of the node's
parameters, as replay_bag's are of the file's observer section.

The loop checks (gains whose noise torque through K_d would exceed half the effort limit, or
whose delay margin is below 2 x ``max_loop_delay``) run on the controller node's own ``kp``,
``kd`` and ``control_rate``, read from it and followed on ``/parameter_events``: a change of the
controller's gains runs them again (an ERROR on ``/diagnostics`` when they fail), a change of
this node's gains is refused when they fail. With no controller (estimates only) they are
skipped.

A managed (lifecycle) node, ``~/change_state`` and ``~/get_state``: configure reads the URDF
and the parameters and builds the pipeline, cleanup drops it; ``autostart`` goes to active by
itself. An inactive observer publishes nothing but goes on estimating, so that it publishes a
settled estimate from its activation on (a lockstep arm's clock waits for the estimates: a
lockstep run needs it active).
"""

from collections import deque
import math
from typing import Callable, List, Optional

import numpy as np
from rcl_interfaces.msg import Parameter as RosParameter, ParameterEvent, SetParametersResult
from rcl_interfaces.srv import GetParameters
from rclpy.clock import Clock, ClockType
from rclpy.parameter import Parameter
from rclpy.qos import qos_profile_parameter_events
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, Header

from .diagnostics import ERROR, Health, log_final, OK, WARN
from .managed import ManagedNode
from .messages import now_ns, raw_subscription, ReceivedJointState, stamp_to_seconds
from .parameters import declare, declare_guard_values, declare_shared, load_arm_from_params
from .qos import QOS_DEPTH, stream_qos
from .run import run_node
from ..bag.bagfile import stamp_to_ns
from ..bag.cdr import encode_joint_state
from ..config.params import (estimator_options, gains_key, gains_keys, option_keys,
                             pipeline_settings)
from ..config.tables import NODES
from ..core.clock import ns_to_seconds
from ..core.model import ModelError, per_joint
from ..core.monitors import SourceTracker
from ..core.safety import check_estimate_noise
from ..core.validation import HINTS
from ..estimators import make_estimator
from ..runtime.loop_margin import check_delay_margin, LINEAR_ESTIMATORS
from ..runtime.pipeline import EstimationPipeline

#: the node whose gains close the loop (in this node's namespace), and the keys read from it
CONTROLLER_NODE = 'controller'
LOOP_KEYS = ('kp', 'kd', 'control_rate')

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
        self.arm = load_arm_from_params(
            self, description=self.description(), description_is_arm=self.description_is_arm)
        spec = {s.name: s for s in PARAMS}
        name = declare(self, spec['estimator'])
        # the observer section as the node has it: the one input of pipeline_settings, as the
        # parameter file's section is replay_bag's, tune_estimator's and run_experiment's
        section = {'estimator': name, **declare_guard_values(self, self.arm)}
        for key in ('sample_period', 'position_noise_stddev_deg'):
            section[key] = declare_shared(self, key)
        for key in (*option_keys(), 'max_gap', 'effort_source', 'effort_timeout',
                    'stuck_timeout'):
            section[key] = declare(self, spec[key])
        self.sample_period = section['sample_period']  # s
        self.gains_key = gains_key(name)
        defaults = make_estimator(name, self.arm, period=self.sample_period,
                                  **estimator_options(name, section)).default_gains()
        for key in gains_keys():
            section[key] = declare(self, spec[key],
                                   defaults.tolist() if key == self.gains_key else None)
        settings = pipeline_settings(self.arm, section)
        self.effort_source = settings.effort_source
        self.sigma = settings.guards.noise_stddev  # rad
        self.control_rate = declare_shared(self, 'control_rate')  # Hz
        self.max_loop_delay = declare_shared(self, 'max_loop_delay')  # s
        self._watch_controller()
        self.pipeline = settings.build(self.arm)
        self._check_noise(self.pipeline.estimator)
        effective = self.pipeline.estimator.gains.tolist()
        gains = settings.gains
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
            f'URDF from {self.urdf_from}: joints {", ".join(self.arm.joint_names)}; '
            + ('the water in the model; ' if self.arm.water is not None else '')
            + f'estimator {name}, '
            f'gains {effective}{"; " + note if note else ""}; effort from {self.effort_source}; '
            f'loop checks (delay margin, noise through kd): on the kp, kd and control_rate of '
            f'{self._controller_name} once it runs; until then (an estimates-only run) skipped')

    # -- the controller's gains: the loop this estimator is in -----------------------------------
    def _watch_controller(self) -> None:
        """
        Follow the controller's kp, kd and control_rate, for the loop checks.

        The controller owns its gains and may change them live; parameter events carry every
        change (and its declarations) to any node, so the checks here follow the gains the
        controller runs, not a copy that can drift from them. One that started before this
        node is asked once, on its get_parameters service, until it answers.
        """
        ns = self.get_namespace().rstrip('/')
        self._controller_name = f'{ns}/{CONTROLLER_NODE}'
        #: the controller's kp, kd (per joint) and control_rate (Hz); None until it is seen
        self.loop: Optional[dict] = None
        #: the loop checks' verdict on the controller's latest gains ('' = passed or not run)
        self.loop_error = ''
        self.loop_checks = 0   # how often the loop checks ran on a controller's gains
        self._loop_values: dict = {}
        self.sub_events = self.create_subscription(
            ParameterEvent, '/parameter_events', self._on_parameter_event,
            qos_profile_parameter_events)
        self._ask = self.create_client(GetParameters, f'{self._controller_name}/get_parameters')
        self._asked = False
        wall = Clock(clock_type=ClockType.STEADY_TIME)   # on a lockstep /clock as well
        ask_period = 0.5  # seconds between looks for a running controller
        self._ask_timer = self.create_timer(ask_period, self._ask_controller, clock=wall)

    def _ask_controller(self) -> None:
        if self.loop is not None:
            self._ask_timer.cancel()
            return
        if self._asked or not self._ask.service_is_ready():
            return
        self._asked = True
        future = self._ask.call_async(GetParameters.Request(names=list(LOOP_KEYS)))
        future.add_done_callback(self._on_controller_parameters)

    def _on_controller_parameters(self, future) -> None:
        self._asked = False
        result = future.result()
        if result is not None and len(result.values) == len(LOOP_KEYS):
            self._take_loop_values(dict(zip(LOOP_KEYS, result.values)))

    def _on_parameter_event(self, event: ParameterEvent) -> None:
        if event.node != self._controller_name:
            return
        values = {p.name: p.value for p in (*event.new_parameters, *event.changed_parameters)
                  if p.name in LOOP_KEYS}
        if values:
            self._take_loop_values(values)

    def _take_loop_values(self, values: dict) -> None:
        for key, value in values.items():
            value = Parameter.from_parameter_msg(RosParameter(name=key, value=value)).value
            if value is not None and (key == 'control_rate' or len(value)):
                self._loop_values[key] = value
        got = self._loop_values
        if not all(k in got for k in LOOP_KEYS) or self.pipeline is None:
            return
        try:
            loop = {'kp': per_joint(list(got['kp']), self.arm.joint_names, 'kp'),
                    'kd': per_joint(list(got['kd']), self.arm.joint_names, 'kd'),
                    'control_rate': float(got['control_rate'])}
        except ModelError as exc:
            self.get_logger().error(f'{self._controller_name}: {exc}; loop checks not run')
            return
        if self.loop is not None and all(np.array_equal(loop[k], self.loop[k])
                                         for k in LOOP_KEYS):
            return
        self.loop = loop
        self.loop_checks += 1
        try:
            self._check_noise(self.pipeline.estimator)
        except ModelError as exc:
            self.loop_error = str(exc)
            self.get_logger().error(f'loop check on the kp of {self._controller_name}: '
                                    f'{loop["kp"].tolist()}, kd {loop["kd"].tolist()}: {exc}')
            return
        self.loop_error = ''
        self.get_logger().info(f'loop checks passed on the kp of {self._controller_name}: '
                               f'{loop["kp"].tolist()}, kd {loop["kd"].tolist()}, '
                               f'{loop["control_rate"]:g} Hz')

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
        """Check ``est`` in the controller's loop; nothing to check without a controller."""
        loop = self.loop
        if loop is None:
            return
        check_estimate_noise(self.arm, est, loop['kd'], self.sigma, self.sample_period)
        if est.name in LINEAR_ESTIMATORS:
            check_delay_margin(f'{est.name} gains {est.gains.tolist()}', self.arm, loop['kp'],
                               loop['kd'], est.name, est.gains, self.sample_period,
                               loop['control_rate'], self.sigma, self.max_loop_delay)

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
        if self.loop_error:
            return ERROR, f'loop check on the controller gains: {self.loop_error}', values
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
