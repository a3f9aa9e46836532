"""Test-session set-up: ROS traffic isolated to this machine and a random domain per test."""

import os
import random

# Before any rclpy import: a random domain (0-101, FastDDS's safe range on Linux) and
# localhost-only discovery, unless the caller chose a domain already (scripts/test.sh does).
os.environ.setdefault('ROS_DOMAIN_ID', str(random.randint(0, 101)))
os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
os.environ.setdefault('MPLBACKEND', 'Agg')
# the package's FastDDS profile, as every executable uses it (here for in-process nodes too)
from manip_observer.config.params import load_arm  # noqa: E402
from manip_observer.config.paths import use_package_dds_profile  # noqa: E402
use_package_dds_profile()

import pytest  # noqa: E402, I202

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


#: test modules that start nodes or executables as processes (wall-clock: marked ``live``)
LIVE_MODULES = {'test_bagrec', 'test_executables', 'test_faults', 'test_launch', 'test_lockstep',
                'test_play_bag', 'test_record_bag', 'test_stop_signals'}


def pytest_configure(config):
    """Register the ``live`` marker (``-m live`` / ``-m 'not live'``)."""
    config.addinivalue_line('markers', 'live: runs ROS nodes on the wall clock (processes or an '
                            'executor); the rest is the math, files and the offline tools')


def pytest_collection_modifyitems(items):
    """Mark every test that uses the ``ros`` harness or runs node processes as ``live``."""
    for item in items:
        if 'ros' in getattr(item, 'fixturenames', ()) or item.module.__name__ in LIVE_MODULES:
            item.add_marker(pytest.mark.live)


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
