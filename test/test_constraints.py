"""The lock file: every requirement pinned in constraints.txt, and this venv installed from it."""

from importlib import metadata
from pathlib import Path
import re

import pytest

ROOT = Path(__file__).resolve().parent.parent
REQUIREMENTS = ('requirements-tools.txt', 'requirements-ros.txt', 'requirements.txt',
                'requirements-dev.txt')


def _name(spec: str) -> str:
    """Return a requirement's normalised project name (PEP 503)."""
    name = re.match(r'[A-Za-z0-9][A-Za-z0-9._-]*', spec.strip()).group(0)
    return re.sub(r'[-_.]+', '-', name).lower()


def _lines(path: Path):
    for line in path.read_text().splitlines():
        line = line.split('#', 1)[0].strip()
        if line:
            yield line


def _pins() -> dict:
    pins = {}
    for line in _lines(ROOT / 'constraints.txt'):
        name, sep, version = line.partition('==')
        assert sep, f'constraints.txt: {line!r} is not an exact pin'
        pins[_name(name)] = version.strip()
    return pins


def test_every_requirement_has_an_exact_pin():
    pins = _pins()
    missing = [(f, spec) for f in REQUIREMENTS for spec in _lines(ROOT / f)
               if _name(spec) not in pins]
    assert missing == [], 'not in constraints.txt (run scripts/lock.sh)'


def test_setup_env_installs_with_the_constraints():
    script = (ROOT / 'scripts' / 'setup_env.sh').read_text()
    commands = script.replace('\\\n', ' ').splitlines()   # continuation lines joined
    installs = [line for line in commands if 'pip install' in line]
    assert len(installs) >= 4
    for line in installs:
        # the editable install of the package itself has no dependencies to pin (--no-deps)
        assert '"${PIN[@]}"' in line or '--no-deps' in line, line
    assert 'PIN=(-c "$ROOT/constraints.txt")' in script
    assert '"$ROOT/constraints.txt"' in script.split('stamp_src=', 1)[1].split('if [', 1)[0]


def test_this_environment_has_the_pinned_versions():
    pins = _pins()
    wrong = []
    for dist in metadata.distributions():
        name = _name(dist.metadata['Name'])
        if name in pins and dist.version != pins[name]:
            wrong.append(f'{name} {dist.version} (pinned {pins[name]})')
    if not any(_name(d.metadata['Name']) == 'ros-jazzy-rclpy' for d in metadata.distributions()):
        pytest.skip('a sourced ROS 2 environment: its packages are its own')
    assert wrong == [], 'installed beside constraints.txt: scripts/setup_env.sh reinstalls'
