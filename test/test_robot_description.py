"""The URDF of the latched /robot_description when no urdf_path is given, or the PUMA's."""

import time

from arm_urdfs import small_arm_urdf
from manip_observer.config.paths import default_urdf
from manip_observer.ros.controller_node import ControllerNode
from manip_observer.ros.managed import DESCRIPTION_QOS
from manip_observer.ros.observer_node import ObserverNode
import pytest
from rclpy.parameter import Parameter
from std_msgs.msg import String

pytestmark = [pytest.mark.live, pytest.mark.timeout(120)]

SMALL = ['joint1', 'joint2', 'joint3', 'joint4']


def test_no_urdf_path_takes_the_latched_robot_description(ros, capfd):
    """robot_state_publisher's topic stands in: the 4-joint arm, not the PUMA."""
    pub = ros.tester.create_publisher(String, '/robot_description', DESCRIPTION_QOS)
    pub.publish(String(data=small_arm_urdf()))
    # a generous bound: the nodes take the message as soon as it has come
    wait = [Parameter('robot_description_wait', value=30.0)]
    obs = ros.add(ObserverNode(context=ros.context, parameter_overrides=wait))
    assert obs.state_label == 'active'
    assert obs.arm.joint_names == SMALL and obs.urdf_from == 'the /robot_description topic'
    # (this arm's default gains leave the loop 44.7 ms of delay: a shorter input_timeout)
    ctl = ros.add(ControllerNode(context=ros.context, parameter_overrides=wait + [
        Parameter('input_timeout', value=0.04)]))
    assert ctl.arm.joint_names == SMALL
    err = capfd.readouterr().err
    assert 'URDF from the /robot_description topic: joints joint1, joint2, joint3, joint4; ' \
           'estimator' in err, err
    assert 'URDF from the /robot_description topic: joints joint1, joint2, joint3, joint4; ' \
           'kp' in err, err
    assert 'PUMA' not in err


def test_nothing_on_the_topic_falls_back_to_the_puma_with_a_warn(ros, capfd):
    start = time.monotonic()
    obs = ros.add(ObserverNode(context=ros.context, parameter_overrides=[
        Parameter('robot_description_wait', value=0.3)]))
    assert time.monotonic() - start >= 0.3   # it waited
    assert obs.arm.source == str(default_urdf()) and obs.arm.joint_names == ['shoulder', 'elbow']
    err = capfd.readouterr().err
    # the node's own WARN (rcl's logging_rosout may add one of its own for a node name that an
    # earlier test of this process used)
    warn = next(line for line in err.splitlines() if '[WARN]' in line and '[observer]' in line)
    assert 'waited 0.3 s' in warn and "the simulated demo's model" in warn and \
        'configure_arm --urdf FILE -o FILE' in warn, warn
    assert 'URDF from the shipped PUMA-560 URDF: joints shoulder, elbow' in err, err


def test_an_explicit_urdf_path_never_waits(ros, capfd):
    start = time.monotonic()
    obs = ros.add(ObserverNode(context=ros.context, parameter_overrides=[
        Parameter('urdf_path', value=str(default_urdf())),
        Parameter('robot_description_wait', value=30.0)]))
    assert time.monotonic() - start < 15.0   # no topic: a wait would have taken 30 s
    assert obs.arm.joint_names == ['shoulder', 'elbow']
    err = capfd.readouterr().err
    assert f'URDF from {default_urdf()}: joints shoulder, elbow' in err, err
    assert not [line for line in err.splitlines() if '[WARN]' in line and '[observer]' in line]
