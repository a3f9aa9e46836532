"""The arms of the any-arm tests: example-robot-data's UR5 and Panda, and a small test arm."""

from pathlib import Path
import sysconfig

import pytest

ROBOTS = Path(sysconfig.get_paths()['purelib']) / 'cmeel.prefix' / 'share' / \
    'example-robot-data' / 'robots'
UR5 = ROBOTS / 'ur_description' / 'urdf' / 'ur5_robot.urdf'
PANDA = ROBOTS / 'panda_description' / 'urdf' / 'panda.urdf'
PANDA_ARM = [f'panda_joint{k}' for k in range(1, 8)]
needs_erd = pytest.mark.skipif(not UR5.is_file(), reason='example-robot-data is not installed')

#: the small test arm: (axis, upper limit rad, effort limit N m, link mass kg); every range
#: starts at 0 rad, every velocity limit is 0.5 rad/s
SMALL = (('0 0 1', 1.5, 2.0, 0.5), ('0 1 0', 2.0, 5.0, 0.4), ('0 1 0', 1.0, 3.0, 0.3),
         ('1 0 0', 2.5, 2.0, 0.2))


def small_arm_urdf(joint_extra=None, link_extra=None, limit=None, kinds=None,
                   inertial=None) -> str:
    """Return the 4-joint test arm's URDF, each joint's XML changeable for the bad cases."""
    joint_extra, link_extra = joint_extra or {}, link_extra or {}
    limit, kinds, inertial = limit or {}, kinds or {}, inertial or {}
    parts = ['<?xml version="1.0"?>', '<robot name="small4">', '<link name="base"/>']
    parent = 'base'
    for k, (axis, upper, effort, mass) in enumerate(SMALL, 1):
        body = inertial.get(k, f'<inertial><origin xyz="0.1 0 0"/><mass value="{mass}"/>'
                               '<inertia ixx="1e-3" ixy="0" ixz="0" iyy="2e-3" iyz="0" '
                               'izz="2e-3"/></inertial>')
        lim = limit.get(k, f'<limit lower="0" upper="{upper}" effort="{effort}" '
                           'velocity="0.5"/>')
        xyz = '0 0 0.1' if k == 1 else '0.2 0 0'
        parts += [f'<link name="link{k}">{body}{link_extra.get(k, "")}</link>',
                  f'<joint name="joint{k}" type="{kinds.get(k, "revolute")}">'
                  f'<parent link="{parent}"/><child link="link{k}"/>'
                  f'<origin xyz="{xyz}"/><axis xyz="{axis}"/>{lim}'
                  f'{joint_extra.get(k, "")}</joint>']
        parent = f'link{k}'
    parts.append('</robot>')
    return '\n'.join(parts) + '\n'


def write_small_urdf(folder: Path) -> Path:
    """Write the small test arm's URDF into ``folder``; return its path."""
    path = folder / 'small4.urdf'
    path.write_text(small_arm_urdf())
    return path
