"""replay_bag runs exactly as observer_node: the same file and bag give the same estimates."""

from pathlib import Path

from manip_observer.bag.bagfile import BagReader, BagWriter
from manip_observer.bag.cdr import decode_joint_state
from manip_observer.cli import replay_bag
from manip_observer.ros.messages import ns_to_stamp
from manip_observer.ros.observer_node import ObserverNode
import numpy as np
import pytest
from rclpy.parameter import Parameter
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

pytestmark = pytest.mark.timeout(120)

ROOT = Path(__file__).resolve().parent.parent
SAMPLE = ROOT / 'bags' / 'puma_paper_sqlite3'
JS, F64 = '/joint_states', '/effort_controller/commands'
#: ns, the slice of the sample bag played: at rest, then the move's start (stamps = log times)
SLICE = (100_000_000, 1_600_000_000)

#: guards, noise and gains that are none of the defaults
PARAMS = """\
/**:
  ros__parameters:
    position_noise_stddev_deg: 0.2
observer:
  ros__parameters:
    gains: [15.0, 25.0]
    max_velocity: [0.05]
    outlier_sigmas: 0.5
    reacquire_samples: 3
"""


def _slice(path: Path) -> list:
    """Write the sample bag's joint states and commands within SLICE to ``path``."""
    messages = []
    with BagReader(SAMPLE) as reader, BagWriter(path, storage='sqlite3') as writer:
        conns = {JS: writer.add_topic(JS, 'sensor_msgs/msg/JointState'),
                 F64: writer.add_topic(F64, 'std_msgs/msg/Float64MultiArray')}
        for m in reader.messages():
            if m.topic in conns and SLICE[0] <= m.timestamp < SLICE[1]:
                writer.write(conns[m.topic], m.timestamp, m.rawdata)
                messages.append((m.topic, m.timestamp, m.rawdata))
    return messages


def _estimates_of_replay(bag: Path) -> list:
    out = []
    with BagReader(bag) as reader:
        for m in reader.messages():
            if m.topic == '/joint_states_estimated':
                js = decode_joint_state(m.rawdata)
                out.append((js.stamp_ns, list(js.position), list(js.velocity)))
    return out


def _replay(tmp_path: Path, bag: Path, params: Path, name: str, capsys) -> list:
    code = replay_bag.main([str(bag), '-o', str(tmp_path / name), '--params', str(params)])
    _, err = capsys.readouterr()
    assert code == 0, err
    return _estimates_of_replay(tmp_path / name)


def test_the_node_fed_a_bag_equals_replay_bag_on_a_non_default_file(ros, tmp_path, capsys):
    params = tmp_path / 'params.yaml'
    params.write_text(PARAMS)
    bag = tmp_path / 'slice'
    messages = _slice(bag)
    expected = _replay(tmp_path, bag, params, 'replayed', capsys)
    # the file's guards matter on this bag: the defaults give other estimates
    defaults = tmp_path / 'defaults.yaml'
    defaults.write_text('observer:\n  ros__parameters:\n    gains: [15.0, 25.0]\n')
    assert _replay(tmp_path, bag, defaults, 'defaults', capsys) != expected

    # the node on the same file, on a /clock at each message's log time (as play_bag --clock):
    # a command holds from its receipt, that log time, as replay holds it from its log time
    node = ros.add(ObserverNode(
        context=ros.context, cli_args=['--ros-args', '--params-file', str(params)],
        parameter_overrides=[Parameter('use_sim_time', value=True)]))
    got = []
    node.estimate_sinks.append(
        lambda raw: got.append(decode_joint_state(raw)))
    clock = ros.publisher(Clock, '/clock')
    pubs = {JS: ros.publisher(JointState, 'joint_states'),
            F64: ros.publisher(Float64MultiArray, 'effort_controller/commands')}

    def handled():
        pipe = node.pipeline
        return sum(pipe.rejected.values()) + pipe.effort_accepted + node.estimated

    for topic, log_ns, raw in messages:
        clock.publish(Clock(clock=ns_to_stamp(log_ns)))
        assert ros.spin_until(lambda: node.get_clock().now().nanoseconds == log_ns, 5.0), \
            f'the node did not take /clock {log_ns} ns'
        before = handled()
        pubs[topic].publish(raw)
        assert ros.spin_until(lambda: handled() > before, 5.0), f'{topic} at {log_ns} ns'
    estimates = [(js.stamp_ns, list(js.position), list(js.velocity)) for js in got]
    assert len(estimates) == len(expected) > 100
    for (stamp, q, v), (e_stamp, e_q, e_v) in zip(estimates, expected):
        assert stamp == e_stamp
        assert q == e_q and v == e_v, stamp     # exactly: the same floats
    assert node.pipeline.rejected['outlier'] > 0
    assert node.pipeline.events['restart_overspeed'] > 0
    np.testing.assert_array_equal(node.pipeline.estimator.gains, [15.0, 25.0])
