"""
A stop signal always stops a node cleanly (exit 0), whenever it lands; a teardown that hangs
is cut after ``TEARDOWN_TIMEOUT`` with the threads' tracebacks (exit 1).

The race: rclpy's signal thread shuts the context down, which ends ``spin``; Python's default
SIGINT handler would then raise a KeyboardInterrupt in the main thread during the teardown
(``destroy_node``, ``try_shutdown``) and break it off (exit 130, or exit 1 with pybind11's
"Unable to convert call argument"). The first test makes that order of events certain
(without ``StopSignals`` of ``manip_observer.ros.run`` it exits 130 every time); the second
sends SIGINT to a running observer_node at random moments, as the launch script does.
"""

import os
from pathlib import Path
import random
import signal
import subprocess
import sys
import time

import pytest

BIN = Path(sys.executable).parent
ROOT = Path(__file__).resolve().parent.parent
RUN_TIMEOUT = 60.0  # seconds for a node's whole run: start-up, the stop, the teardown
STOP_TIMEOUT = 15.0  # seconds for a node to exit after SIGINT

pytestmark = pytest.mark.timeout(240)

# A node whose spin ends by SIGTERM (rclpy shuts the context down) and which gets a SIGINT
# during its teardown: before or after Node.destroy_node.
RACER = """
import os, signal, sys
from rclpy.node import Node
from manip_observer.ros.run import run_node

WHERE = sys.argv[1]


class Racer(Node):
    def __init__(self):
        super().__init__('racer')
        self.timer = self.create_timer(0.05, self._stop)

    def _stop(self):
        self.timer.cancel()
        os.kill(os.getpid(), signal.SIGTERM)

    def destroy_node(self):
        if WHERE == 'before':
            os.kill(os.getpid(), signal.SIGINT)
        sum(range(100000))  # a little Python work for the pending signal to land in
        super().destroy_node()
        if WHERE == 'after':
            os.kill(os.getpid(), signal.SIGINT)
        sum(range(100000))
        sys.stderr.write('teardown complete\\n')


sys.exit(run_node('racer', Racer, 'a test node', (), []))
"""


def run_child(cmd):
    """
    Run a node's process to its end (bounded by RUN_TIMEOUT) and return it with its output.

    One that has not ended by then is asked for its threads' tracebacks (SIGUSR1, which every
    node answers) before it is killed, and the test fails with them: where it hung.
    """
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            cwd=ROOT, start_new_session=True)
    try:
        out, err = proc.communicate(timeout=RUN_TIMEOUT)
    except subprocess.TimeoutExpired:
        proc.send_signal(signal.SIGUSR1)
        time.sleep(2.0)
        os.killpg(proc.pid, signal.SIGKILL)
        out, err = proc.communicate(timeout=10)
        pytest.fail(f'{cmd[-1]} still running after {RUN_TIMEOUT} s; its threads:\n{err[-4000:]}')
    return subprocess.CompletedProcess(cmd, proc.returncode, out, err)


@pytest.mark.parametrize('where', ['before', 'after'])
def test_sigint_during_the_teardown_still_exits_0(tmp_path, where):
    script = tmp_path / 'racer.py'
    script.write_text(RACER)
    proc = run_child([sys.executable, str(script), where])
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert 'teardown complete' in proc.stderr
    assert 'Traceback' not in proc.stderr and 'error' not in proc.stderr


def kill_if_running(proc: subprocess.Popen) -> None:
    """SIGKILL ``proc``'s process group if it is still running, and reap it."""
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)


def start_observer(log: Path) -> subprocess.Popen:
    """Start an observer_node on the package's parameter file, its output to ``log``."""
    with log.open('w') as out:
        return subprocess.Popen([str(BIN / 'observer_node'), '--ros-args', '--params-file',
                                 str(ROOT / 'config' / 'manip_observer.yaml')], stdout=out,
                                stderr=subprocess.STDOUT, start_new_session=True)


