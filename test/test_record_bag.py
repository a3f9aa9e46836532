"""record_bag as a process: records an in-process publisher's topics, stops cleanly, refuses."""

import os
from pathlib import Path
import shutil
import signal
import sqlite3
import subprocess
import sys
import threading
import time
import uuid

from manip_observer.bag.bagfile import BagError, BagReader, typestore
from manip_observer.bag.reindex import reindex
import pytest
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rosbags.highlevel import AnyReader
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

BIN = Path(sys.executable).parent
STOP_TIMEOUT = 20.0  # seconds for record_bag to close its bag after a signal
WAIT_TIMEOUT = 20.0  # seconds for a recorder to subscribe, or for messages to flow

pytestmark = pytest.mark.timeout(120)


def wait_for(condition, timeout: float, what: str):
    """Poll ``condition`` every 20 ms until it holds; fail naming ``what`` after ``timeout``."""
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            pytest.fail(f'timed out after {timeout} s waiting for {what}')
        time.sleep(0.02)


class Talker:
    """A JointState publisher (and, once asked, a Float64MultiArray one) spun in a thread."""

    def __init__(self, prefix: str, paused: bool = False):
        """Start publishing ``<prefix>_js`` at 100 Hz in a fresh Context (or on :meth:`go`)."""
        self.paused = paused
        self.context = rclpy.context.Context()
        rclpy.init(context=self.context)
        self.node = Node(f'talker_{uuid.uuid4().hex[:8]}', context=self.context)
        self.js_topic = f'/{prefix}_js'
        self.array_topic = f'/{prefix}_array'
        self.js_pub = self.node.create_publisher(JointState, self.js_topic, 10)
        self.array_pub = None
        self.sent = {'js': 0, 'array': 0}
        self.timer = self.node.create_timer(0.01, self._tick)  # seconds: 100 Hz
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def _spin(self):
        while not self._stop.is_set() and self.context.ok():
            self.executor.spin_once(timeout_sec=0.05)

    def go(self):
        """Start publishing (a talker made with ``paused=True``)."""
        self.paused = False

    def pause(self):
        """Stop publishing; ``sent`` holds what was published."""
        self.paused = True

    def _tick(self):
        if self.paused:
            return
        msg = JointState()
        msg.header.stamp = self.node.get_clock().now().to_msg()
        msg.name = ['a', 'b']
        msg.position = [float(self.sent['js']), -1.0]
        self.js_pub.publish(msg)
        self.sent['js'] += 1
        if self.array_pub is not None:
            self.array_pub.publish(Float64MultiArray(data=[float(self.sent['array'])]))
            self.sent['array'] += 1

    def start_array(self):
        """Start publishing the second topic too (a topic that appears late)."""
        self.array_pub = self.node.create_publisher(Float64MultiArray, self.array_topic, 10)

    def subscribers(self, topic: str) -> int:
        """Return how many subscriptions match ``topic``."""
        return self.node.count_subscribers(topic)

    def close(self):
        """Stop spinning and shut the context down."""
        self._stop.set()
        self._thread.join(timeout=5.0)
        self.executor.shutdown(timeout_sec=1.0)
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)


@pytest.fixture
def paused_talker():
    """Yield a :class:`Talker` that publishes only once told to (:meth:`Talker.go`)."""
    t = Talker(f'rb_{uuid.uuid4().hex[:8]}', paused=True)
    try:
        yield t
    finally:
        t.close()


@pytest.fixture
def talker():
    """Yield a running :class:`Talker` on topics unique to the test."""
    t = Talker(f'rb_{uuid.uuid4().hex[:8]}')
    try:
        yield t
    finally:
        t.close()


