"""play_bag: the live observer on a played bag gives the estimates replay_bag gives offline."""

import os
from pathlib import Path
import signal
import subprocess
import sys
import time
import uuid

from manip_observer.bag.bagfile import BagReader, stamp_to_ns
import numpy as np
import pytest
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from sensor_msgs.msg import JointState

BIN = Path(sys.executable).parent
ROOT = Path(__file__).resolve().parent.parent
SAMPLE = ROOT / 'bags' / 'puma_paper_sqlite3'
PARAMS = ROOT / 'config' / 'manip_observer.yaml'
PLAYED = ('/joint_states', '/effort_controller/commands')
START_TIMEOUT = 30.0  # seconds for the observer to come up
PLAY_TIMEOUT = 60.0  # seconds for play_bag to play the 11 s sample at its recorded pace
# The live estimates may differ from replay_bag's only through the effort timing: offline a
# command holds from its log time; live, from the observer's /clock value when it takes the
# command. That is the log time, or the time of the message played before it when the command
# overtakes its /clock message (two topics, no order between them), or a later time when the
# observer lags: its /clock queue is depth 1, best effort, so a lagging observer reads the newest
# clock for an older command. Unloaded, the difference is 0.04 rad/s at most, 0.003 RMS
# (every command one message early offline: 0.035 at most); a loaded machine doubles the max.
# Tolerance: the median sample's difference below a third of the observer's own RMS error on
# this bag (0.030, 0.046 rad/s against the truth).
TOLERANCE_MEDIAN = 0.01  # rad/s
#: s without an estimate after the play: nothing more in flight (an estimate takes ms)
QUIET = 1.0

pytestmark = pytest.mark.timeout(180)


