"""
The trajectory-tracking controller of eq. (6) as a node.

    tau = H(q) q_d'' + C(q, v) q_d' + F q_d' + g(q) - K_d (v - q_d') - K_p (q - q_d)      (6)

q is the latest ``joint_states`` measurement, v the latest ``joint_states_estimated`` velocity
(held between estimates). The controller starts on the first estimate: the rest-to-rest quintic
move runs from the measured position then to ``goal_position``, starting ``move_start`` seconds
later. Commands are limited to the URDF effort limits; a non-finite one is never sent.
"""

from collections import Counter
from typing import Optional

import numpy as np
from rcl_interfaces.msg import SetParametersResult
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from .config import is_shipped_urdf, per_joint_or_default, PUMA_GOAL, PUMA_KD, PUMA_KP
from .controller import ComputedTorqueController, NonFiniteEffort
from .model import per_joint
from .ros_common import (declare, joint_state, load_arm_from_params, log_final, now_ns,
                         ns_to_seconds, ns_to_stamp, ParamSpec, QOS_DEPTH, run_node,
                         SHARED_PARAMS, stamp_to_seconds)
from .trajectory import QuinticTrajectory
from .validation import JointStateValidator

PROG = 'controller_node'
SUMMARY = """\
Computed-torque trajectory tracking, eq. (6) (node controller): joint_states (measured q) and
joint_states_estimated (velocity estimate) in; effort_controller/commands
(std_msgs/Float64MultiArray, joints order, limited to the URDF effort limits) and
desired_joint_states (q_d, q_d', feed-forward effort) out, at control_rate. Starts on the first
estimate with a rest-to-rest quintic move from the measured position to goal_position."""

PARAMS = SHARED_PARAMS + (
    ParamSpec('kp', Parameter.Type.DOUBLE_ARRAY,
              'N m/rad per joint (or one for all), K_p of eq. (6), > 0', read_only=False,
              default_doc='[100.0, 500.0] (the paper) on the shipped PUMA URDF, 100 per joint '
              'otherwise'),
    ParamSpec('kd', Parameter.Type.DOUBLE_ARRAY,
              'N m s/rad per joint (or one for all), K_d of eq. (6), >= 0', read_only=False,
              default_doc='[55.0, 48.0] on the shipped PUMA URDF, 2 sqrt(K_p H_ii(0)) '
              '(critically damped) otherwise'),
    ParamSpec('control_rate', Parameter.Type.DOUBLE, 'Hz, the control loop rate', 250.0,
              low=1.0, high=10000.0),
    ParamSpec('goal_position', Parameter.Type.DOUBLE_ARRAY,
              'rad per joint (or one for all), the end of the quintic move',
              default_doc='[1.0, 1.5] on the shipped PUMA URDF, the start position (hold) '
              'otherwise'),
    ParamSpec('move_start', Parameter.Type.DOUBLE,
              's after the first estimate at which the move starts', 1.0, low=0.0, high=3600.0),
    ParamSpec('move_duration', Parameter.Type.DOUBLE, 's, duration T of the quintic move', 3.0,
              low=1e-3, high=3600.0),
)

#: s; a measurement older than the last one by more than this is taken as a restart
MAX_BACKWARD = 1.0