def start_recorder(*args) -> subprocess.Popen:
    """Start ``record_bag`` in a session of its own."""
    return subprocess.Popen([str(BIN / 'record_bag'), *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)


def finish(proc: subprocess.Popen, sig=None, timeout: float = STOP_TIMEOUT):
    """Send ``sig`` (if any), wait bounded; kill the group on time-out. Return (rc, out, err)."""
    try:
        if sig is not None:
            proc.send_signal(sig)
        out, err = proc.communicate(timeout=timeout)
        return proc.returncode, out, err
    except subprocess.TimeoutExpired:
        kill_group(proc)
        pytest.fail(f'record_bag did not stop within {timeout} s')


def kill_group(proc: subprocess.Popen):
    """Kill the process group of ``proc`` (nothing is left running)."""
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    proc.communicate(timeout=10)


def read_back(bag: Path):
    """Return (storage, {topic: type}, {topic: [(log time, msg)]}, metadata count)."""
    msgs = {}
    with BagReader(bag) as reader:
        for m in reader.messages():
            msgs.setdefault(m.topic, []).append((m.timestamp,
                                                 reader.deserialize(m.rawdata, m.msgtype)))
        return reader.storage, reader.topics, msgs, reader.message_count


def written_counts(out: str) -> dict:
    """Parse record_bag's per-topic lines: {topic: (received, written)}."""
    counts = {}
    for line in out.splitlines():
        parts = line.split()
        if len(parts) >= 5 and parts[1] == 'received' and parts[3] == 'written':
            counts[parts[0]] = (int(parts[2]), int(parts[4]))
    return counts


@pytest.mark.parametrize('storage', ['sqlite3', 'mcap'])
def test_sigint_records_both_topics_raw(talker, tmp_path, storage):
    bag = tmp_path / 'bag'
    # the first topic given relative: recorded under its absolute name
    proc = start_recorder('-o', str(bag), '--storage', storage, talker.js_topic.lstrip('/'),
                          talker.array_topic)
    try:
        wait_for(lambda: talker.subscribers(talker.js_topic) > 0, WAIT_TIMEOUT,
                 'record_bag to subscribe')
        talker.start_array()  # appears only now: picked up by the discovery timer
        wait_for(lambda: talker.subscribers(talker.array_topic) > 0, WAIT_TIMEOUT,
                 'record_bag to subscribe to the late topic')
        start = talker.sent['array']
        wait_for(lambda: talker.sent['array'] - start >= 30, WAIT_TIMEOUT, 'messages')
        rc, out, err = finish(proc, signal.SIGINT)
        t_done = time.time_ns()
    finally:
        if proc.poll() is None:
            kill_group(proc)
    assert rc == 0, err
    assert 'Traceback' not in err
    assert (bag / 'metadata.yaml').is_file()
    got_storage, types, msgs, count = read_back(bag)
    assert got_storage == storage
    assert types == {talker.js_topic: 'sensor_msgs/msg/JointState',
                     talker.array_topic: 'std_msgs/msg/Float64MultiArray'}
    js, arr = msgs[talker.js_topic], msgs[talker.array_topic]
    assert len(arr) >= 25
    assert len(js) >= len(arr)
    assert count == len(js) + len(arr)
    # what it says it wrote is what is in the bag, and nothing received was dropped
    counts = written_counts(out)
    assert counts[talker.js_topic] == (len(js), len(js))
    assert counts[talker.array_topic] == (len(arr), len(arr))
    # content intact and in order; log time = receive time (after the header stamp, before
    # stop; how long after is the machine's)
    seq = [m.position[0] for _, m in js]
    assert seq == sorted(seq) and len(set(seq)) == len(seq)
    assert list(js[0][1].name) == ['a', 'b'] and js[0][1].position[1] == -1.0
    for log_time, m in js:
        stamp = m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec
        assert stamp <= log_time <= t_done
    assert [m.data[0] for _, m in arr] == sorted(m.data[0] for _, m in arr)


def test_duration_stops_by_itself(talker, tmp_path):
    bag = tmp_path / 'bag'
    t0 = time.monotonic()
    proc = start_recorder('-o', str(bag), '--duration', '2', talker.js_topic)
    try:
        rc, out, err = finish(proc, None, timeout=2.0 + STOP_TIMEOUT)
    finally:
        if proc.poll() is None:
            kill_group(proc)
    elapsed = time.monotonic() - t0
    assert rc == 0, err
    assert elapsed >= 2.0
    assert 'stopped by duration' in out
    _, types, msgs, _ = read_back(bag)
    assert types == {talker.js_topic: 'sensor_msgs/msg/JointState'}
    # what it took in during its 2 s (less the discovery time: the machine's), no more than sent
    assert 0 < len(msgs[talker.js_topic]) <= talker.sent['js']


@pytest.mark.parametrize('sig', [signal.SIGTERM, signal.SIGHUP], ids=['SIGTERM', 'SIGHUP'])
def test_a_stop_signal_leaves_a_complete_bag(talker, tmp_path, sig):
    # SIGHUP (a closed terminal) closes the bag as SIGTERM does
    bag = tmp_path / 'bag'
    proc = start_recorder('-o', str(bag), talker.js_topic)
    try:
        wait_for(lambda: talker.subscribers(talker.js_topic) > 0, WAIT_TIMEOUT,
                 'record_bag to subscribe')
        start = talker.sent['js']
        wait_for(lambda: talker.sent['js'] - start >= 30, WAIT_TIMEOUT, 'messages')
        rc, out, err = finish(proc, sig)
    finally:
        if proc.poll() is None:
            kill_group(proc)
    assert rc == 0, err
    assert f'stopped by {signal.Signals(sig).name}' in out
    _, _, msgs, count = read_back(bag)
    assert count == len(msgs[talker.js_topic]) >= 25
    assert written_counts(out)[talker.js_topic] == (count, count)


def test_no_publisher_still_closes_the_bag(tmp_path):
    bag = tmp_path / 'bag'
    proc = start_recorder('-o', str(bag), '--duration', '0.5', f'/none_{uuid.uuid4().hex}')
    rc, out, err = finish(proc, None)
    assert rc == 0, err
    assert 'nothing recorded' in err
    _, types, msgs, count = read_back(bag)
    assert (types, msgs, count) == ({}, {}, 0)


def test_existing_bag_is_refused(tmp_path):
    bag = tmp_path / 'bag'
    bag.mkdir()
    (bag / 'keep').write_text('x')
    proc = start_recorder('-o', str(bag), '/joint_states')
    rc, out, err = finish(proc, None)
    assert rc == 2
    assert len(err.strip().splitlines()) == 1 and str(bag) in err
    assert 'Traceback' not in err
    assert sorted(p.name for p in bag.iterdir()) == ['keep']


@pytest.mark.parametrize('args', [
    ['/joint_states'],                                 # no -o
    ['-o', 'x'],                                       # no topic
    ['-o', 'x', '--storage', 'rosbag', '/t'],          # unknown storage
    ['-o', 'x', '--duration', '-1', '/t'],             # negative duration
    ['-o', 'x', '--duration', 'soon', '/t'],           # not a number
])
def test_bad_usage_is_one_line_exit_2(tmp_path, args):
    proc = subprocess.run([str(BIN / 'record_bag'), *args], capture_output=True, text=True,
                          timeout=60, cwd=tmp_path)
    assert proc.returncode == 2
    assert len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert 'Traceback' not in proc.stderr
    assert not (tmp_path / 'x').exists()


JS_TYPE = 'sensor_msgs/msg/JointState'
RATE = 100.0  # Hz, the talker's rate


def wait_ready(proc: subprocess.Popen, ready_file: Path):
    """Wait (bounded) for record_bag's --ready-file; fail if it exits first."""
    def ready():
        if proc.poll() is not None:
            pytest.fail(f'record_bag exited early ({proc.returncode}): {proc.communicate()[1]}')
        return ready_file.is_file()
    wait_for(ready, WAIT_TIMEOUT, 'record_bag to report ready')


def sequence(bag: Path, topic: str) -> list:
    """Return the talker's sequence numbers recorded on ``topic``, in log-time order."""
    _, _, msgs, _ = read_back(bag)
    return [int(m.position[0]) for _, m in msgs.get(topic, [])]


def committed(bag: Path, copy: Path) -> int:
    """Return the messages a bag being recorded holds committed: a copy, reindexed, counted."""
    shutil.rmtree(copy, ignore_errors=True)
    try:
        shutil.copytree(bag, copy)
        return reindex(copy)['message_count']
    except (BagError, OSError, sqlite3.Error):   # a file caught mid-write: look again
        return -1


@pytest.mark.parametrize('storage', ['sqlite3', 'mcap'])
def test_sigkill_keeps_every_committed_message(paused_talker, tmp_path, storage):
    talker = paused_talker
    bag, ready = tmp_path / 'bag', tmp_path / 'ready'
    # typed: subscribed at once; --wait-for: ready once the talker's publisher is matched
    proc = start_recorder('-o', str(bag), '--storage', storage, '--ready-file', str(ready),
                          '--wait-for', f'{talker.js_topic}:{JS_TYPE}')
    try:
        wait_ready(proc, ready)
        wait_for(lambda: talker.js_pub.get_subscription_count() > 0, WAIT_TIMEOUT, 'matching')
        talker.go()
        wait_for(lambda: talker.sent['js'] >= 3 * RATE, WAIT_TIMEOUT, '3 s of messages')
        talker.pause()
        sent = talker.sent['js']
        # the recorder commits on its own schedule (every commit_period of its clock, however
        # late a loaded machine runs it): once all that was sent is committed, SIGKILL it.
        # What a commit holds survives the kill; how soon the commit came is the machine's
        wait_for(lambda: committed(bag, tmp_path / 'copy') == sent, WAIT_TIMEOUT,
                 'record_bag to commit what it received')
        os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate(timeout=STOP_TIMEOUT)
    finally:
        if proc.poll() is None:
            kill_group(proc)
    # in place, incomplete: no metadata.yaml, nothing hidden beside it, refused with a hint
    assert not (bag / 'metadata.yaml').exists()
    shutil.rmtree(tmp_path / 'copy', ignore_errors=True)
    assert sorted(p.name for p in tmp_path.iterdir()) == ['bag', 'ready']
    with pytest.raises(BagError, match='reindex_bag'):
        BagReader(bag).open()
    res = subprocess.run([str(BIN / 'reindex_bag'), str(bag)], capture_output=True, text=True,
                         timeout=60)
    assert res.returncode == 0, res.stderr
    seq = sequence(bag, talker.js_topic)
    # from the first message published, no gap, every committed message recovered
    assert seq == list(range(len(seq))), 'a gap in the recovered messages'
    assert len(seq) == sent, f'sent and committed {sent}, recovered {len(seq)}'
    _, _, msgs, count = read_back(bag)
    assert count == len(seq)
    with AnyReader([bag], default_typestore=typestore()) as reader:  # rosbags, at BAG's path
        assert reader.message_count == len(seq)
    meta = (bag / 'metadata.yaml').read_text()
    assert "recovered: 'true'" in meta


@pytest.mark.parametrize('storage, option', [('sqlite3', ['--split-seconds', '1']),
                                             ('mcap', ['--split-size', '0.01'])])
def test_split_bag_reads_back_merged(paused_talker, tmp_path, storage, option):
    talker = paused_talker
    bag, ready = tmp_path / 'bag', tmp_path / 'ready'
    proc = start_recorder('-o', str(bag), '--storage', storage, '--ready-file', str(ready),
                          *option, '--wait-for', f'{talker.js_topic}:{JS_TYPE}')
    try:
        wait_ready(proc, ready)
        wait_for(lambda: talker.js_pub.get_subscription_count() > 0, WAIT_TIMEOUT, 'matching')
        talker.go()
        wait_for(lambda: talker.sent['js'] >= 3.5 * RATE, WAIT_TIMEOUT, '3.5 s of messages')
        talker.pause()
        sent = talker.sent['js']
        rc, out, err = finish(proc, signal.SIGINT)
    finally:
        if proc.poll() is None:
            kill_group(proc)
    assert rc == 0, err
    files = sorted(p.name for p in bag.iterdir() if p.name != 'metadata.yaml')
    assert len(files) >= 3, files
    seq = sequence(bag, talker.js_topic)
    assert seq == list(range(sent))  # every message, in order across the files
    # a killed split bag recovers all its files
    (bag / 'metadata.yaml').unlink()
    res = subprocess.run([str(BIN / 'reindex_bag'), str(bag)], capture_output=True, text=True,
                         timeout=60)
    assert res.returncode == 0, res.stderr
    assert sequence(bag, talker.js_topic) == seq


def test_wait_for_reports_ready_once_the_publisher_is_matched(tmp_path):
    bag, ready = tmp_path / 'bag', tmp_path / 'ready'
    prefix = f'rb_{uuid.uuid4().hex[:8]}'
    proc = start_recorder('-o', str(bag), '--ready-file', str(ready), '--wait-for',
                          f'/{prefix}_js')
    late = None
    try:
        # no publisher: the recorder runs, subscribed to nothing, and is not ready
        deadline = time.monotonic() + 2.0  # seconds of looking for a wrong 'ready'
        while time.monotonic() < deadline:
            assert proc.poll() is None, proc.communicate()[1]
            assert not ready.exists()
            time.sleep(0.05)
        late = Talker(prefix)
        wait_ready(proc, ready)
        rc, out, err = finish(proc, signal.SIGINT)
    finally:
        if proc.poll() is None:
            kill_group(proc)
        if late is not None:
            late.close()
    assert rc == 0, err
    assert 'record_bag: ready' in out


@pytest.mark.parametrize('args', [
    ['-o', 'x', '--commit-period', '0', '/t'],
    ['-o', 'x', '--split-size', '-2', '/t'],
    ['-o', 'x', '/t:NotAType'],
    ['-o', 'x', '/t:no_such_pkg/msg/Thing'],
])
def test_bad_new_options_are_one_line_exit_2(tmp_path, args):
    proc = subprocess.run([str(BIN / 'record_bag'), *args], capture_output=True, text=True,
                          timeout=60, cwd=tmp_path)
    assert proc.returncode == 2, proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert not (tmp_path / 'x').exists()
