"""
What a node makes of its ``--ros-args``: parameter values and topic names, without ROS.

``scripts/launch.sh`` gives every node the same ROS arguments (its ``--params-file`` and what
follows ``--`` on its command line); this module reads them back the way rcl does, so that the
script checks the parameters the nodes will run with and records the topics under the names
they are remapped to.

Parameters (rclpy 7, Jazzy): rcl reads the files and the ``-p`` in their order on the command
line into one entry per node name (``/**``, ``observer``, ...), in the order the names first
appear, a later value of a name in an entry replacing the earlier one; a node then takes the
matching entries in that order, the later entry winning. With launch.sh's arguments (its file,
whose ``/**:`` section comes first, then the caller's) a plain ``-p name:=v`` overrides the
file's ``/**`` value but not a value the file sets in the node's own section (``observer:``):
there it takes ``-p observer:name:=v``.

Remapping: the first rule that matches wins; a rule is plain (``-r from:=to``, every node) or
node-qualified (``-r observer:from:=to``); names are taken in the root namespace.
"""

from typing import Any, Dict, List, NamedTuple, Optional, Sequence, Tuple

import yaml

#: the options of a --ros-args section that take a value, besides -p, -r and --params-file
_VALUED = ('--log-level', '--log-file-name', '-e', '--enclave', '--log-config-file')


class RosArgs(NamedTuple):
    """The parameter files and ``-p`` overrides, and the ``-r`` rules of a command line."""

    #: ('file', path) or (node or None, name, value text), as given
    params: List[Tuple]
    remaps: List[Tuple[Optional[str], str, str]]   # (node or None, from, to)


def _split_rule(text: str, what: str) -> Tuple[Optional[str], str, str]:
    if ':=' not in text:
        raise ValueError(f'{what} {text}: not NAME:=VALUE')
    left, value = text.split(':=', 1)
    node, _, name = left.rpartition(':')
    return (node or None), name, value


def parse_ros_args(args: Sequence[str]) -> RosArgs:
    """
    Return the parameter files, parameters and remapping rules of ``args``.

    Every argument counts as inside a ``--ros-args`` section (launch.sh appends its caller's
    arguments to its own section); ``--`` ends a section, ``--ros-args`` opens one again.

    :raises ValueError: on an option without its value or a rule without ``:=``
    """
    out = RosArgs([], [])
    inside = True
    i = 0
    args = list(args)
    while i < len(args):
        arg = args[i]
        i += 1
        if arg == '--ros-args':
            inside = True
            continue
        if arg == '--':
            inside = False
            continue
        if not inside:
            continue
        if arg in ('-p', '--param', '-r', '--remap', '--params-file') + _VALUED:
            if i >= len(args):
                raise ValueError(f'{arg}: expects a value')
            value = args[i]
            i += 1
            if arg in ('-p', '--param'):
                out.params.append(_split_rule(value, arg))
            elif arg in ('-r', '--remap'):
                out.remaps.append(_split_rule(value, arg))
            elif arg == '--params-file':
                out.params.append(('file', value))
    return out


def _file_sections(path: str) -> Dict[str, dict]:
    with open(path) as f:
        doc = yaml.safe_load(f) or {}
    sections = {}
    for key, body in doc.items():
        params = (body or {}).get('ros__parameters') if isinstance(body, dict) else None
        if isinstance(params, dict):
            sections[str(key).lstrip('/') or '**'] = params
    return sections


def parameter(ros: RosArgs, node: str, name: str, default: Any = None) -> Any:
    """
    Return the value ``node`` gets for parameter ``name`` from ``ros`` (``default`` if none).

    :raises OSError: on an unreadable parameter file
    :raises yaml.YAMLError: on a parameter file that is no YAML
    """
    entries: Dict[str, dict] = {}
    for source in ros.params:
        if source[0] == 'file' and len(source) == 2:
            for section, params in _file_sections(source[1]).items():
                entries.setdefault(section, {}).update(params)
        else:
            qualifier, key, text = source
            entries.setdefault(qualifier or '**', {})[key] = yaml.safe_load(text) if text else ''
    value = default
    for section, params in entries.items():
        if section in ('**', node) and name in params:
            value = params[name]
    return value


def topic(ros: RosArgs, node: str, name: str) -> str:
    """Return the absolute topic ``node`` uses for its topic ``name`` (a relative name)."""
    wanted = '/' + name.lstrip('/')
    for qualifier, source, target in ros.remaps:
        if qualifier not in (None, node):
            continue
        if '/' + source.lstrip('/') == wanted:
            return '/' + target.lstrip('/')
    return wanted