def wait_for_log(proc: subprocess.Popen, log: Path, text: str, what: str) -> None:
    """Wait (at most RUN_TIMEOUT) until ``text`` is in ``log``, the process still running."""
    deadline = time.monotonic() + RUN_TIMEOUT
    while text not in log.read_text():
        assert proc.poll() is None, log.read_text()[-2000:]
        assert time.monotonic() < deadline, what
        time.sleep(0.05)


def test_sigint_at_random_moments_always_exits_0(tmp_path):
    """SIGINT to an observer_node fed by a sim arm, at random moments after it started."""
    params = ROOT / 'config' / 'manip_observer.yaml'
    arm = subprocess.Popen([str(BIN / 'sim_arm_node'), '--ros-args', '--params-file',
                            str(params), '-p', 'sim_arm:physics_rate:=750.0'],
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                           start_new_session=True)
    rng = random.Random(int(os.environ['ROS_DOMAIN_ID']))
    failures = []
    try:
        for run in range(5):
            log = tmp_path / f'observer{run}.log'
            proc = start_observer(log)
            try:
                wait_for_log(proc, log, 'estimator observer', 'observer_node did not start')
                time.sleep(rng.uniform(0.0, 1.0))  # the random moment (not a wait for state)
                proc.send_signal(signal.SIGINT)
                try:
                    proc.wait(timeout=STOP_TIMEOUT)
                except subprocess.TimeoutExpired:
                    pytest.fail(f'observer_node did not stop within {STOP_TIMEOUT} s')
            finally:
                kill_if_running(proc)
            text = log.read_text()
            if proc.returncode != 0 or 'error' in text.lower().split('published')[-1]:
                failures.append(f'run {run}: exit {proc.returncode}\n{text[-1500:]}')
            assert 'published ' in text, text[-2000:]  # its closing line: a full teardown
    finally:
        arm.send_signal(signal.SIGINT)
        try:
            arm.wait(timeout=STOP_TIMEOUT)
        except subprocess.TimeoutExpired:
            os.killpg(arm.pid, signal.SIGKILL)
            arm.wait(timeout=10)
    assert not failures, '\n'.join(failures)


# A node whose teardown hangs (as a DDS shutdown can): the process must still end, with the
# threads' tracebacks saying where it hung.
HANGER = """
import os, signal, sys, time
from rclpy.node import Node
from manip_observer.ros.run import run_node


class Hanger(Node):
    def __init__(self):
        super().__init__('hanger')
        self.timer = self.create_timer(0.05, self._stop)

    def _stop(self):
        self.timer.cancel()
        os.kill(os.getpid(), signal.SIGINT)

    def destroy_node(self):
        sys.stderr.write('teardown started\\n')
        sys.stderr.flush()
        time.sleep(60.0)   # the hang
        super().destroy_node()


sys.exit(run_node('hanger', Hanger, 'a test node', (), []))
"""


def test_a_teardown_that_hangs_is_cut_with_the_tracebacks(tmp_path):
    from manip_observer.ros.run import TEARDOWN_TIMEOUT
    script = tmp_path / 'hanger.py'
    script.write_text(HANGER)
    t0 = time.monotonic()
    proc = run_child([sys.executable, str(script)])
    took = time.monotonic() - t0
    assert 'teardown started' in proc.stderr
    assert proc.returncode == 1, proc.stderr[-2000:]
    assert took < 30.0          # not the 60 s hang (start-up included)
    assert TEARDOWN_TIMEOUT == 4.0 and 'Timeout (0:00:04)!' in proc.stderr   # faulthandler's
    assert 'in destroy_node' in proc.stderr   # where it hung


