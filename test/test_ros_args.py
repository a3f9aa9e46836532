"""manip_observer.config.ros_args: the parameters and topics a node gets, as rcl ranks them."""

from manip_observer.config.ros_args import parameter, parse_ros_args, topic
import pytest

FILE = """\
/**:
  ros__parameters:
    a: file_all
    b: file_all
observer:
  ros__parameters:
    b: file_node
"""

CASES = [
    # launch.sh's order, its file first: a plain -p beats the file's /**, not its node section
    ['--params-file', 'FILE', '-p', 'a:=cli', '-p', 'b:=cli'],
    ['--params-file', 'FILE', '-p', 'observer:b:=cli'],
    # the -p first: the file's values replace them, and its /** entry comes last
    ['-p', 'observer:b:=cli', '-p', 'a:=cli', '--params-file', 'FILE'],
    ['-p', 'b:=cli', '--params-file', 'FILE', '-p', 'other:a:=x'],
]


def _args(case, path):
    return ['--ros-args'] + [str(path) if a == 'FILE' else a for a in case]


@pytest.mark.live
@pytest.mark.parametrize('case', CASES)
def test_parameter_is_what_an_rclpy_node_gets(tmp_path, case):
    import rclpy
    from rclpy.node import Node
    path = tmp_path / 'p.yaml'
    path.write_text(FILE)
    args = _args(case, path)
    context = rclpy.Context()
    rclpy.init(args=['x'] + args, context=context)
    try:
        node = Node('observer', context=context,
                    automatically_declare_parameters_from_overrides=True)
        got = {k: node.get_parameter(k).value for k in ('a', 'b')}
        node.destroy_node()
    finally:
        rclpy.shutdown(context=context)
    ros = parse_ros_args(args)
    assert {k: parameter(ros, 'observer', k) for k in ('a', 'b')} == got


def test_parameter_default_and_values():
    ros = parse_ros_args(['--ros-args', '-p', 'n:=3', '-p', 'observer:s:=text'])
    assert parameter(ros, 'observer', 'n') == 3
    assert parameter(ros, 'controller', 's', 'none') == 'none'
    assert parameter(ros, 'observer', 's') == 'text'


def test_topic_takes_the_first_matching_rule():
    ros = parse_ros_args(['-r', 'joint_states:=/arm/joint_states', '--ros-args', '-r',
                          'controller:desired_joint_states:=d', '-r', '/joint_states:=/other',
                          '--', '-r', 'diagnostics:=/ignored'])
    assert topic(ros, 'observer', 'joint_states') == '/arm/joint_states'
    assert topic(ros, 'observer', 'desired_joint_states') == '/desired_joint_states'
    assert topic(ros, 'controller', 'desired_joint_states') == '/d'
    assert topic(ros, 'observer', 'diagnostics') == '/diagnostics'


@pytest.mark.parametrize('args', [['-p'], ['-r', 'no_rule']])
def test_bad_arguments_raise_value_error(args):
    with pytest.raises(ValueError):
        parse_ros_args(args)
