"""Goals at run time and the managed (lifecycle) nodes, live: one lockstep run for most checks."""

from pathlib import Path

from builtin_interfaces.msg import Duration
from diagnostic_msgs.msg import DiagnosticArray
from lifecycle_msgs.msg import Transition
from lifecycle_msgs.srv import ChangeState, GetState
from manip_observer.config.paths import default_urdf
from manip_observer.config.tables import ParamError
from manip_observer.core.model import ModelError
from manip_observer.ros.controller_node import ControllerNode
from manip_observer.ros.messages import joint_state, ns_to_stamp, stamp_to_seconds
from manip_observer.ros.observer_node import ObserverNode
from manip_observer.ros.sim_arm_node import SimArmNode
import numpy as np
import pytest
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, QoSProfile
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, String
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

pytestmark = pytest.mark.timeout(240)

ROOT = Path(__file__).resolve().parent.parent
WAIT = 60.0   # s of wall time for a few s of simulated time: lockstep goes as fast as it can


def trajectory(names, rows) -> JointTrajectory:
    """Return a goal: joint names and (positions, time_from_start in s) rows."""
    msg = JointTrajectory(joint_names=list(names))
    for q, t in rows:
        ns = int(round(t * 1e9))
        msg.points.append(JointTrajectoryPoint(
            positions=[float(x) for x in q],
            time_from_start=Duration(sec=ns // 10**9, nanosec=ns % 10**9)))
    return msg


class Run:
    """The three nodes in lockstep on the shipped parameter file, and what the tester sees."""

    def __init__(self, ros):
        """Start the nodes; the start-up move runs 0.3 s after the first estimate for 3 s."""
        self.ros = ros
        from_file = ['--ros-args', '--params-file', str(ROOT / 'config' / 'manip_observer.yaml'),
                     '-p', 'use_sim_time:=true']
        self.sim = ros.add(SimArmNode(context=ros.context, cli_args=from_file + [
            '-p', 'sim_arm:lockstep:=true']))
        self.obs = ros.add(ObserverNode(context=ros.context, cli_args=from_file + [
            '-p', 'observer:lockstep:=true']))
        self.ctl = ros.add(ControllerNode(context=ros.context, cli_args=from_file + [
            '-p', 'move_start:=0.3', '-p', 'move_duration:=3.0',
            '-p', 'controller:lockstep:=true']))
        self.true = ros.collect(JointState, 'joint_states_true')
        self.cmds = ros.collect(Float64MultiArray, 'effort_controller/commands')
        self.desired = ros.collect(JointState, 'desired_joint_states')
        self.change = ros.tester.create_client(ChangeState, 'controller/change_state')
        self.get = ros.tester.create_client(GetState, 'controller/get_state')
        self.diag = ros.collect(DiagnosticArray, '/diagnostics')
        self.goal = ros.publisher(JointTrajectory, 'controller/joint_trajectory')

    def now(self) -> float:
        """Return the simulated time of the latest sample (s)."""
        return stamp_to_seconds(self.true[-1].header.stamp) if self.true else 0.0

    def until(self, t: float) -> None:
        """Run until the arm has sampled simulated time ``t`` (s)."""
        assert self.ros.spin_until(lambda: self.now() >= t, WAIT), (t, self.now())

    def q_at(self, t: float) -> np.ndarray:
        """Return the true position sampled nearest to ``t`` (rad)."""
        stamps = np.array([stamp_to_seconds(m.header.stamp) for m in self.true])
        return np.array(self.true[int(np.argmin(np.abs(stamps - t)))].position)

    def call(self, client, request):
        """Call a service of the controller and return its response (bounded wait)."""
        assert self.ros.spin_until(client.service_is_ready, 10.0)
        future = client.call_async(request)
        assert self.ros.spin_until(future.done, 10.0)
        return future.result()

    def transition(self, label: str) -> bool:
        """Ask the controller for a lifecycle transition; return whether it was made."""
        return self.call(self.change, ChangeState.Request(
            transition=Transition(label=label))).success

    def state(self) -> str:
        """Return the controller's lifecycle state, by ~/get_state."""
        return self.call(self.get, GetState.Request()).current_state.label

    def last_command_time(self) -> float:
        """Return the simulated time of the latest command (its desired state's stamp, s)."""
        return stamp_to_seconds(self.desired[-1].header.stamp)

    def q(self) -> np.ndarray:
        """Return the latest true position (rad)."""
        return np.array(self.true[-1].position)


def deg(x) -> float:
    return float(np.degrees(np.max(np.abs(x))))


def test_goals_on_the_live_loop(ros):
    run = Run(ros)
    ctl = run.ctl
    assert ros.spin_until(lambda: ctl.trajectory is not None, 10.0)
    run.until(ctl.trajectory.t_end + 0.5)
    assert deg(run.q() - [1.0, 1.5]) < 0.5   # the start-up move, as launch.sh runs it

    # five bad goals: each refused whole with one reason, the arm going on with what it was doing
    q_before, n_cmds = run.q(), len(run.cmds)
    names = ['elbow', 'shoulder']
    bad = [trajectory(names, [([0.9, float('nan')], 2.0)]),
           trajectory(['elbow', 'wrist'], [([0.9, 0.6], 2.0)]),
           trajectory(names, [([0.9, 4.0], 2.0)]),
           trajectory(names, [([0.9, 0.6], 2.0), ([0.5, 0.2], 2.0)]),
           trajectory(names, [([0.9, 0.6, 0.1], 2.0)])]
    for i, msg in enumerate(bad):
        run.goal.publish(msg)
        assert ros.spin_until(lambda: ctl.goals['refused'] == i + 1, 10.0), i
    assert '3 positions for 2 joints' in ctl.last_refusal
    run.until(run.now() + 0.5)
    assert deg(run.q() - q_before) < 0.5
    assert len(run.cmds) > n_cmds + 100 and ctl.supervisor.mode == 'tracking'
    assert not ctl.goals['accepted']
    # the latest refusal on /diagnostics
    assert ros.spin_until(lambda: any(
        kv.key == 'last_goal_refusal' and '3 positions' in kv.value
        for a in run.diag for s in a.status for kv in s.values), WAIT)

    # the goal of the issue: joints in another order, two points, feasible as given
    run.goal.publish(trajectory(names, [([0.9, 0.6], 2.0), ([0.5, 0.2], 4.0)]))
    assert ros.spin_until(lambda: ctl.goals['accepted'] == 1, 10.0)
    t0 = ctl.trajectory.t0
    assert ctl.trajectory.t_end == pytest.approx(t0 + 4.0)   # not time-scaled
    run.until(t0 + 6.0)
    first, last = deg(run.q_at(t0 + 2.0) - [0.6, 0.9]), deg(run.q() - [0.2, 0.5])
    print(f'goal: first point within {first:.3f} deg, the end {last:.3f} deg 2 s after it')
    # lockstep: the same run on any machine (0.117 and 0.038 deg). The bounds are the offline
    # closed loop's on the same settings (test_nodes' reference, 10 noise seeds): its largest
    # tracking error on the start-up move, faster than this goal's (1.0 / 1.5 rad in 3 s
    # against 0.4 / 0.6 rad in 2 s), 0.243 deg; at rest 1.2 s after its end, 0.061 deg
    assert first < 0.25 and last < 0.1, (first, last)

    # goal_position while running: a move from the present desired state; outside: refused
    result = ctl.set_parameters([Parameter('goal_position', value=[4.0, 0.0])])[0]
    assert not result.successful and 'outside its URDF limits' in result.reason
    assert ctl.set_parameters([Parameter('goal_position', value=[0.8, 1.0])])[0].successful
    assert ctl.goals['accepted'] == 2
    run.until(ctl.trajectory.t_end + 1.0)
    assert deg(run.q() - [0.8, 1.0]) < 0.5

    # a goal stamped in the future starts then, the arm going on until then
    future = trajectory(names, [([1.2, 0.9], 1.0)])
    t_stamp = run.now() + 0.5
    future.header.stamp = ns_to_stamp(int(round(t_stamp * 1e9)))
    before = ctl.trajectory
    run.goal.publish(future)
    assert ros.spin_until(lambda: ctl.goals['accepted'] == 3, 10.0)
    assert ctl.trajectory is before and ctl.supervisor.pending is not None
    run.until(t_stamp + 0.1)
    assert ctl.trajectory.t0 == pytest.approx(t_stamp, abs=1e-6)
    run.until(ctl.trajectory.t_end + 0.5)
    assert deg(run.q() - [0.9, 1.2]) < 0.5

    # an empty goal during a move: a smooth stop where the desired state is
    run.goal.publish(trajectory(names, [([1.2, 0.4], 3.0)]))
    assert ros.spin_until(lambda: ctl.goals['accepted'] == 4, 10.0)
    run.until(ctl.trajectory.t0 + 1.0)
    run.goal.publish(JointTrajectory())
    assert ros.spin_until(lambda: ctl.goals['accepted'] == 5, 10.0)
    stop = ctl.trajectory
    assert stop.t_end < stop.t0 + 1.0
    run.until(stop.t_end + 0.5)
    assert deg(run.q() - stop.q_goal) < 0.5 and deg(run.true[-1].velocity) < 1.0
    assert not ctl.rejected and not run.obs.pipeline.rejected and not run.sim.rejected
    assert ctl.supervisor.trips == 0 and not ctl.supervisor.log[1:]

    # the managed controller: deactivate at rest, then no command 0.2 s later
    assert run.state() == 'active'
    assert run.transition('deactivate') and run.state() == 'inactive'
    t_off = run.now()
    run.until(t_off + 0.2)
    n_cmds, q_off = len(run.cmds), run.q()
    run.until(t_off + 1.2)   # an inactive controller still acknowledges the lockstep ticks
    assert len(run.cmds) == n_cmds and run.last_command_time() < t_off + 0.2
    # goals and parameter changes refused while inactive, with the reason
    run.goal.publish(trajectory(names, [([1.5, 1.0], 3.0)]))
    assert ros.spin_until(lambda: 'inactive' in ctl.last_refusal, 10.0)
    result = ctl.set_parameters([Parameter('goal_position', value=[1.0, 1.5])])[0]
    assert not result.successful and 'inactive' in result.reason
    # an impossible transition: refused, the node in its state
    assert not run.transition('deactivate') and run.state() == 'inactive'

    # activate: commands again within 0.5 s, holding where the arm is (under 1 deg of motion)
    t_on, n_desired = run.now(), len(run.desired)
    assert run.transition('activate') and run.state() == 'active'
    assert ros.spin_until(lambda: len(run.desired) > n_desired, WAIT)
    first = stamp_to_seconds(run.desired[n_desired].header.stamp) - t_on
    run.until(t_on + 1.0)
    held = deg(run.q() - q_off)
    print(f'activated: commands from {first:.3f} s, moved {held:.3f} deg')
    assert first < 0.5
    assert held < 1.0

    # deactivate mid-move: the arm brought to rest before the commands end
    run.goal.publish(trajectory(names, [([2.0, 0.3], 3.0)]))
    assert ros.spin_until(lambda: ctl.goals['accepted'] == 6, 10.0)
    run.until(ctl.trajectory.t0 + 1.5)
    assert np.max(np.abs(run.true[-1].velocity)) > 0.2   # moving
    assert run.transition('deactivate') and run.state() == 'inactive'
    assert ros.spin_until(lambda: ctl._stopping is None, WAIT)
    t_last = run.last_command_time()
    run.until(t_last + 0.5)
    stamps = np.array([stamp_to_seconds(m.header.stamp) for m in run.true])
    at_end = run.true[int(np.argmin(np.abs(stamps - t_last)))]
    print(f'deactivated mid-move: commands ended at {np.abs(at_end.velocity)} rad/s')
    assert np.max(np.abs(at_end.velocity)) < 0.05
    assert deg(run.q() - at_end.position) < 0.5   # and it stays there

    # activated again while a deactivate's stop is under way: the stop goes on, commanded
    assert run.transition('activate')
    run.goal.publish(trajectory(names, [([1.2, 0.9], 3.0)]))
    assert ros.spin_until(lambda: ctl.goals['accepted'] == 7, 10.0)
    run.until(ctl.trajectory.t0 + 1.5)
    assert run.transition('deactivate') and ctl._stopping is not None
    stop = ctl.trajectory
    assert run.transition('activate') and ctl.trajectory is stop
    run.until(stop.t_end + 0.5)
    assert ctl.trajectory is stop and np.max(np.abs(run.true[-1].velocity)) < 0.05

    # cleanup, configure and activate again: holding where the arm is, not the start-up move
    assert run.transition('deactivate') and run.transition('cleanup')
    assert run.state() == 'unconfigured'
    assert run.transition('configure') and run.state() == 'inactive'
    assert run.transition('activate') and run.state() == 'active'
    n_cmds, t_on, q_on = len(run.cmds), run.now(), run.q()
    assert ros.spin_until(lambda: len(run.cmds) > n_cmds + 200, WAIT)
    assert deg(run.q() - q_on) < 1.0 and ctl.supervisor.mode == 'tracking'
    assert run.transition('shutdown') and run.state() == 'finalized'


def test_a_managed_controller_without_autostart_waits_and_a_bad_configure_is_refused(ros):
    with pytest.raises(ParamError, match='kp'):   # autostart: the constructor says it, once
        ControllerNode(context=ros.context, parameter_overrides=[
            Parameter('kp', value=[-1.0, 1.0])])
    ctl = ros.add(ControllerNode(context=ros.context, parameter_overrides=[
        Parameter('autostart', value=False), Parameter('kp', value=[-1.0, 1.0])]))
    assert ctl.state_label == 'unconfigured' and ctl.supervisor is None
    change = ros.tester.create_client(ChangeState, 'controller/change_state')
    assert ros.spin_until(change.service_is_ready, 10.0)

    def call(label):
        future = change.call_async(ChangeState.Request(transition=Transition(label=label)))
        assert ros.spin_until(future.done, 10.0)
        return future.result().success

    # configure refuses the gains and leaves nothing behind; activate is not a transition here
    n_subs = len(list(ctl.subscriptions))
    assert not call('configure') and ctl.state_label == 'unconfigured'
    assert len(list(ctl.subscriptions)) == n_subs and 'kp' in str(ctl.configure_error)
    assert not call('activate') and ctl.state_label == 'unconfigured'
    # by id too (rclpy's own service raises out of the executor there): refused, the node on
    future = change.call_async(ChangeState.Request(
        transition=Transition(id=Transition.TRANSITION_ACTIVATE)))
    assert ros.spin_until(future.done, 10.0) and not future.result().success
    assert ctl.state_label == 'unconfigured'
    # unconfigured, a parameter is set for the next configure; inactive, it is refused
    assert ctl.set_parameters([Parameter('kp', value=[100.0, 120.0])])[0].successful
    assert call('configure') and ctl.state_label == 'inactive'
    result = ctl.set_parameters([Parameter('kp', value=[90.0, 120.0])])[0]
    assert not result.successful and 'inactive' in result.reason
    assert call('activate') and ctl.state_label == 'active'
    assert ctl.set_parameters([Parameter('kp', value=[90.0, 120.0])])[0].successful
    np.testing.assert_array_equal(ctl.controller.kp, [90.0, 120.0])


def test_a_managed_observer_publishes_only_while_active(ros):
    obs = ros.add(ObserverNode(context=ros.context))
    est = ros.collect(JointState, 'joint_states_estimated')
    pub = ros.publisher(JointState, 'joint_states')
    t0 = ros.tester.get_clock().now().nanoseconds
    sent = [0]

    def feed(count):
        for _ in range(count):
            pub.publish(joint_state(['shoulder', 'elbow'],
                                    ns_to_stamp(t0 + sent[0] * 6_666_667), [0.1, 0.2]))
            sent[0] += 1
            taken = obs.estimated
            assert ros.spin_until(lambda: obs.estimated > taken, 5.0)

    feed(5)
    assert ros.spin_until(lambda: len(est) == 5, 5.0)
    obs.trigger_deactivate()
    assert obs.state_label == 'inactive'
    feed(5)   # estimated on, published not
    # (one that went out anyway would make the exact counts below fail)
    assert obs.estimated == 10 and obs.published == 5
    obs.trigger_activate()
    feed(3)
    assert ros.spin_until(lambda: len(est) == 8, 5.0)
    obs.trigger_deactivate()
    obs.trigger_cleanup()
    assert obs.state_label == 'unconfigured' and obs.pipeline is None
    obs.trigger_configure()
    obs.trigger_activate()
    feed(2)
    assert ros.spin_until(lambda: len(est) == 10, 5.0) and obs.state_label == 'active'


#: a finger on the forearm: a description with a joint beyond the arm's
FINGER = """
  <joint name="finger" type="prismatic">
    <parent link="forearm"/>
    <child link="finger_link"/>
    <origin xyz="0.4 0 0" rpy="0 0 0"/>
    <axis xyz="1 0 0"/>
    <limit lower="0.0" upper="0.04" effort="20.0" velocity="0.1"/>
  </joint>
  <link name="finger_link">
    <inertial>
      <mass value="0.05"/>
      <inertia ixx="1e-5" ixy="0" ixz="0" iyy="1e-5" iyz="0" izz="1e-5"/>
    </inertial>
  </link>
</robot>"""


def test_the_urdf_from_robot_description_the_parameter_or_the_latched_topic(ros):
    shipped = default_urdf().read_text()
    gripper = shipped.replace('</robot>', FINGER)
    # the shipped URDF's text is the shipped URDF: its PUMA defaults (gains, rotor inertia)
    ctl = ros.add(ControllerNode(context=ros.context, parameter_overrides=[
        Parameter('robot_description', value=shipped)]))
    assert ctl.arm.source == str(default_urdf()) and list(ctl.controller.kp) == [100.0, 120.0]
    # a description with a finger: joints required (the arm's URDF has two), then taken
    with pytest.raises(ModelError, match='set joints'):
        ObserverNode(context=ros.context, parameter_overrides=[
            Parameter('robot_description', value=gripper)])
    obs = ros.add(ObserverNode(context=ros.context, parameter_overrides=[
        Parameter('robot_description', value=gripper),
        Parameter('joints', value=['shoulder', 'elbow'])]))
    assert obs.arm.source == 'robot_description' and obs.arm.joint_names == ['shoulder', 'elbow']
    # the latched topic, as robot_state_publisher publishes it: configured once it arrives
    latched = QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL)
    pub = ros.tester.create_publisher(String, '/robot_description', latched)
    late = ros.add(ControllerNode(context=ros.context, cli_args=[
        '--ros-args', '-r', '__node:=late_controller'], parameter_overrides=[
        Parameter('robot_description_topic', value=True),
        Parameter('joints', value=['shoulder', 'elbow'])]))
    assert late.state_label == 'unconfigured'
    pub.publish(String(data=gripper))
    assert ros.spin_until(lambda: late.state_label == 'active', 10.0)
    assert late.arm.source == 'robot_description' and late.arm.nv == 2
