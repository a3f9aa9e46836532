"""colcon builds the package as ament_python; it runs from the install tree as `ros2 run` would."""

import os
from pathlib import Path
import shlex
import shutil
import subprocess
import sys

from console_scripts import EXECUTABLES
import pytest

ROOT = Path(__file__).resolve().parent.parent
COLCON = Path(sys.executable).parent / 'colcon'
BUILD_TIMEOUT = 120.0  # seconds (about 3 s here)
RUN_TIMEOUT = 60.0  # seconds for one command in the sourced install

pytestmark = pytest.mark.timeout(240)  # colcon is in requirements.txt: a missing one fails


def colcon_env() -> dict:
    """Return the environment without any ament or colcon prefix of the caller."""
    env = dict(os.environ)
    for key in ('AMENT_PREFIX_PATH', 'COLCON_PREFIX_PATH', 'PYTHONPATH'):
        env.pop(key, None)
    return env


@pytest.fixture(scope='module')
def install(tmp_path_factory):
    """Build the checkout with colcon into a temporary folder; return the install base."""
    base = tmp_path_factory.mktemp('colcon')
    before = {p.name for p in ROOT.iterdir()}
    proc = subprocess.run(
        [str(COLCON), '--log-base', str(base / 'log'), 'build', '--paths', str(ROOT),
         '--build-base', str(base / 'build'), '--install-base', str(base / 'install')],
        cwd=base, env=colcon_env(), capture_output=True, text=True, timeout=BUILD_TIMEOUT)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    # nothing written into the checkout (colcon puts egg-info in the build base)
    created = {p.name for p in ROOT.iterdir()} - before
    assert not created & {'build', 'install', 'log'}, created
    yield base / 'install'
    shutil.rmtree(base, ignore_errors=True)


def in_sourced_install(install: Path, command: str) -> subprocess.CompletedProcess:
    """Run ``command`` in bash after ``source install/setup.bash``, from a neutral folder."""
    script = f'source {shlex.quote(str(install / "setup.bash"))} && {command}'
    return subprocess.run(['bash', '-c', script], cwd=install.parent, env=colcon_env(),
                          capture_output=True, text=True, timeout=RUN_TIMEOUT)


def test_colcon_sees_an_ament_python_package(tmp_path):
    proc = subprocess.run([str(COLCON), '--log-base', str(tmp_path / 'log'), 'list', '--paths',
                           str(ROOT)], cwd=tmp_path, env=colcon_env(), capture_output=True,
                          text=True, timeout=RUN_TIMEOUT)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split() == ['manip_observer', str(ROOT), '(ros.ament_python)']


def test_install_tree_is_the_ament_layout(install):
    prefix = install / 'manip_observer'
    for exe in EXECUTABLES:
        path = prefix / 'lib' / 'manip_observer' / exe
        assert path.is_file() and os.access(path, os.X_OK), path
    share = prefix / 'share' / 'manip_observer'
    for name in ('package.xml', 'config/manip_observer.yaml', 'config/puma560_links23.urdf'):
        assert (share / name).is_file(), share / name
    assert (prefix / 'share' / 'ament_index' / 'resource_index' / 'packages' /
            'manip_observer').is_file()


@pytest.mark.parametrize('exe', ['observer_node', 'run_experiment', 'record_bag'])
def test_installed_executable_runs_as_ros2_run_would(install, exe):
    # `ros2 run manip_observer EXE` executes $PREFIX/lib/manip_observer/EXE of the ament index
    command = ('prefix="$(echo "$AMENT_PREFIX_PATH" | tr : "\\n" | grep /manip_observer$)"'
               f' && "$prefix/lib/manip_observer/{exe}" -h')
    proc = in_sourced_install(install, command)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert 'usage' in proc.stdout.lower() and exe in proc.stdout


def test_installed_package_finds_its_files_through_the_ament_index(install):
    prefix = install / 'manip_observer'
    code = ('import os, manip_observer, manip_observer.config.paths as p; '
            'from ament_index_python.packages import get_package_share_directory as share; '
            'print(manip_observer.__file__); print(share("manip_observer")); '
            'print(p.default_urdf()); print(p.default_params())')
    proc = in_sourced_install(install, f'{shlex.quote(sys.executable)} -c {shlex.quote(code)}')
    assert proc.returncode == 0, proc.stderr[-3000:]
    module, share, urdf, params = proc.stdout.split()
    assert str(prefix) in proc.stdout
    assert Path(module).is_relative_to(prefix), module  # the installed copy, not the checkout
    assert Path(share) == prefix / 'share' / 'manip_observer'
    assert Path(urdf) == prefix / 'share' / 'manip_observer' / 'config' / 'puma560_links23.urdf'
    assert Path(params) == prefix / 'share' / 'manip_observer' / 'config' / 'manip_observer.yaml'
