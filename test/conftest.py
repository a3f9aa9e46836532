"""Test-session set-up: ROS traffic isolated to this machine and a random domain per test."""

import functools
import os
from pathlib import Path
import random
import re
import shlex
import signal
import subprocess

# Before any rclpy import: a random domain (0-101, FastDDS's safe range on Linux) and
# localhost-only discovery, unless the caller chose a domain already (scripts/test.sh does).
os.environ.setdefault('ROS_DOMAIN_ID', str(random.randint(0, 101)))
os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
os.environ.setdefault('MPLBACKEND', 'Agg')
# A test process started with SIGINT ignored (an asynchronous command of a shell without job
# control) hands that on to every child it starts, and bash cannot trap a signal ignored when
# it started: launch.sh would not see the Ctrl-C the tests send it. The tests' children get
# SIGINT as a terminal's foreground job does.
if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)
# the package's FastDDS profile, as every executable uses it (here for in-process nodes too)
from manip_observer.config.params import load_arm  # noqa: E402
from manip_observer.config.paths import use_package_dds_profile  # noqa: E402
use_package_dds_profile()

from console_scripts import console_scripts, NODE_EXECUTABLES  # noqa: E402, I100
import pytest  # noqa: E402, I202
from rclpy.node import Node  # noqa: E402

_SESSION_DOMAIN = int(os.environ['ROS_DOMAIN_ID'])
# pytest-xdist workers (PYTEST_XDIST_WORKER gw0, gw1, ...) share the session's ROS_DOMAIN_ID:
# each takes the domains of its own residue class, so that no two workers' tests ever share one
_WORKER = int(os.environ.get('PYTEST_XDIST_WORKER', 'gw0')[2:] or 0)
_WORKERS = max(1, int(os.environ.get('PYTEST_XDIST_WORKER_COUNT', '1')))
_DOMAINS = [d for d in range(102) if d % _WORKERS == _WORKER % _WORKERS]
_rng = random.Random(_SESSION_DOMAIN * 1000 + _WORKER)


def spare_domain(avoid: int) -> int:
    """Return a ROS domain of this worker's own, other than ``avoid`` (a second run's)."""
    return _rng.choice([d for d in _DOMAINS if d != avoid])


@pytest.fixture(autouse=True)
def ros_domain_per_test(monkeypatch):
    """
    Give each test a ROS domain of its own (a context and its child processes read it then).

    A participant that an earlier test SIGKILLed stays in the graph for its lease time, and a
    live writer may stall on its dead shared-memory port: a fresh domain keeps each test's
    nodes away from every earlier test's.
    """
    previous = int(os.environ['ROS_DOMAIN_ID'])
    domain = spare_domain(previous)
    monkeypatch.setenv('ROS_DOMAIN_ID', str(domain))
    yield domain


#: test modules every test of which runs ROS nodes (the guard below holds them to it); in the
#: other modules a test that runs nodes is marked ``@pytest.mark.live`` or uses ``ros``
LIVE_MODULES = {'test_faults', 'test_lockstep', 'test_play_bag', 'test_record_bag',
                'test_stop_signals'}
_MADE = pytest.StashKey[list]()
#: programs that run ROS nodes: the node executables and the launch script
NODE_PROGRAMS = frozenset(NODE_EXECUTABLES) | {'launch.sh'}
NODE_MODULES = frozenset(console_scripts()[exe].split(':')[0] for exe in NODE_EXECUTABLES)


def pytest_configure(config):
    """Register the ``live`` marker (``-m live`` / ``-m 'not live'``)."""
    config.addinivalue_line('markers', 'live: runs ROS nodes: makes a Node in this process, or '
                            'starts a node executable or launch.sh (for more than -h); the rest '
                            'is the math, files and the offline tools')


#: fixtures that make Nodes: a test that uses one is live
LIVE_FIXTURES = {'ros', 'lean', 'graph', 'talker', 'paused_talker'}


