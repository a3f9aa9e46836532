"""scripts/launch.sh as a process: the live loop runs, is recorded, summarised, and stopped."""

import math
import os
from pathlib import Path
import re
import signal
import sqlite3
import subprocess
import sys
import time
import uuid

from conftest import spare_domain
from manip_observer.bag.bagfile import BagReader
from manip_observer.offline.launch_summary import summarize
import pytest

ROOT = Path(__file__).resolve().parent.parent
LAUNCH = ROOT / 'scripts' / 'launch.sh'
LAUNCH_TIMEOUT = 90.0  # seconds: a 6 s run, start-up and the orderly stop, with a wide margin
GOAL = (1.0, 1.5)  # rad: goal_position of config/manip_observer.yaml

# Bounds: `launch.sh --duration 6` on the 2-core development machine gives tracking RMS
# 0.12-0.30 deg (shoulder), 0.14-0.23 deg (elbow); estimation RMS 0.029-0.030 and
# 0.046-0.055 rad/s. The bounds are about twice the worst of those, to leave room for scheduling
# jitter on a loaded machine; an arm that does not follow, or an estimate that does not track
# the truth, is off by far more (e.g. 0.5 rad/s without the effort input).
TRACKING_RMS_MAX_DEG = 0.6
ESTIMATION_RMS_MAX = (0.07, 0.11)  # rad/s per joint

pytestmark = pytest.mark.timeout(240)


#: the envelope of a wall-clock run inside the suite, a loaded machine: the bound of a run beside
#: a busy process, 5 deg (a 0.33 s stall of the simulated plant mid-move once gave 3.4 deg).
#: The default 2 deg is judged on the idle machine (docs/performance.md's runs)
LOADED = ('--max-error', '5')


def processes_marked(mark: str) -> list:
    """Return the PIDs whose environment holds ``MANIP_OBSERVER_LAUNCH_ID=<mark>``."""
    needle = f'MANIP_OBSERVER_LAUNCH_ID={mark}'.encode()
    found = []
    for entry in Path('/proc').iterdir():
        if not entry.name.isdigit():
            continue
        try:
            if needle in (entry / 'environ').read_bytes().split(b'\0'):
                found.append(int(entry.name))
        except OSError:  # gone meanwhile, or not ours to read
            pass
    return found


def reap(proc: subprocess.Popen, mark: str) -> list:
    """Kill launch.sh's group if it still runs, then every marked process; return those PIDs."""
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate(timeout=10)
    left = processes_marked(mark)
    for pid in left:  # the nodes run in sessions of their own
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    return left