def test_sigusr1_prints_where_a_running_node_is_and_it_runs_on(tmp_path, ros):
    # a node that hangs anywhere can be asked where: SIGUSR1 writes every thread's traceback
    # (faulthandler) and the node goes on; without the handler SIGUSR1 ends the process
    from lifecycle_msgs.srv import GetState
    log = tmp_path / 'observer.log'
    proc = start_observer(log)
    try:
        wait_for_log(proc, log, 'estimator observer', 'observer_node did not start')
        # the node answers a service only from its executor's spin: it is there now (its
        # constructor logs before the executor is made)
        client = ros.tester.create_client(GetState, 'observer/get_state')
        assert ros.spin_until(client.service_is_ready, RUN_TIMEOUT), 'no observer/get_state'
        future = client.call_async(GetState.Request())
        assert ros.spin_until(future.done, RUN_TIMEOUT), 'observer/get_state unanswered'
        proc.send_signal(signal.SIGUSR1)
        wait_for_log(proc, log, 'most recent call first', 'no traceback after SIGUSR1')
        time.sleep(0.5)
        assert proc.poll() is None, log.read_text()[-2000:]   # it runs on
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=STOP_TIMEOUT)
    finally:
        kill_if_running(proc)
    text = log.read_text()
    assert proc.returncode == 0, text[-2000:]
    assert 'in spin' in text, text[-3000:]   # where the main thread was: the executor's spin


# A node whose start-up gets a SIGINT half-way and then goes on creating entities: rclpy's
# signal thread must not shut the context down under it (a race inside the middleware, a
# segfault on a loaded machine); the stop is honoured once the node is built, without a spin.
STARTER = """
import os, signal, sys, time
import rclpy
from rclpy.node import Node
from std_msgs.msg import String
from manip_observer.ros.run import run_node


class Starter(Node):
    def __init__(self):
        super().__init__('starter')
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(0.5)   # more start-up: time for a signal thread to shut the context down
        if not rclpy.ok():
            sys.stderr.write('context shut down during the start-up\\n')
        self.pub = self.create_publisher(String, 'out', 10)
        self.sub = self.create_subscription(String, 'in', lambda _: None, 10)
        self.timer = self.create_timer(0.01, lambda: sys.stderr.write('spun\\n'))
        sys.stderr.write('built\\n')


sys.exit(run_node('starter', Starter, 'a test node', (), []))
"""


def test_sigint_during_the_start_up_stops_once_the_nodes_are_built(tmp_path):
    script = tmp_path / 'starter.py'
    script.write_text(STARTER)
    proc = run_child([sys.executable, str(script)])
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert 'built' in proc.stderr, proc.stderr[-2000:]
    assert 'context shut down during the start-up' not in proc.stderr
    assert 'spun' not in proc.stderr   # stopped before the executor's spin
    assert 'Traceback' not in proc.stderr


def test_sigint_while_waiting_for_robot_description_stops_it_at_once(tmp_path, ros):
    # a start-up wait (robot_description_wait) ends on a stop signal, not at its timeout
    topic = f'/t{os.getpid()}_{random.randrange(10**6)}/robot_description'
    log = tmp_path / 'controller.log'
    with log.open('w') as out:
        proc = subprocess.Popen([str(BIN / 'controller_node'), '--ros-args', '-p',
                                 'robot_description_wait:=60.0', '-r',
                                 f'/robot_description:={topic}'],
                                stdout=out, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        deadline = time.monotonic() + RUN_TIMEOUT
        while ros.tester.count_publishers(topic) + ros.tester.count_subscribers(topic) == 0:
            assert proc.poll() is None, log.read_text()[-2000:]
            assert time.monotonic() < deadline, 'controller_node never waited for ' + topic
            time.sleep(0.05)
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=STOP_TIMEOUT)   # the 60 s wait cut short
        except subprocess.TimeoutExpired:
            pytest.fail(f'controller_node did not stop within {STOP_TIMEOUT} s of SIGINT')
    finally:
        kill_if_running(proc)
    text = log.read_text()
    assert proc.returncode == 0, text[-2000:]
    assert 'Traceback' not in text