def pytest_collection_modifyitems(items):
    """Mark ``live`` every test that uses a LIVE_FIXTURES fixture or is in a LIVE_MODULES one."""
    for item in items:
        if LIVE_FIXTURES & set(getattr(item, 'fixturenames', ())) \
                or item.module.__name__ in LIVE_MODULES:
            item.add_marker(pytest.mark.live)


def starts_nodes(args) -> bool:
    """
    Say whether a process started with ``args`` runs ROS nodes (a help call does not).

    A node executable or launch.sh by path, ``python -m`` a node module, or either inside a
    ``bash -c`` script, or a Python script that uses rclpy or names a node program.
    """
    words = [str(args)] if isinstance(args, (str, bytes, os.PathLike)) else [str(a) for a in args]
    if len(words) >= 3 and Path(words[0]).name == 'bash' and words[1] == '-c':
        words = shlex.split(words[2].replace(';', ' ; ').replace('&', ' & '))
    if '-h' in words or '--help' in words:
        return False
    names = {Path(w.strip('"\'')).name for w in words}
    modules = {b for a, b in zip(words, words[1:]) if a == '-m'}
    # the script a Python interpreter runs (not .py files given to a tool such as flake8)
    run = words[1:2] if Path(words[0]).name.startswith('python') else words[:1]
    scripts = [w for w in run if w.endswith('.py') and Path(w).is_file()]
    return bool(names & NODE_PROGRAMS or modules & NODE_MODULES
                or any(_script_runs_nodes(Path(w).resolve()) for w in scripts))


@functools.lru_cache(maxsize=None)
def _script_runs_nodes(path: Path) -> bool:
    """Say whether a Python script (e.g. a benchmark) uses rclpy or starts a node program."""
    text = path.read_text()
    return bool(re.search(r'\brclpy\b', text)) or any(
        re.search(rf'\b{re.escape(name)}\b', text) for name in NODE_PROGRAMS)


_NODE_INIT = Node.__init__
_POPEN_INIT = subprocess.Popen.__init__


def pytest_runtest_setup(item):
    """Count, from the test's set-up on, the Nodes it makes and the node processes it starts."""
    made = item.stash[_MADE] = []

    def counted_node(self, *args, **kwargs):
        made.append(type(self).__name__)
        _NODE_INIT(self, *args, **kwargs)

    def counted_popen(self, args, *rest, **kwargs):
        if starts_nodes(args):
            made.append(' '.join(map(str, args if isinstance(args, list) else [args]))[:80])
        _POPEN_INIT(self, args, *rest, **kwargs)

    Node.__init__, subprocess.Popen.__init__ = counted_node, counted_popen


@pytest.hookimpl(wrapper=True)
def pytest_runtest_call(item):
    """
    Hold the ``live`` marker to what the test did: it ran ROS nodes exactly when marked.

    A test that passed with the wrong marker fails with the reason (set-up and the test count;
    a module's fixture counts for the first test that uses it).
    """
    result = yield   # raises when the test failed or skipped: then nothing is judged here
    made = item.stash.get(_MADE, [])
    live = item.get_closest_marker('live') is not None
    if made and not live:
        pytest.fail(f'runs ROS nodes ({made[0]}, ...) but is not marked live: '
                    'add @pytest.mark.live', pytrace=False)
    if live and not made:
        pytest.fail('marked live but ran no ROS node: drop the mark', pytrace=False)
    return result


def pytest_runtest_teardown(item):
    """Stop counting."""
    Node.__init__, subprocess.Popen.__init__ = _NODE_INIT, _POPEN_INIT


@pytest.fixture(scope='module')
def arm():
    """Return the shipped PUMA links 2-3 (one per test module: its pinocchio data is mutable)."""
    return load_arm()


@pytest.fixture
def ros():
    """Yield a :class:`ros_helpers.Harness` (a fresh context and executor), closed afterwards."""
    from ros_helpers import Harness
    harness = Harness()
    try:
        yield harness
    finally:
        harness.close()
