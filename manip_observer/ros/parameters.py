"""
The nodes' ROS parameters: typed, with descriptors, from the tables of :mod:`..config.tables`.

Each parameter is declared with its range and choices, its ``--help`` line made from the same
table; the :class:`~manip_observer.core.model.ArmModel` is built from the shared parameters.
"""

import array
from typing import Any, Dict, Sequence

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.exceptions import (InvalidParameterTypeException, ParameterException,
                              ParameterUninitializedException)
from rclpy.node import Node
from rclpy.parameter import Parameter

from ..config.params import load_arm
from ..config.tables import check, GUARDS, Param, ParamError, SHARED, WATER
from ..core.hydro import modelled_water
from ..core.model import ArmModel
from ..exits import first_line
from ..runtime.pipeline import Guards

#: the parameter types of the tables as rclpy's
ROS_TYPES = {
    'bool': Parameter.Type.BOOL,
    'integer': Parameter.Type.INTEGER,
    'double': Parameter.Type.DOUBLE,
    'string': Parameter.Type.STRING,
    'double[]': Parameter.Type.DOUBLE_ARRAY,
    'string[]': Parameter.Type.STRING_ARRAY,
    'integer[]': Parameter.Type.INTEGER_ARRAY,
}


def descriptor(param: Param) -> ParameterDescriptor:
    """Return the ParameterDescriptor of a table's parameter (range and choices included)."""
    desc = ParameterDescriptor(description=param.description, read_only=param.read_only)
    if param.low is not None and param.high is not None:
        if param.kind == 'double':
            desc.floating_point_range = [FloatingPointRange(
                from_value=float(param.low), to_value=float(param.high), step=0.0)]
        elif param.kind == 'integer':
            desc.integer_range = [IntegerRange(
                from_value=int(param.low), to_value=int(param.high), step=1)]
    if param.choices:
        desc.additional_constraints = f'one of: {", ".join(param.choices)}'
    return desc


def declare_guard_values(node: Node, arm: ArmModel) -> Dict[str, Any]:
    """
    Declare :data:`~manip_observer.config.tables.GUARDS` and return their values by name.

    :param node: the node
    :param arm: the model (``max_velocity`` defaults to its URDF velocity limits)
    """
    spec = {s.name: s for s in GUARDS}
    defaults = {'max_velocity': arm.velocity_limit.tolist()}
    return {name: declare(node, spec[name], defaults.get(name)) for name in spec}


def declare_guards(node: Node, arm: ArmModel, noise_stddev: float, **extra: Any) -> Guards:
    """
    Declare :data:`~manip_observer.config.tables.GUARDS`; return the pipeline's guards of them.

    :param node: the node
    :param arm: the model (``max_velocity`` defaults to its URDF velocity limits)
    :param noise_stddev: rad, the sensor's sigma
    :param extra: further :class:`~manip_observer.runtime.pipeline.Guards` fields (e.g. time-outs)
    """
    return Guards(noise_stddev=noise_stddev, **declare_guard_values(node, arm), **extra)


def declare(node: Node, spec: Param, default: Any = None) -> Any:
    """
    Declare one parameter with its descriptor and return its value (None when unset).

    A parameter the node has already declared (a managed node configured again) is read.

    :param node: the node
    :param spec: the parameter
    :param default: overrides ``spec.default`` (e.g. a default worked out from the arm)
    :raises ParamError: on a value of the wrong type or out of range
    """
    value = spec.default if default is None else default
    if isinstance(value, (list, tuple)):
        value = list(value)
        if spec.kind == 'double[]':
            value = [float(v) for v in value]
        if not value:
            value = None  # an empty list would be typed as a byte array
    elif spec.kind == 'double' and value is not None:
        value = float(value)
    try:
        if not node.has_parameter(spec.name):
            node.declare_parameter(spec.name, ROS_TYPES[spec.kind] if value is None else value,
                                   descriptor(spec))
        result = node.get_parameter(spec.name).value
    except ParameterUninitializedException:
        return None
    except InvalidParameterTypeException:
        kind = spec.kind
        hint = ' (write 1.0, not 1)' if 'double' in kind else ''
        raise ParamError(f'parameter {spec.name}: expected a {kind} value{hint}') from None
    except ParameterException as exc:
        raise ParamError(f'parameter {spec.name}: {first_line(exc)}') from None
    if isinstance(result, (list, tuple, array.array)):
        result = list(result)
    if spec.choices:
        check(spec, result)
    return result


def declare_shared(node: Node, name: str) -> Any:
    """
    Declare one of :data:`~manip_observer.config.tables.SHARED` by name and return its value.

    :param node: the node
    :param name: the parameter's name, e.g. ``sample_period``
    :raises ParamError: on a value of the wrong type or out of range
    """
    spec = {s.name: s for s in SHARED}[name]
    return declare(node, spec)


def load_arm_from_params(node: Node, use_model_params: bool = True,
                         description: str = '', description_is_arm: bool = False) -> ArmModel:
    """
    Declare the shared parameters and build the arm model from them.

    :param node: the node
    :param use_model_params: apply ``model_params`` and ``model_water`` (declared either way)
    :param description: URDF text used instead of ``urdf_path``'s file (a robot_description)
    :param description_is_arm: that text is the whole arm (no urdf_path's URDF to compare with)
    :raises ModelError: on an unusable URDF, joint list, rotor inertia or model file (one line)
    """
    joints = declare(node, SHARED[0])
    urdf_path = declare(node, SHARED[1])
    rotor_inertia = declare(node, SHARED[2])
    model_params = declare_shared(node, 'model_params') or ''
    water = declare_water(node)   # the sim arm's water is its own, always
    return load_arm(urdf_path or '', joints or None, rotor_inertia,
                    model_params if use_model_params else '', description,
                    description_is_arm, modelled_water(water) if use_model_params else None)


def declare_water(node: Node) -> Dict[str, Any]:
    """Declare :data:`~manip_observer.config.tables.WATER`; return their values by name."""
    return {spec.name: declare(node, spec) for spec in WATER}


def usage(prog: str, summary: str, specs: Sequence[Param]) -> str:
    """
    Return the ``--help`` text of a node: what it does and every parameter.

    :param prog: the executable's name
    :param summary: what the node does, a few lines
    :param specs: its parameters, shared ones included
    """
    lines = [f'usage: {prog} [-h] [--ros-args [-p NAME:=VALUE ...] [--params-file FILE]]', '',
             summary.strip(), '', 'parameters:']
    lines += [spec.help_line() for spec in specs]
    return '\n'.join(lines) + '\n'


__all__ = ['ROS_TYPES', 'declare', 'declare_guard_values', 'declare_guards', 'declare_shared',
           'declare_water', 'descriptor', 'load_arm_from_params', 'usage']
