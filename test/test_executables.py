"""Every console script keeps the contract: -h, exit 2 on bad usage, a clean stop on SIGINT."""

import os
from pathlib import Path
import signal
import subprocess
import sys
import time
import uuid

from console_scripts import entry_point, EXECUTABLES, NODE_EXECUTABLES
import pytest
import rclpy
from rclpy.node import Node

BIN = Path(sys.executable).parent
SAMPLE_BAG = Path(__file__).resolve().parent.parent / 'bags' / 'puma_paper_sqlite3'
RUN_TIMEOUT = 60.0  # seconds for a -h or a refused call
START_TIMEOUT = 30.0  # seconds for a node to appear in the ROS graph
STOP_TIMEOUT = 15.0  # seconds for a node to exit after SIGINT

pytestmark = pytest.mark.timeout(180)


def run(args, cwd=None) -> subprocess.CompletedProcess:
    """Run an executable to completion, bounded."""
    return subprocess.run([str(BIN / args[0]), *args[1:]], capture_output=True, text=True,
                          timeout=RUN_TIMEOUT, cwd=cwd)


def call(exe: str, argv: list) -> int:
    """Call the function of console script ``exe`` in this process; return its exit code."""
    try:
        return entry_point(exe)(argv)
    except SystemExit as exc:   # argparse's -h, should a tool let it through
        return exc.code


@pytest.mark.parametrize('exe', EXECUTABLES)
def test_help_exits_0(exe, capsys):
    code = call(exe, ['-h'])
    out, err = capsys.readouterr()
    assert code == 0, err
    assert 'usage' in out.lower()
    assert exe in out


@pytest.mark.parametrize('exe', EXECUTABLES)
def test_bad_usage_is_one_line_exit_2(exe, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    code = call(exe, ['--no-such-option'])
    _, err = capsys.readouterr()
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert 'Traceback' not in err
    assert lines[0].startswith(exe), lines[0]


def test_every_console_script_is_installed_and_starts():
    # the in-process checks above call the functions; this one, the installed script itself
    for exe in EXECUTABLES:
        assert os.access(BIN / exe, os.X_OK), f'{BIN / exe}: not installed (pip install -e .)'
    proc = run(['observer_node', '-h'])
    assert proc.returncode == 0, proc.stderr
    assert 'usage' in proc.stdout.lower() and 'observer_node' in proc.stdout


def test_the_node_executables_are_the_ones_stopped_below():
    # every console script that runs nodes has a SIGINT case in test_stops_cleanly_on_sigint
    assert NODE_EXECUTABLES == sorted({exe for exe, *_ in SIGINT_CASES}), NODE_EXECUTABLES


@pytest.fixture
def graph():
    """Yield a node in a fresh Context to look at the ROS graph with."""
    context = rclpy.context.Context()
    rclpy.init(context=context)
    node = Node(f'graph_{uuid.uuid4().hex[:8]}', context=context)
    try:
        yield node
    finally:
        node.destroy_node()
        rclpy.try_shutdown(context=context)


def wait_for_node(graph: Node, name: str, ns: str, proc: subprocess.Popen):
    """Wait until node ``ns/name`` is in the graph; fail if ``proc`` exits or time runs out."""
    deadline = time.monotonic() + START_TIMEOUT
    while (name, ns) not in graph.get_node_names_and_namespaces():
        if proc.poll() is not None:
            pytest.fail(f'{name} exited early with {proc.returncode}: '
                        f'{proc.communicate()[1][-2000:]}')
        if time.monotonic() > deadline:
            pytest.fail(f'{name} did not appear in the ROS graph within {START_TIMEOUT} s')
        time.sleep(0.05)


SIGINT_CASES = [
    ('sim_arm_node', 'sim_arm', []),
    ('observer_node', 'observer', []),
    ('controller_node', 'controller', []),
    ('record_bag', 'record_bag', ['-o', '{tmp}/bag', '/joint_states']),
    ('play_bag', 'play_bag', [str(SAMPLE_BAG), '--loop']),
    ('run_composed', 'observer', []),
    ('run_composed', 'sim_arm', ['--executor', 'multi']),
]


@pytest.mark.live
@pytest.mark.parametrize('exe, node_name, extra', SIGINT_CASES)
def test_stops_cleanly_on_sigint(graph, tmp_path, exe, node_name, extra):
    # a namespace of its own, so that nodes of other tests do not count
    ns = f'/t{uuid.uuid4().hex[:8]}'
    args = [a.format(tmp=tmp_path) for a in extra] + ['--ros-args', '-r', f'__ns:={ns}']
    proc = subprocess.Popen([str(BIN / exe), *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        wait_for_node(graph, node_name, ns, proc)
        proc.send_signal(signal.SIGINT)
        try:
            _, err = proc.communicate(timeout=STOP_TIMEOUT)
        except subprocess.TimeoutExpired:
            pytest.fail(f'{exe} did not stop within {STOP_TIMEOUT} s of SIGINT')
        assert proc.returncode == 0, err[-2000:]
        assert 'Traceback' not in err
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.communicate(timeout=10)
    try:
        os.killpg(proc.pid, 0)
        pytest.fail(f'{exe} left processes in its group')
    except ProcessLookupError:
        pass
    if exe == 'record_bag':
        assert (tmp_path / 'bag' / 'metadata.yaml').is_file()


@pytest.mark.live
@pytest.mark.parametrize('extra', [[], ['-p', 'urdf_path:={shipped}'],
                                   ['-p', 'observer:urdf_path:={shipped}']])
def test_run_composed_no_sim_refuses_the_shipped_urdf(extra):
    """A real arm is not run with the PUMA's model: one line, exit 2, no node built."""
    from manip_observer.config.paths import default_urdf
    args = [a.format(shipped=default_urdf()) for a in extra]
    res = subprocess.run([str(BIN / 'run_composed'), '--no-sim', '--ros-args', *args],
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 2, res.stderr
    assert len(res.stderr.strip().splitlines()) == 1, res.stderr
    assert 'configure_arm --urdf FILE -o FILE' in res.stderr


@pytest.mark.live
def test_run_composed_no_sim_takes_the_arms_own_urdf(graph, tmp_path):
    """Another URDF (the PUMA's text in a file of its own), or --allow-shipped-urdf, runs."""
    from manip_observer.config.paths import default_urdf
    urdf = tmp_path / 'arm.urdf'
    urdf.write_text(default_urdf().read_text())
    for extra in (['--no-sim', '--ros-args', '-p', f'urdf_path:={urdf}'],
                  ['--no-sim', '--allow-shipped-urdf', '--ros-args']):
        ns = f'/t{uuid.uuid4().hex[:8]}'
        proc = subprocess.Popen([str(BIN / 'run_composed'), *extra, '-r', f'__ns:={ns}'],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                start_new_session=True)
        try:
            wait_for_node(graph, 'observer', ns, proc)
            proc.send_signal(signal.SIGINT)
            _, err = proc.communicate(timeout=STOP_TIMEOUT)
            assert proc.returncode == 0, err[-2000:]
        finally:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.communicate(timeout=10)
