"""The package's console scripts, read from setup.py's entry points (one list for every test)."""

import ast
from importlib import import_module
from pathlib import Path
import re
from typing import Callable, Dict

SETUP = Path(__file__).resolve().parent.parent / 'setup.py'


def console_scripts() -> Dict[str, str]:
    """Return {executable: 'module:function'} of setup.py's ``console_scripts`` entry points."""
    for node in ast.walk(ast.parse(SETUP.read_text())):
        if isinstance(node, ast.Dict):
            for key, value in zip(node.keys, node.values):
                if isinstance(key, ast.Constant) and key.value == 'console_scripts':
                    lines = ast.literal_eval(value)
                    return dict(re.fullmatch(r'\s*(\S+)\s*=\s*(\S+)\s*', line).groups()
                                for line in lines)
    raise AssertionError(f'{SETUP}: no console_scripts entry points')


def entry_point(exe: str) -> Callable:
    """Return the function that the console script ``exe`` calls."""
    module, function = console_scripts()[exe].split(':')
    return getattr(import_module(module), function)


def runs_nodes(exe: str) -> bool:
    """
    Say whether the console script ``exe`` starts ROS nodes (beyond -h and bad usage).

    Its module is in the ros layer, or it imports rclpy or the ros layer itself (the recorder
    and the player are command-line tools around a node).
    """
    module = console_scripts()[exe].split(':')[0]
    if module.startswith('manip_observer.ros.'):
        return True
    source = Path(import_module(module).__file__).read_text()
    return bool(re.search(r'^\s*(import rclpy|from rclpy|from \.\.ros|from manip_observer\.ros)',
                          source, re.MULTILINE))


EXECUTABLES = sorted(console_scripts())
NODE_EXECUTABLES = sorted(exe for exe in EXECUTABLES if runs_nodes(exe))