class ControllerNode(Node):
    """Track the quintic move with eq. (6) on the measured position and estimated velocity."""

    def __init__(self, **kwargs):
        """
        Create the node from its parameters.

        :param kwargs: passed to ``rclpy.node.Node`` (e.g. ``context``, ``parameter_overrides``)
        :raises ModelError: on an unusable URDF, joint list or per-joint list
        :raises ParamError: on a bad parameter value
        """
        super().__init__('controller', **kwargs)
        arm = self.arm = load_arm_from_params(self)
        n = arm.nv
        spec = {s.name: s for s in PARAMS}
        puma = is_shipped_urdf(arm.source) and arm.joint_names == ['shoulder', 'elbow']
        if puma:
            kp_default, kd_default, goal_default = PUMA_KP, PUMA_KD, PUMA_GOAL
        else:
            kp_default = (100.0,) * n
            h0 = arm.inertia(np.clip(np.zeros(n), arm.lower_limit, arm.upper_limit))
            kd_default = tuple(np.round(2.0 * np.sqrt(100.0 * np.diag(h0)), 1))
            goal_default = ()
        kp = per_joint_or_default(declare(self, spec['kp'], list(kp_default)), n, PUMA_KP)
        kd = per_joint_or_default(declare(self, spec['kd'], list(kd_default)), n, PUMA_KD)
        self.controller = ComputedTorqueController(arm, kp or kp_default, kd or kd_default)
        for name, used, given in (('kp', self.controller.kp, kp),
                                  ('kd', self.controller.kd, kd)):
            if given is None or list(given) != used.tolist():
                # make the parameter say what is used (e.g. the PUMA's values on another arm)
                self.set_parameters([Parameter(name, Parameter.Type.DOUBLE_ARRAY, used.tolist())])
        self.control_rate = declare(self, spec['control_rate'])
        goal = per_joint_or_default(declare(self, spec['goal_position'], list(goal_default)), n,
                                    PUMA_GOAL)
        self.goal: Optional[np.ndarray] = None
        if goal:
            self.goal = per_joint(goal, arm.joint_names, 'goal_position')
        self.move_start = declare(self, spec['move_start'])
        self.move_duration = declare(self, spec['move_duration'])

        self._meas = JointStateValidator(arm.joint_names, MAX_BACKWARD)
        self._est = JointStateValidator(arm.joint_names, MAX_BACKWARD)
        self.q: Optional[np.ndarray] = None   # rad, latest measurement
        self.v: Optional[np.ndarray] = None   # rad/s, latest estimate
        self.trajectory: Optional[QuinticTrajectory] = None
        self.rejected: Counter = Counter()
        self.published = 0

        self.pub_cmd = self.create_publisher(
            Float64MultiArray, 'effort_controller/commands', QOS_DEPTH)
        self.pub_des = self.create_publisher(JointState, 'desired_joint_states', QOS_DEPTH)
        self.sub_js = self.create_subscription(
            JointState, 'joint_states', self._on_joint_state, QOS_DEPTH)
        self.sub_est = self.create_subscription(
            JointState, 'joint_states_estimated', self._on_estimate, QOS_DEPTH)
        timer_period = 1.0 / self.control_rate  # seconds
        self.timer = self.create_timer(timer_period, self._on_tick)
        self.add_on_set_parameters_callback(self._check_parameters)
        self.add_post_set_parameters_callback(self._apply_parameters)
        self.get_logger().info(
            f'{arm.source}: joints {", ".join(arm.joint_names)}; kp {self.controller.kp.tolist()}'
            f', kd {self.controller.kd.tolist()}, {self.control_rate:g} Hz')

    # -- parameters ----------------------------------------------------------------------------
    def _gains_after(self, params) -> ComputedTorqueController:
        kp, kd = self.controller.kp, self.controller.kd
        for p in params:
            if p.name == 'kp':
                kp = list(p.value or [])
            elif p.name == 'kd':
                kd = list(p.value or [])
        return ComputedTorqueController(self.arm, kp, kd)

    def _check_parameters(self, params) -> SetParametersResult:
        try:
            self._gains_after(params)
        except ValueError as exc:  # ModelError is a ValueError
            return SetParametersResult(successful=False, reason=str(exc))
        return SetParametersResult(successful=True)

    def _apply_parameters(self, params) -> None:
        if any(p.name in ('kp', 'kd') for p in params):
            self.controller = self._gains_after(params)
            self.get_logger().info(f'kp now {self.controller.kp.tolist()}, '
                                   f'kd {self.controller.kd.tolist()}')

    # -- messages ------------------------------------------------------------------------------
    def _on_joint_state(self, msg: JointState) -> None:
        verdict = self._meas.check(stamp_to_seconds(msg.header.stamp), msg.name, msg.position)
        if verdict.ok:
            self.q = verdict.q
        else:
            self._reject('joint_states_' + verdict.reason, verdict.detail)

    def _on_estimate(self, msg: JointState) -> None:
        verdict = self._est.check(stamp_to_seconds(msg.header.stamp), msg.name, msg.velocity)
        if not verdict.ok:
            self._reject('estimate_' + verdict.reason, verdict.detail)
            return
        self.v = verdict.q
        if self.trajectory is None and self.q is not None:
            t0 = ns_to_seconds(now_ns(self)) + self.move_start
            goal = self.q if self.goal is None else self.goal
            self.trajectory = QuinticTrajectory(self.q.copy(), goal, t0, self.move_duration)
            self.get_logger().info(f'first estimate: moving from {self.q.tolist()} to '
                                   f'{np.asarray(goal).tolist()} in {self.move_start:g} s')

    def _reject(self, reason: str, detail: str) -> None:
        self.rejected[reason] += 1
        self.get_logger().warn(f'{reason} ({detail}); {sum(self.rejected.values())} rejected '
                               f'so far', throttle_duration_sec=1.0)

    def _on_tick(self) -> None:
        if self.trajectory is None:
            return  # not started: the arm is held by whatever holds it
        t_ns = now_ns(self)
        qd, qd_dot, qd_ddot = self.trajectory.sample(ns_to_seconds(t_ns))
        try:
            with np.errstate(over='ignore', invalid='ignore'):  # a non-finite tau is refused
                tau, ff = self.controller.compute(self.q, self.v, qd, qd_dot, qd_ddot)
        except NonFiniteEffort as exc:
            self.rejected['non_finite_effort'] += 1
            self.get_logger().error(f'{exc}: not sent ({self.rejected["non_finite_effort"]} '
                                    'so far)', throttle_duration_sec=1.0)
            return
        self.pub_cmd.publish(Float64MultiArray(data=tau.tolist()))
        self.pub_des.publish(joint_state(self.arm.joint_names, ns_to_stamp(t_ns), qd, qd_dot,
                                         ff))
        self.published += 1

    def destroy_node(self):
        """Log what was sent and rejected, then destroy the node."""
        log_final(self, f'sent {self.published} commands; rejected {dict(self.rejected) or 0}')
        return super().destroy_node()


def main(args=None) -> int:
    """Run the controller node; ``args`` is the command line without the program name."""
    return run_node(PROG, ControllerNode, SUMMARY, PARAMS, args)


if __name__ == '__main__':
    import sys
    sys.exit(main())