def launch(*args, mark: str, timeout: float = LAUNCH_TIMEOUT):
    """Run launch.sh in a session of its own; kill its group on time-out. Return the result."""
    env = dict(os.environ, MANIP_OBSERVER_LAUNCH_ID=mark)
    proc = subprocess.Popen(['bash', str(LAUNCH), *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env,
                            start_new_session=True)
    try:
        out, err = proc.communicate(timeout=timeout)
        return proc.returncode, out, err
    except subprocess.TimeoutExpired:
        pytest.fail(f'launch.sh did not finish within {timeout} s')
    finally:
        reap(proc, mark)


def launch_and_stop(bag: Path, sig: int, *args, mark: str, env_extra=None):
    """
    Run launch.sh until its bag holds a second of joint states, then send it ``sig``.

    The recorder writes its bag in place and commits as it goes (the nodes start only once it
    is ready). Return (exit code, stdout, stderr, the marked processes still running after it
    exited); those are killed.
    """
    env = dict(os.environ, MANIP_OBSERVER_LAUNCH_ID=mark, **(env_extra or {}))
    proc = subprocess.Popen(['bash', str(LAUNCH), '--duration', '60', '--record', str(bag),
                             *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=env, start_new_session=True)
    try:
        wait_recording(proc, bag)
        proc.send_signal(sig)
        out, err = proc.communicate(timeout=LAUNCH_TIMEOUT)
    finally:
        left = reap(proc, mark)
    return proc.returncode, out, err, left


def one_command_per_estimate(err: str) -> None:
    """Check the final counters: a command per estimate, and the quiet timer's (holds) besides."""
    sent, quiet = map(int, re.search(r'sent (\d+) commands \((\d+) on the quiet timer\)',
                                     err).groups())
    estimates = int(re.search(r'published (\d+) estimates', err).group(1))
    # control_trigger estimate: at most one command per estimate; while no fresh estimate
    # drives the loop (a hold after a stall), the timer steps at control_rate. How many of the
    # estimates reach the controller is the machine's: a stalled reader of a depth-10 stream
    # loses the oldest, so the count below is not bounded from beneath here
    assert 0 < sent - quiet <= estimates, (sent, quiet, estimates)


def test_launch_runs_records_and_summarises(tmp_path):
    bag = tmp_path / 'bag'
    mark = uuid.uuid4().hex
    rc, out, err = launch('--duration', '6', '--record', str(bag), *LOADED, mark=mark)
    left = processes_marked(mark)
    assert rc == 0, err[-3000:]
    assert left == [], f'processes left running: {left}'
    assert (bag / 'metadata.yaml').is_file()

    summary = summarize(bag)
    topics = summary['topics']
    assert set(topics) == {'/joint_states', '/joint_states_true', '/joint_states_estimated',
                           '/effort_controller/commands', '/desired_joint_states',
                           '/diagnostics'}
    # every node reported its health, none held, and launch.sh printed their counters
    assert set(summary['nodes']) == {'/sim_arm', '/observer', '/controller'}
    assert all(node['worst'] != 'ERROR' for node in summary['nodes'].values())
    assert 'final counters' in err and 'sent ' in err and 'published ' in err
    assert 135.0 <= topics['/joint_states']['rate_hz'] <= 165.0
    assert 135.0 <= topics['/joint_states_true']['rate_hz'] <= 165.0
    assert 135.0 <= topics['/joint_states_estimated']['rate_hz'] <= 165.0
    # the commands carry no stamp: their rate is the controller's own count over time, from
    # its diagnostics (the recorder's receipt times run fast after a stall, see summarize)
    assert summary['nodes']['/controller']['mean_rate_hz'] >= 135.0
    one_command_per_estimate(err)
    assert (topics['/effort_controller/commands']['count']
            >= topics['/joint_states_estimated']['count'] - 5)
    # one per command: the quiet timer's steps during a hold (control_rate) come on top
    assert topics['/desired_joint_states']['rate_hz'] >= 135.0
    # 6 s minus start-up, which takes 1-2 s on an idle 2-core machine and up to 3 s beside
    # other work (imports of Pinocchio and rclpy in four processes): at least 3 s of
    # measurements; the rate checks above find holes in them
    assert topics['/joint_states']['count'] >= 3 * 150

    # the desired trajectory moved (so the errors below are those of a moving arm)
    with BagReader(bag) as reader:
        q_d = [reader.deserialize(m.rawdata, m.msgtype).position
               for m in reader.messages(['/desired_joint_states'])]
    # from the arm's initial (measured, noisy: sigma 0.0014 rad) position, q = 0
    assert all(abs(q_d[0][j]) < 0.01 for j in range(2))
    assert all(max(q[j] for q in q_d) >= 0.5 * GOAL[j] for j in range(2))

    assert summary['joints'] == ['shoulder', 'elbow']
    tracking, estimation = summary['tracking'], summary['estimation']
    assert tracking['samples'] >= 500 and estimation['matched'] >= 500
    for j in range(2):
        assert math.isfinite(tracking['pos_err_rms_deg'][j])
        assert tracking['pos_err_rms_deg'][j] < TRACKING_RMS_MAX_DEG, tracking
        assert math.isfinite(estimation['est_err_rms'][j])
        assert estimation['est_err_rms'][j] < ESTIMATION_RMS_MAX[j], estimation

    # the printed summary is that of the bag
    assert f'Summary of {bag}' in out
    assert 'tracking error RMS' in out and 'estimation error RMS' in out
    shown = next(line for line in out.splitlines() if 'tracking error RMS' in line)
    assert f'{tracking["pos_err_rms_deg"][0]:.4f}' in shown


def test_composed_runs_records_and_summarises(tmp_path):
    """--composed: the three nodes in one run_composed process, recorded and summarised."""
    bag = tmp_path / 'bag'
    mark = uuid.uuid4().hex
    rc, out, err = launch('--composed', '--duration', '6', '--record', str(bag), *LOADED,
                          mark=mark)
    left = processes_marked(mark)
    assert rc == 0, err[-3000:]
    assert left == [], f'processes left running: {left}'
    summary = summarize(bag)
    topics = summary['topics']
    assert set(summary['nodes']) == {'/sim_arm', '/observer', '/controller'}
    assert all(node['worst'] != 'ERROR' for node in summary['nodes'].values())
    # the three closing lines come from the one process's log
    assert err.count('published ') >= 2 and 'sent ' in err
    # the same bounds as the separate processes' run above
    assert 135.0 <= topics['/joint_states_estimated']['rate_hz'] <= 165.0
    assert summary['nodes']['/controller']['mean_rate_hz'] >= 135.0
    one_command_per_estimate(err)
    assert topics['/joint_states']['count'] >= 4 * 150
    tracking, estimation = summary['tracking'], summary['estimation']
    for j in range(2):
        assert tracking['pos_err_rms_deg'][j] < TRACKING_RMS_MAX_DEG, tracking
        assert estimation['est_err_rms'][j] < ESTIMATION_RMS_MAX[j], estimation
    assert f'Summary of {bag}' in out


def test_composed_ctrl_c_stops_everything(tmp_path):
    bag = tmp_path / 'bag'
    rc, out, err, left = launch_and_stop(bag, signal.SIGINT, '--composed',
                                         mark=uuid.uuid4().hex)
    assert rc == 0, err[-3000:]
    assert left == []
    assert f'Summary of {bag}' in out


@pytest.mark.parametrize('case', ['bad_gains', 'unknown_estimator'])
def test_a_node_that_dies_early_fails_the_run(tmp_path, case):
    if case == 'bad_gains':
        params = tmp_path / 'bad.yaml'
        text = (ROOT / 'config' / 'manip_observer.yaml').read_text()
        assert 'gains: [20.0, 30.0]' in text
        params.write_text(text.replace('gains: [20.0, 30.0]', 'gains: [-20.0, 30.0]'))
        extra = ['--params', str(params)]
    else:  # also shows that --estimator reaches the observer over the file's observer: entry
        extra = ['--estimator', 'no_such_estimator']
    mark = uuid.uuid4().hex
    rc, out, err = launch('--duration', '6', '--record', str(tmp_path / 'bag'), *extra,
                          mark=mark)
    assert rc == 1, err[-3000:]
    assert 'observer_node died early' in err
    if case == 'unknown_estimator':
        assert 'no_such_estimator' in err
    assert processes_marked(mark) == []


@pytest.mark.parametrize('args', [
    ['--bogus'], ['--duration'], ['--duration', 'soon'], ['--params', '/no/such/file.yaml'],
    ['--executor', 'multi'], ['--composed', '--executor', 'single'],
])
def test_bad_usage_exits_2(tmp_path, args):
    rc, out, err = launch('--record', str(tmp_path / 'bag'), *args, mark=uuid.uuid4().hex,
                          timeout=30.0)
    assert rc == 2
    assert len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / 'bag').exists()


def test_existing_bag_is_refused(tmp_path):
    rc, out, err = launch('--record', str(tmp_path), mark=uuid.uuid4().hex, timeout=30.0)
    assert rc == 2
    assert 'already exists' in err


def committed_joint_states(bag: Path) -> int:
    """Return the joint states committed so far to the bag being recorded (0 if none)."""
    for db in bag.glob('*.db3'):
        try:
            conn = sqlite3.connect(f'file:{db}?mode=ro', uri=True, timeout=1.0)
            try:
                (count,) = conn.execute(
                    'SELECT count(*) FROM messages JOIN topics ON topics.id = topic_id '
                    "WHERE topics.name = '/joint_states'").fetchone()
                return count
            finally:
                conn.close()
        except sqlite3.Error:
            return 0
    return 0


def test_ctrl_c_stops_everything_and_still_summarises(tmp_path):
    bag = tmp_path / 'bag'
    # SIGINT: what Ctrl-C sends the script
    rc, out, err, left = launch_and_stop(bag, signal.SIGINT, mark=uuid.uuid4().hex)
    assert rc == 0, err[-3000:]
    assert 'interrupted' in err
    assert left == []
    assert (bag / 'metadata.yaml').is_file()
    assert summarize(bag)['topics']['/joint_states']['count'] > 0
    assert f'Summary of {bag}' in out


def test_max_error_fails_the_run(tmp_path):
    mark = uuid.uuid4().hex
    rc, out, err = launch('--duration', '5', '--record', str(tmp_path / 'bag'),
                          '--max-error', '0.0001', mark=mark)
    assert rc == 1, err[-3000:]
    assert 'FAILED: tracking error on shoulder' in err
    assert processes_marked(mark) == []


def wait_recording(proc, bag: Path, rows: int = 150) -> None:
    deadline = time.monotonic() + 30.0
    while committed_joint_states(bag) < rows:
        assert proc.poll() is None, proc.communicate()[1][-3000:]
        assert time.monotonic() < deadline, 'record_bag recorded nothing within 30 s'
        time.sleep(0.05)


def test_sigkill_of_launch_takes_its_nodes_and_sighup_stops_cleanly(tmp_path):
    mark = uuid.uuid4().hex
    env = dict(os.environ, MANIP_OBSERVER_LAUNCH_ID=mark)
    proc = subprocess.Popen(['bash', str(LAUNCH), '--duration', '60', '--record',
                             str(tmp_path / 'killed')], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env)
    try:
        wait_recording(proc, tmp_path / 'killed')
        assert len(processes_marked(mark)) >= 4
        proc.send_signal(signal.SIGKILL)   # the script alone: its nodes are in other sessions
        proc.communicate(timeout=10)
        deadline = time.monotonic() + 15.0
        while processes_marked(mark) and time.monotonic() < deadline:
            time.sleep(0.1)
        left = processes_marked(mark)
    finally:
        for pid in processes_marked(mark):
            os.kill(pid, signal.SIGKILL)
    assert left == [], 'nodes outlived the SIGKILLed launch.sh'
    # SIGHUP (a closed terminal) stops a run like Ctrl-C: summary, exit 0 (in a domain of its
    # own: the killed run's participants linger in the graph for their lease time)
    domain = spare_domain(int(os.environ['ROS_DOMAIN_ID']))
    bag = tmp_path / 'hup'
    rc, out, err, _ = launch_and_stop(bag, signal.SIGHUP, mark=uuid.uuid4().hex,
                                      env_extra={'ROS_DOMAIN_ID': str(domain)})
    assert rc == 0, err[-3000:]
    assert f'Summary of {bag}' in out


def test_summary_rate_is_the_publishers_not_the_recorders(tmp_path):
    """A recorder that stalled 0.5 s gets the queued samples in one burst: 150 Hz is published."""
    from manip_observer.bag.bagfile import BagWriter, joint_state
    period = 1_000_000_000 // 150
    stamps = [k * period for k in range(601)]  # 4 s at 150 Hz
    stall = 75  # the first 0.5 s arrive together at the end of the stall
    logs = [stamps[stall] + k for k in range(stall)] + stamps[stall:]
    with BagWriter(tmp_path / 'bag') as bag:
        bag.add_topic('/joint_states', 'sensor_msgs/msg/JointState')
        for log, stamp in zip(logs, stamps):
            bag.write_message('/joint_states', log, joint_state(stamp, ['a'], [0.0]))
    info = summarize(tmp_path / 'bag')['topics']['/joint_states']
    assert info['count'] == 601
    assert info['rate_hz'] == pytest.approx(150.0, rel=1e-3)
    assert info['receipt_rate_hz'] == pytest.approx(600 / 3.5, rel=1e-3)  # 171 Hz


def test_no_sim_runs_against_an_arm_started_apart(tmp_path):
    # the "real arm": a sim arm started here, apart from launch.sh, in the same ROS domain
    bag = tmp_path / 'bag'
    mark = uuid.uuid4().hex
    arm_log = (tmp_path / 'arm.log').open('w')
    # (its physics at 750 Hz, a common multiple of 150 and 250 still: the arm is not what is
    # tested, and the 2-core machine then has the CPU to keep the nodes at their rates)
    arm = subprocess.Popen([str(Path(sys.executable).parent / 'sim_arm_node'), '--ros-args',
                            '--params-file', str(ROOT / 'config' / 'manip_observer.yaml'),
                            '-p', 'sim_arm:physics_rate:=750.0'],
                           stdout=arm_log, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        rc, out, err = launch('--no-sim', '--duration', '8', '--record', str(bag), *LOADED,
                              mark=mark)
        assert arm.poll() is None, 'launch.sh stopped the arm it did not start'
    finally:
        arm.send_signal(signal.SIGINT)
        try:
            arm.wait(timeout=15)
        except subprocess.TimeoutExpired:
            arm.kill()
            arm.wait(timeout=10)
        arm_log.close()
    assert rc == 0, err[-3000:]
    assert '--no-sim: no simulated arm is started' in err
    assert processes_marked(mark) == []
    summary = summarize(bag)
    # no ground truth from a real arm: not recorded; tracking taken on the measurement
    assert set(summary['topics']) == {'/joint_states', '/joint_states_estimated',
                                      '/effort_controller/commands', '/desired_joint_states',
                                      '/diagnostics'}
    assert summary['tracking']['position'] == 'measured'
    assert summary['tracking']['samples'] > 300
    assert max(summary['tracking']['pos_err_rms_deg']) < TRACKING_RMS_MAX_DEG
    assert 'tracking RMS, measured q - q_d' in out
    # the loop closed through the arm apart: it followed the move toward the goal
    with BagReader(bag) as reader:
        last = [reader.deserialize(m.rawdata, m.msgtype).position for m in reader.messages()
                if m.topic == '/joint_states'][-1]
    assert last[0] > 0.5 * GOAL[0] and last[1] > 0.5 * GOAL[1]


def test_no_sim_without_an_arm_fails_and_says_why(tmp_path):
    rc, out, err = launch('--no-sim', '--duration', '3', '--record', str(tmp_path / 'bag'),
                          mark=uuid.uuid4().hex)
    assert rc == 1
    assert 'the observer estimated nothing' in err
