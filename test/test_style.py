"""The ament linters that ament_python packages run: flake8 and pep257."""

from pathlib import Path
import shutil
import subprocess
import sys

import pytest

ROOT = Path(__file__).resolve().parent.parent
PATHS = [str(ROOT / 'manip_observer'), str(ROOT / 'test'), str(ROOT / 'setup.py')]


def _tool(name):
    exe = shutil.which(name) or str(Path(sys.executable).parent / name)
    if not Path(exe).exists():
        pytest.fail(f'{name} is not installed (it is in requirements.txt)')
    return exe


def test_flake8():
    res = subprocess.run([_tool('ament_flake8'), *PATHS], capture_output=True, text=True,
                         timeout=120)
    assert res.returncode == 0, res.stdout[-4000:] + res.stderr[-2000:]


def test_pep257():
    res = subprocess.run([_tool('ament_pep257'), str(ROOT / 'manip_observer')],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stdout[-4000:] + res.stderr[-2000:]
