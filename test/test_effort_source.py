"""effort_source (command | joint_states) and model_params: the pipeline and the live node."""

from pathlib import Path
import subprocess
import sys

from manip_observer.config.params import load_arm
from manip_observer.config.paths import default_urdf
from manip_observer.core.model import ModelError
from manip_observer.core.model_file import model_document, write_model_file
from manip_observer.ros.messages import joint_state, stamp_to_seconds
from manip_observer.ros.observer_node import ObserverNode
from manip_observer.runtime.pipeline import EstimationPipeline
import numpy as np
import pytest
from ros_helpers import params
from sensor_msgs.msg import JointState

pytestmark = pytest.mark.timeout(60)


def samples(count=30):
    """Return (t, q, effort) of a slow PUMA motion at 150 Hz (s, rad, N m)."""
    out = []
    for i in range(count):
        t = 1.0 + i / 150.0
        out.append((t, [0.2 * np.sin(2.0 * t), -0.1 + 0.3 * t],
                    [40.0 + 5.0 * np.cos(t), 10.0 - 0.1 * i]))
    return out


def test_joint_states_effort_equals_the_same_effort_as_commands():
    arm = load_arm()
    by_js = EstimationPipeline(arm, 'observer', effort_source='joint_states')
    by_cmd = EstimationPipeline(arm, 'observer')
    names = ['elbow', 'shoulder']  # another order than the model's: effort follows the names
    for t, q, e in samples():
        a = by_js.add_joint_state(t, names, q[::-1], effort=e[::-1])
        assert by_cmd.add_effort(t, e)
        b = by_cmd.add_joint_state(t, names, q[::-1])
        np.testing.assert_array_equal(a.v, b.v)
    assert by_js.effort_accepted == len(samples())
    assert np.any(np.abs(a.v) > 0.05)


def test_joint_states_without_effort_are_counted_rejections():
    pipe = EstimationPipeline(load_arm(), 'observer', effort_source='joint_states')
    names = ['shoulder', 'elbow']
    assert pipe.add_joint_state(1.0, names, [0.0, 0.0], effort=[1.0, 2.0]) is not None
    assert pipe.add_joint_state(1.01, names, [0.0, 0.0]) is None
    assert pipe.add_joint_state(1.02, names, [0.0, 0.0], effort=[1.0]) is None
    assert pipe.add_joint_state(1.03, names, [0.0, 0.0], effort=[1.0, float('nan')]) is None
    assert pipe.rejected == {'effort_missing': 2, 'effort_non_finite': 1}
    assert pipe.add_joint_state(1.04, names, [0.0, 0.0], effort=[1.0, 2.0]) is not None
    with pytest.raises(ModelError, match='effort_source'):
        EstimationPipeline(load_arm(), 'observer', effort_source='current')


def test_observer_node_takes_effort_from_joint_states(ros):
    node = ros.add(ObserverNode(context=ros.context, parameter_overrides=params(
        effort_source='joint_states')))
    assert node.sub_cmd is None   # the command topic is not listened to
    out = ros.collect(JointState, 'joint_states_estimated')
    pub = ros.publisher(JointState, 'joint_states')
    ref = EstimationPipeline(node.arm, 'observer', effort_source='joint_states')
    names = ['shoulder', 'elbow']
    expected = []
    for k, (_, q, e) in enumerate(samples(20)):
        handled = node.published + sum(node.pipeline.rejected.values())
        stamp = ros.tester.get_clock().now().to_msg()
        effort = () if k == 10 else e    # one sample without its effort
        pub.publish(joint_state(names, stamp, q, (), effort))
        est = ref.add_joint_state(stamp_to_seconds(stamp), names, q, effort=effort)
        if est is not None:
            expected.append(est)
        assert ros.spin_until(
            lambda: node.published + sum(node.pipeline.rejected.values()) > handled, 5.0)
    assert ros.spin_until(lambda: len(out) >= node.published, 2.0)
    assert node.pipeline.rejected == {'effort_missing': 1} == ref.rejected
    assert len(out) == len(expected) == 19
    for msg, est in zip(out, expected):
        np.testing.assert_array_equal(msg.velocity, est.v)


def test_observer_node_loads_model_params(ros, tmp_path):
    arm = load_arm()
    arm.set_friction([20.0, 3.0], [2.0, 0.5], [0.05], [0.1, -0.1])
    arm.torque_residual_rms = np.array([0.8, 0.2])
    model = tmp_path / 'MODEL.yaml'
    write_model_file(model, model_document(arm))
    node = ros.add(ObserverNode(context=ros.context, parameter_overrides=params(
        model_params=str(model))))
    np.testing.assert_array_equal(node.arm.coulomb, [2.0, 0.5])
    np.testing.assert_array_equal(node.arm.torque_residual_rms, [0.8, 0.2])
    np.testing.assert_array_equal(node.pipeline.estimator.model.offset, [0.1, -0.1])
    # a file for other joints is refused at start with one line
    doc = model_document(arm)
    doc['joints'] = ['shoulder', 'wrist']
    bad = tmp_path / 'bad.yaml'
    write_model_file(bad, doc)
    with pytest.raises(ModelError, match='identified for joints') as info:
        ObserverNode(context=ros.context, parameter_overrides=params(model_params=str(bad)))
    assert '\n' not in str(info.value)


@pytest.mark.live
@pytest.mark.parametrize('exe, args, words', [
    ('observer_node', ['-p', 'model_params:={tmp}/none.yaml'], 'cannot read model file'),
    ('controller_node', ['-p', 'model_params:={tmp}/bad.yaml'], 'not a model file'),
    ('observer_node', ['-p', 'effort_source:=current'], 'effort_source'),
])
def test_nodes_refuse_a_bad_model_file_or_effort_source(exe, args, words, tmp_path):
    (tmp_path / 'bad.yaml').write_text('format: something else\n')
    # the URDF explicit: no wait for /robot_description, no WARN of the shipped one
    argv = [str(Path(sys.executable).parent / exe), '--ros-args', '-p',
            f'urdf_path:={default_urdf()}'] + [a.format(tmp=tmp_path) for a in args]
    proc = subprocess.run(argv, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and words in lines[0] and lines[0].startswith(exe)
