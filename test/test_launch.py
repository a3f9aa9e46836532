"""scripts/launch.sh as a process: the live loop runs, is recorded, summarised, and stopped."""

import json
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

# These runs are on the wall clock of a machine the suite shares: they assert what a loaded
# machine cannot break (the run's safety envelope, the loop closed, counts exact by
# construction). The loop's accuracy (rates, tracking and estimation RMS) is asserted in
# lockstep, where a run is the same run on any machine: test_lockstep (every sample, tracking
# against the offline experiment) and test_nodes (tracking and estimation of the three nodes).

pytestmark = pytest.mark.timeout(240)
live = pytest.mark.live


#: a wall-clock run inside the suite, on a loaded machine: its tracking is not judged (the
#: machine starved to a fifth of the loop's rate gave 28 deg). Accuracy is judged in lockstep
#: (test_lockstep, test_nodes), the default 2 deg on the idle machine (docs/performance.md)
LOADED = ('--max-error', '360')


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


def launch_and_stop(bag: Path, sig: int, *args, mark: str, env_extra=None, before_stop=None):
    """
    Run launch.sh until its bag holds a second of joint states, then send it ``sig``.

    The recorder writes its bag in place and commits as it goes (the nodes start only once it
    is ready). Return (exit code, stdout, stderr, the marked processes still running after it
    exited); those are killed. ``before_stop`` is called just before the signal.
    """
    env = dict(os.environ, MANIP_OBSERVER_LAUNCH_ID=mark, **(env_extra or {}))
    proc = subprocess.Popen(['bash', str(LAUNCH), '--duration', '60', '--record', str(bag),
                             *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=env, start_new_session=True)
    try:
        wait_recording(proc, bag)
        if before_stop is not None:
            before_stop()
        proc.send_signal(sig)
        out, err = proc.communicate(timeout=LAUNCH_TIMEOUT)
    finally:
        left = reap(proc, mark)
    return proc.returncode, out, err, left


#: what launch.sh prints when a run failed for a reason other than launch_summary's checks
RUN_FAILURES = ('died early', 'did not stop within', 'on SIGINT; its log', 'no bag at',
                'did not reach')


def envelope_held(rc: int, err: str) -> None:
    """
    Check that a wall-clock run stopped cleanly within its safety envelope.

    The envelope: no command within 1 % of an effort limit (launch_summary's check), no
    runaway, every process up to the end and stopped in order.
    Two more of launch_summary's checks fail a run on a loaded machine, and are not judged
    here: a node below 90 % of its rate, and the watchdog's fail-safe response to a stall (a
    brake, a latched fault: an ERROR on /diagnostics).
    """
    failed = [line.split('FAILED: ', 1)[1] for line in err.splitlines()
              if 'launch_summary: FAILED: ' in line]
    machine = [f for f in failed if re.search(r': ran at [\d.]+ Hz, below 90 % of ', f)
               or (re.match(r'/\w+: ERROR \(', f) and 'runaway' not in f)]
    assert failed == machine, err[-3000:]
    assert not any(why in err for why in RUN_FAILURES), err[-3000:]
    assert rc == (1 if failed else 0), err[-3000:]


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


@live
def test_launch_runs_records_summarises_and_stops_on_ctrl_c(tmp_path):
    bag = tmp_path / 'bag'
    mark = uuid.uuid4().hex
    # SIGINT (what Ctrl-C sends the script) once the bag holds a second of joint states: a
    # deadline on the wall clock would count the machine's start-up (the deadline's stop is
    # test_no_sim_runs_against_an_arm_started_apart's, and every lockstep run's)
    logs = tmp_path / 'logs'   # launch.sh's log folder, made in TMPDIR (gone after a success)
    logs.mkdir()
    started = {}

    def read_logs():
        for name in ('observer_node', 'controller_node'):
            started[name] = next(logs.glob(f'*/{name}.log')).read_text()

    rc, out, err, left = launch_and_stop(bag, signal.SIGINT, *LOADED, mark=mark,
                                         env_extra={'TMPDIR': str(logs)}, before_stop=read_logs)
    envelope_held(rc, err)
    assert 'interrupted' in err
    assert left == [], f'processes left running: {left}'
    assert (bag / 'metadata.yaml').is_file()
    # the model is the plant's: each node given the sim arm's URDF, none waited for
    # /robot_description nor fell back to the PUMA
    urdf = ROOT / 'config' / 'puma560_links23.urdf'
    for name, log in started.items():
        # the sim arm's URDF, passed on: no fallback (a loaded machine may add other WARNs)
        assert f'URDF from {urdf}: joints shoulder, elbow' in log, log
        assert "the simulated demo's model" not in log, log

    summary = summarize(bag)
    topics = summary['topics']
    # the loop's topics came (how many is the machine's: test_lockstep counts them exactly);
    # /diagnostics too, unless the stop came before a node's first report (that each node
    # reports is test_faults' test_every_node_reports_on_diagnostics)
    loop = {'/joint_states', '/joint_states_true', '/joint_states_estimated',
            '/effort_controller/commands', '/desired_joint_states'}
    assert loop <= set(topics) <= loop | {'/diagnostics'}, topics
    assert set(summary['nodes']) <= {'/sim_arm', '/observer', '/controller'}
    assert 'final counters' in err and 'sent ' in err and 'published ' in err
    one_command_per_estimate(err)

    # the desired trajectory starts at the arm's initial (measured, noisy: sigma 0.0014 rad)
    # position, q = 0; the move's progress by the run's end is the machine's
    with BagReader(bag) as reader:
        q_d = [reader.deserialize(m.rawdata, m.msgtype).position
               for m in reader.messages(['/desired_joint_states'])]
    assert all(abs(q_d[0][j]) < 0.01 for j in range(2))

    assert summary['joints'] == ['shoulder', 'elbow']
    tracking, estimation = summary['tracking'], summary['estimation']
    for j in range(2):
        assert math.isfinite(tracking['pos_err_rms_deg'][j])
        assert math.isfinite(estimation['est_err_rms'][j])

    # the printed summary is that of the bag
    assert f'Summary of {bag}' in out
    assert 'tracking error RMS' in out and 'estimation error RMS' in out
    shown = next(line for line in out.splitlines() if 'tracking error RMS' in line)
    assert f'{tracking["pos_err_rms_deg"][0]:.4f}' in shown


@live
@pytest.mark.parametrize('handoff', ['memory', 'topic'])
def test_composed_runs_records_and_stops_on_ctrl_c(tmp_path, handoff):
    """--composed: the three nodes in one run_composed process, either handoff, stopped."""
    bag = tmp_path / 'bag'
    mark = uuid.uuid4().hex
    # stopped once the bag holds a second of joint states (waited for: the machine's pace)
    rc, out, err, left = launch_and_stop(bag, signal.SIGINT, '--composed', '--handoff', handoff,
                                         *LOADED, mark=mark)
    envelope_held(rc, err)
    assert left == [], f'processes left running: {left}'
    summary = summarize(bag)
    assert set(summary['nodes']) <= {'/sim_arm', '/observer', '/controller'}
    # the closing lines come from the one process's log
    assert err.count('published ') >= 2 and 'sent ' in err
    # the commands came, one per estimate at most, whichever way the estimates were handed over
    one_command_per_estimate(err)
    assert summary['topics']['/effort_controller/commands']['count'] > 0
    assert f'Summary of {bag}' in out


@live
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


@live
@pytest.mark.parametrize('args, words', [
    (['--bogus'], "unknown argument '--bogus'"), (['--duration'], 'expects a value'),
    (['--duration', 'soon'], 'not a number of seconds'),
    (['--params', '/no/such/file.yaml'], 'no such readable file'),
    (['--handoff', 'memory'], 'topic or memory, with --composed'),
    (['--composed', '--handoff', 'shared'], 'topic or memory, with --composed'),
    (['--composed', '--handoff'], '--handoff: expects a value'),
    (['--control'], 'with --no-sim only'), (['--allow-shipped-urdf'], 'with --no-sim only'),
    (['--no-sim', '--composed'], 'with --control only'),
])
def test_bad_usage_exits_2(tmp_path, args, words):
    rc, out, err = launch('--record', str(tmp_path / 'bag'), *args, mark=uuid.uuid4().hex,
                          timeout=30.0)
    assert rc == 2
    assert len(err.strip().splitlines()) == 1, err
    assert words in err, err   # refused by the check of that option, not by another
    assert not (tmp_path / 'bag').exists()


@live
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


@live
def test_max_error_fails_the_run(tmp_path):
    # in lockstep: 2 s of the arm's time, however long the machine takes to start and run it
    mark = uuid.uuid4().hex
    rc, out, err = launch('--lockstep', '--duration', '2', '--record', str(tmp_path / 'bag'),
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


@live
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
    rc, out, err, left = launch_and_stop(bag, signal.SIGHUP, mark=uuid.uuid4().hex,
                                         env_extra={'ROS_DOMAIN_ID': str(domain)})
    # the stop is judged (its tracking is the machine's: a wall-clock run on a loaded machine
    # may miss --max-error, and test_lockstep judges the tracking)
    assert 'interrupted' in err and left == [], err[-3000:]
    assert not any(why in err for why in RUN_FAILURES), err[-3000:]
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


def _estimates_only_bag(path: Path, estimates: int) -> None:
    """Write 10 samples on /arm/joint_states, ``estimates`` estimates and one observer status."""
    from manip_observer.bag.bagfile import BagWriter, joint_state, typestore
    types = typestore().types
    period = 1_000_000_000 // 150
    with BagWriter(path) as bag:
        bag.add_topic('/arm/joint_states', 'sensor_msgs/msg/JointState')
        bag.add_topic('/joint_states_estimated', 'sensor_msgs/msg/JointState')
        bag.add_topic('/diagnostics', 'diagnostic_msgs/msg/DiagnosticArray')
        for k in range(10):
            bag.write_message('/arm/joint_states', k * period,
                              joint_state(k * period, ['a', 'b'], [0.0, 0.0]))
        for k in range(estimates):
            bag.write_message('/joint_states_estimated', k * period,
                              joint_state(k * period, ['a', 'b'], [0.0, 0.0], [0.0, 0.0]))
        kv = types['diagnostic_msgs/msg/KeyValue']
        status = types['diagnostic_msgs/msg/DiagnosticStatus'](
            level=1, name='/observer', message='2 rejected', hardware_id='',
            values=[kv(key='estimates', value=str(estimates)),
                    kv(key='rejected', value="{'jump': 2}")])
        header = joint_state(9 * period, []).header
        bag.write_message('/diagnostics', 9 * period,
                          types['diagnostic_msgs/msg/DiagnosticArray'](header=header,
                                                                       status=[status]))


@pytest.mark.parametrize('estimates', [0, 8])
def test_estimates_only_summary_counts_under_the_remapped_names(tmp_path, estimates, capsys):
    """launch_summary --estimates-only --remap: counts and rejections; no estimate fails it."""
    from manip_observer.cli.launch_summary import main
    _estimates_only_bag(tmp_path / 'bag', estimates)
    rc = main([str(tmp_path / 'bag'), '--estimates-only', '--max-error', '0',
               '--remap', 'joint_states:=/arm/joint_states'])
    out, err = capsys.readouterr()
    assert f'  estimates: {estimates} on /joint_states_estimated for 10 samples on ' \
           "/arm/joint_states; rejected 2 {'jump': 2}" in out.splitlines(), out
    assert 'tracking' not in out and 'estimation error' not in out
    if estimates:
        assert rc == 0 and err == '', err   # --max-error is not a criterion here
    else:
        assert rc == 1
        assert err.strip() == ('launch_summary: FAILED: no estimates on /joint_states_estimated '
                               '(10 samples on /arm/joint_states)')
    # without the remapping the samples are not found
    summary = summarize(tmp_path / 'bag', estimates_only=True)
    assert summary['estimates']['samples'] == 0


@live
def test_no_sim_control_runs_against_an_arm_started_apart(tmp_path):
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
        rc, out, err = launch('--no-sim', '--control', '--allow-shipped-urdf', '--duration', '8',
                              '--record', str(bag), *LOADED,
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
    envelope_held(rc, err)
    assert '--no-sim --control: no simulated arm is started' in err
    assert processes_marked(mark) == []
    summary = summarize(bag)
    # no ground truth from a real arm: not recorded; tracking taken on the measurement
    assert set(summary['topics']) == {'/joint_states', '/joint_states_estimated',
                                      '/effort_controller/commands', '/desired_joint_states',
                                      '/diagnostics'}
    assert summary['tracking']['position'] == 'measured'
    assert summary['tracking']['samples'] > 0
    assert 'tracking RMS, measured q - q_d' in out
    # the loop closed through the arm apart: it left its start toward the goal (how far by the
    # end of the run is the machine's: 0.05 rad is 35 sigma of the measurement noise)
    with BagReader(bag) as reader:
        last = [reader.deserialize(m.rawdata, m.msgtype).position for m in reader.messages()
                if m.topic == '/joint_states'][-1]
    assert last[0] > 0.05 and last[1] > 0.05


@live
def test_no_sim_without_an_arm_fails_and_says_why(tmp_path):
    rc, out, err = launch('--no-sim', '--allow-shipped-urdf', '--duration', '3', '--record',
                          str(tmp_path / 'bag'), mark=uuid.uuid4().hex)
    assert rc == 1
    assert 'the observer estimated nothing' in err
    assert 'launch_summary: FAILED: no estimates on /joint_states_estimated' in err


#: the stand-in driver of an arm: publishes a two-joint arm's joint_states (the shipped URDF's
#: joints, a slow sine; or argv[2]'s JSON [names, centres]) at 150 Hz on /arm/joint_states in
#: the test's domain, once observer and recorder subscribe, until SIGINT; says so once it has
#: published the first argv[1] samples; with argv[3] 'stop' it publishes no more after those
STAND_IN = r"""
import json, math, signal, sys, time
stop = []
signal.signal(signal.SIGINT, lambda *_: stop.append(1))
import rclpy
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from manip_observer.config.paths import use_package_dds_profile
use_package_dds_profile()
rclpy.init()
node = rclpy.create_node('arm_driver')
pub = node.create_publisher(JointState, '/arm/joint_states',
                            QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE))
count = int(sys.argv[1])
names, centre = json.loads(sys.argv[2]) if len(sys.argv) > 2 else (['shoulder', 'elbow'], [0, 0])
last = count if sys.argv[3:] == ['stop'] else None
deadline = time.monotonic() + 60.0
while pub.get_subscription_count() < 2 and time.monotonic() < deadline:
    time.sleep(0.01)
start = time.monotonic()
k = 0
while not stop:
    if k != last:
        msg = JointState(name=names)
        msg.header.stamp = node.get_clock().now().to_msg()
        wave = (0.2 * math.sin(k / 150.0), 0.1 * math.cos(k / 150.0))
        msg.position = [c + wave[j % 2] for j, c in enumerate(centre)]
        pub.publish(msg)
        k += 1
        if k == count:
            print(f'published {count}', flush=True)
    time.sleep(max(0.0, start + k / 150.0 - time.monotonic()))
"""


@live
def test_no_sim_refuses_the_shipped_urdf(tmp_path):
    """A real arm is not driven with the PUMA's model: '' or the shipped file, exit 2."""
    shipped = ROOT / 'config' / 'puma560_links23.urdf'
    for extra in ([], ['--control'], ['--', '--ros-args', '-p', f'urdf_path:={shipped}']):
        rc, out, err = launch('--no-sim', '--record', str(tmp_path / 'bag'), *extra,
                              mark=uuid.uuid4().hex, timeout=60.0)
        assert rc == 2, err
        assert len(err.strip().splitlines()) == 1, err
        assert 'configure_arm --urdf FILE -o FILE' in err, err
        assert not (tmp_path / 'bag').exists()


@live
def test_no_sim_estimates_only_on_a_remapped_arm(tmp_path):
    """--no-sim: the observer and the recorder on /arm/joint_states; nothing commanded."""
    samples = 300   # 2 s at 150 Hz before the stop
    urdf = tmp_path / 'arm.urdf'   # the arm's own file (the PUMA's text, not the shipped file)
    urdf.write_text((ROOT / 'config' / 'puma560_links23.urdf').read_text())
    bag = tmp_path / 'bag'
    mark = uuid.uuid4().hex
    # the observer takes every sample (reliable, deep queues): the count below is exact
    env = dict(os.environ, MANIP_OBSERVER_STREAM_QOS='reliable:1000')
    arm = subprocess.Popen([sys.executable, '-c', STAND_IN, str(samples)], env=env,
                           stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                           start_new_session=True)
    proc = subprocess.Popen(
        ['bash', str(LAUNCH), '--no-sim', '--duration', '60', '--record', str(bag),
         '--', '--ros-args', '-r', 'joint_states:=/arm/joint_states',
         '-p', f'urdf_path:={urdf}'],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        env=dict(env, MANIP_OBSERVER_LAUNCH_ID=mark), start_new_session=True)
    try:
        line = arm.stdout.readline()   # once the first samples are out
        assert line.strip() == f'published {samples}', line
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=LAUNCH_TIMEOUT)
    finally:
        reap(proc, mark)
        arm.send_signal(signal.SIGINT)
        arm.communicate(timeout=15)
    envelope_held(proc.returncode, err)
    assert 'no command is sent' in err
    assert 'controller_node' not in err and not re.search(r'\bsent \d+ commands', err)
    # every sample estimated (reliable and deep: the observer got the first ones at least),
    # none rejected
    estimates = int(re.search(r'published (\d+) estimates; rejected 0;', err).group(1))
    assert estimates >= samples, err[-3000:]
    summary = summarize(bag, names={'/joint_states': '/arm/joint_states'},
                        estimates_only=True)
    topics = summary['topics']
    assert set(topics) == {'/arm/joint_states', '/joint_states_estimated', '/diagnostics',
                           '/effort_controller/commands'}, topics
    assert topics['/effort_controller/commands']['count'] == 0
    assert set(summary['nodes']) <= {'/observer'}
    # the summary: counts and rejections, no tracking
    assert f'Summary of {bag} (' in out and ', estimates only' in out
    shown = next(line for line in out.splitlines() if line.startswith('  estimates: '))
    assert f'on /joint_states_estimated for {topics["/arm/joint_states"]["count"]} samples ' \
           'on /arm/joint_states; rejected 0' in shown, shown
    assert 'tracking' not in out


@live
def test_no_sim_keeps_the_callers_ros_domain(tmp_path, monkeypatch):
    """--no-sim takes no isolated default: an unset ROS_DOMAIN_ID stays ROS's (0)."""
    # discovery OFF: the nodes of this run see no other process (nor each other)
    monkeypatch.delenv('ROS_DOMAIN_ID')
    monkeypatch.setenv('ROS_AUTOMATIC_DISCOVERY_RANGE', 'OFF')
    rc, out, err = launch('--no-sim', '--allow-shipped-urdf', '--duration', '1', '--record',
                          str(tmp_path / 'bag'), mark=uuid.uuid4().hex)
    assert 'ROS_DOMAIN_ID=0 (unset), discovery OFF,' in err, err[-3000:]
    assert rc == 1 and 'the observer estimated nothing' in err


@live
def test_the_guides_steps_on_a_four_joint_arm(tmp_path):
    """getting_started.md's "Your arm in ten minutes", steps 1 and 2, as written."""
    from arm_urdfs import small_arm_urdf, SMALL
    guide = (ROOT / 'docs' / 'getting_started.md').read_text()
    assert 'configure_arm --urdf my_arm.urdf -o arm.yaml\n' in guide
    assert 'scripts/launch.sh --no-sim --params arm.yaml --record bags/arm1 \\\n' \
           '    -- --ros-args -r joint_states:=/your/joint_states\n' in guide
    names = [f'joint{k}' for k in range(1, 5)]
    urdf = tmp_path / 'small4.urdf'
    urdf.write_text(small_arm_urdf())
    bin_dir = Path(sys.executable).parent
    done = subprocess.run([str(bin_dir / 'configure_arm'), '--urdf', str(urdf), '-o',
                           str(tmp_path / 'arm.yaml')], capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0, done.stderr
    bag = tmp_path / 'bag'
    mark = uuid.uuid4().hex
    # the observer takes every sample (reliable, deep queues): the counts below are exact
    env = dict(os.environ, MANIP_OBSERVER_STREAM_QOS='reliable:1000')
    centres = [upper / 2 for _, upper, _, _ in SMALL]   # mid-range, inside every limit
    arm = subprocess.Popen([sys.executable, '-c', STAND_IN, '1', json.dumps([names, centres])],
                           env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                           start_new_session=True)
    proc = subprocess.Popen(
        ['bash', str(LAUNCH), '--no-sim', '--params', str(tmp_path / 'arm.yaml'), '--record',
         str(bag), '--duration', '4', '--', '--ros-args', '-r',
         'joint_states:=/arm/joint_states'],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        env=dict(env, MANIP_OBSERVER_LAUNCH_ID=mark), start_new_session=True)
    try:
        out, err = proc.communicate(timeout=LAUNCH_TIMEOUT)
    finally:
        reap(proc, mark)
        arm.send_signal(signal.SIGINT)
        arm.communicate(timeout=15)
    assert proc.returncode == 0, err[-3000:]
    assert 'no command is sent' in err and 'controller_node' not in err
    published = re.search(r'published (\d+) estimates; rejected 0;', err)
    assert published, err[-3000:]
    stamps = {'/arm/joint_states': [], '/joint_states_estimated': []}
    commands = 0
    with BagReader(bag) as reader:
        for m in reader.messages():
            if m.topic in stamps:
                msg = reader.deserialize(m.rawdata, m.msgtype)
                assert list(msg.name) == names, (m.topic, msg.name)
                stamps[m.topic].append((msg.header.stamp.sec, msg.header.stamp.nanosec))
            commands += m.topic == '/effort_controller/commands'
    samples, estimates = stamps['/arm/joint_states'], stamps['/joint_states_estimated']
    assert len(samples) > 150, len(samples)   # the run had a second of samples at least
    # every sample the observer received was estimated, none rejected: the bag's estimates are
    # its samples' from the observer's first to the last one recorded (the stand-in publishes
    # before the observer has matched it, and the recorder stops first: its first samples and
    # the latest estimates may be outside that window)
    assert int(published.group(1)) >= len(estimates), (published.group(0), len(estimates))
    assert len(estimates) > 150, len(estimates)
    assert estimates == [s for s in samples if estimates[0] <= s <= estimates[-1]]
    print(f'{len(samples)} samples, {len(estimates)} estimates recorded; '
          f'{published.group(0)}')
    assert commands == 0   # nothing commanded