def offline_estimates(tmp_path: Path) -> dict:
    """Return ``{stamp ns: velocity}`` of ``replay_bag`` on the sample bag."""
    out = tmp_path / 'replayed'
    res = subprocess.run([str(BIN / 'replay_bag'), str(SAMPLE), '-o', str(out)],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    est = {}
    with BagReader(out) as reader:
        for m in reader.messages(['/joint_states_estimated']):
            msg = reader.deserialize(m.rawdata, m.msgtype)
            est[stamp_to_ns(msg.header.stamp)] = np.asarray(msg.velocity)
    return est


def early_effort_estimates() -> dict:
    """
    Return ``{stamp ns: velocity}`` with every command taken one message early.

    Live, the observer takes a command at its /clock time, which is the command's log time,
    or, when the command overtakes its /clock message, the log time of the message played
    before it (up to 4 ms earlier). This is the estimate with every command that early: the
    scale of the effort-timing difference between the live observer and replay_bag.
    """
    from manip_observer.bag.bagfile import ns_to_sec
    from manip_observer.config.params import load_params, node_params
    from manip_observer.offline.replay import make_pipeline, ReplaySettings

    pipe = make_pipeline(ReplaySettings(), node_params(load_params(None), 'observer'))
    est = {}
    previous = None
    with BagReader(SAMPLE) as reader:
        for m in reader.messages(['/joint_states', '/effort_controller/commands']):
            msg = reader.deserialize(m.rawdata, m.msgtype)
            if m.topic == '/effort_controller/commands':
                pipe.add_effort(ns_to_sec(previous if previous is not None else m.timestamp),
                                msg.data)
            else:
                stamp = stamp_to_ns(msg.header.stamp)
                out = pipe.add_joint_state(ns_to_sec(stamp), list(msg.name), msg.position)
                if out is not None:
                    est[stamp] = np.asarray(out.v)
            previous = m.timestamp
    return est


def stop(proc: subprocess.Popen) -> str:
    """SIGINT ``proc``, wait bounded, kill its group if needed; return its stderr."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
    try:
        return proc.communicate(timeout=15)[1]
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        return proc.communicate(timeout=10)[1]


def test_live_observer_on_played_bag_equals_replay(tmp_path):
    offline = offline_estimates(tmp_path)
    context = rclpy.context.Context()
    rclpy.init(context=context)
    node = Node('play_bag_tester', context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    live = {}

    def on_estimate(msg):
        live[stamp_to_ns(msg.header.stamp)] = np.asarray(msg.velocity)

    # a namespace of this test's own: the observer's topics and the played ones, remapped
    ns = f'/pb{uuid.uuid4().hex[:8]}'
    remaps = [a for t in PLAYED for a in ('-r', f'{t}:={ns}{t}')]
    sub = node.create_subscription(JointState, f'{ns}/joint_states_estimated', on_estimate,
                                   1000)
    observer = subprocess.Popen(
        [str(BIN / 'observer_node'), '--ros-args', '--params-file', str(PARAMS), '-p',
         'use_sim_time:=true', '-r', f'__ns:={ns}'], stdout=subprocess.PIPE,
        stderr=subprocess.PIPE, text=True, start_new_session=True)
    player = None
    try:
        deadline = time.monotonic() + START_TIMEOUT
        while sub.get_publisher_count() == 0:
            assert observer.poll() is None, observer.communicate()[1]
            assert time.monotonic() < deadline, 'observer_node did not come up'
            executor.spin_once(timeout_sec=0.05)
        player = subprocess.Popen(
            [str(BIN / 'play_bag'), str(SAMPLE), '--clock', '--rate', '1', '--topics', *PLAYED,
             '--wait-for', *PLAYED, '--delay', '1', '--ros-args', *remaps],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
        deadline = time.monotonic() + PLAY_TIMEOUT
        while player.poll() is None:
            assert time.monotonic() < deadline, 'play_bag did not finish'
            executor.spin_once(timeout_sec=0.05)
        out, err = player.communicate(timeout=10)
        assert player.returncode == 0, err
        # the last estimates are in flight: wait until every offline stamp arrived, or none
        # has come for QUIET s (the rest were dropped live), bounded
        deadline = time.monotonic() + 10.0
        count, since = len(live), time.monotonic()
        while len(live) < len(offline) and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)
            if len(live) != count:
                count, since = len(live), time.monotonic()
            elif time.monotonic() - since > QUIET:
                break
    finally:
        if player is not None and player.poll() is None:
            stop(player)
        err = stop(observer)
        node.destroy_node()
        rclpy.try_shutdown(context=context)
    assert 'Traceback' not in err
    assert 'messages in' in out
    # On the wall clock of a shared machine, how many joint states the observer's depth-10
    # queue drops and how late it reads /clock for a command are the machine's: the test
    # asserts what those cannot change. Every estimate is of a sample of the bag (exact), and
    # most of them equal replay_bag's: the median sample, away from a drop (whose difference
    # decays at rate K, 20/s, over SETTLE), within the effort-timing difference. A stall or a
    # burst of drops moves a minority of the samples (their share is printed, not judged);
    # the node's equality to the offline pipeline on the same messages is test_nodes'.
    assert set(live) <= set(offline)
    dropped = sorted(set(offline) - set(live))
    settle = 500_000_000  # ns: 10 time constants of the slower joint
    compared = [t for t in sorted(offline) if t in live and not any(
        0 <= t - d < settle for d in dropped)]
    assert compared, f'{len(dropped)} of {len(offline)} dropped, none left to compare'
    diff = np.array([np.abs(live[t] - offline[t]) for t in compared])
    early = early_effort_estimates()
    scale = np.array([np.abs(early[t] - offline[t]) for t in compared])
    exact = np.mean(np.max(diff, axis=1) < 1e-9)
    sys.stderr.write(f'play_bag vs replay_bag: {len(compared)} samples compared, '
                     f'{len(dropped)} dropped live, max |diff| {np.max(diff):.3g} rad/s '
                     f'(RMS {np.sqrt(np.mean(diff ** 2)):.3g}), {exact:.1%} identical; every '
                     f'command one message early: max {np.max(scale):.3g} rad/s\n')
    assert np.median(np.max(diff, axis=1)) <= TOLERANCE_MEDIAN, np.median(diff, axis=0)


def test_play_bag_refuses_an_incomplete_bag(tmp_path):
    bag = tmp_path / 'bag'
    bag.mkdir()
    (bag / 'bag_0.db3').write_bytes(b'')
    res = subprocess.run([str(BIN / 'play_bag'), str(bag)], capture_output=True, text=True,
                         timeout=60)
    assert res.returncode == 2
    assert len(res.stderr.strip().splitlines()) == 1
    assert 'reindex_bag' in res.stderr
