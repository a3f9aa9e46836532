"""The nodes' LeanExecutor: what rclpy's executor does for them, in one wait per wake-up."""

import gc
import sys
import threading
import time

from manip_observer.bag.cdr import encode_joint_state
from manip_observer.ros import executor as lean_executor
from manip_observer.ros.executor import LeanExecutor
from manip_observer.ros.messages import joint_state, ns_to_stamp, raw_subscription
import pytest
import rclpy
from rclpy.context import Context
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_srvs.srv import Trigger


@pytest.fixture
def lean():
    """Yield (context, executor, node) on a fresh context; everything destroyed afterwards."""
    context = Context()
    rclpy.init(context=context)
    executor = LeanExecutor(context=context)
    node = Node('lean_test', context=context)
    executor.add_node(node)
    try:
        yield context, executor, node
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=context)


def spin_until(executor, condition, timeout: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout
    while not condition() and time.monotonic() < deadline:
        executor.spin_once(timeout_sec=0.05)
    return condition()


def test_messages_raw_and_typed_with_info_timers_and_order(lean):
    _, executor, node = lean
    names = ('shoulder', 'elbow')
    raw_got, typed_got, infos, ticks = [], [], [], []

    def on_raw(raw, info):
        raw_got.append(raw)
        infos.append(info)

    node.create_subscription(JointState, 'js', on_raw, 10, raw=True)
    node.create_subscription(JointState, 'js', typed_got.append, 10)
    pub = node.create_publisher(JointState, 'js', 10)
    node.create_timer(0.01, lambda: ticks.append(time.monotonic()))
    assert spin_until(executor, lambda: pub.get_subscription_count() == 2)
    pub.publish(joint_state(names, ns_to_stamp(5), [0.1, 0.2], [0.3, 0.4]))
    pub.publish(encode_joint_state(6, names, [0.5, 0.6]))   # pre-serialized
    assert spin_until(executor, lambda: len(raw_got) == 2 and len(typed_got) == 2)
    # the same bytes on the wire from the message and from the package's encoder
    assert raw_got[0] == encode_joint_state(5, names, [0.1, 0.2], [0.3, 0.4])
    assert raw_got[1] == encode_joint_state(6, names, [0.5, 0.6])
    assert [m.header.stamp.nanosec for m in typed_got] == [5, 6]
    assert list(typed_got[1].position) == [0.5, 0.6]
    assert [i['publication_sequence_number'] for i in infos] == [1, 2]
    assert spin_until(executor, lambda: len(ticks) >= 5)


def test_raw_subscription_reads_and_counts_the_unreadable(lean):
    _, executor, node = lean
    got, bad = [], []
    raw_subscription(node, JointState, 'js', got.append, 10, bad.append)
    pub = node.create_publisher(JointState, 'js', 10)
    assert spin_until(executor, lambda: pub.get_subscription_count() == 1)
    pub.publish(encode_joint_state(7_000_000_123, ('a', 'b'), [1.0, 2.0], [3.0, 4.0], [5.0, 6.0]))
    pub.publish(b'\x00\x01\x00\x00\x07')    # bytes no reader takes
    assert spin_until(executor, lambda: got and bad)
    msg = got[0]
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (7, 123)
    assert msg.name == ['a', 'b']
    assert msg.position.tolist() == [1.0, 2.0] and msg.effort.tolist() == [5.0, 6.0]
    assert bad == ['js']


def test_services_clients_and_futures(lean):
    _, executor, node = lean
    calls = []

    def on_call(request, response):
        calls.append(request)
        response.success, response.message = True, 'done'
        return response

    node.create_service(Trigger, 'go', on_call)
    client = node.create_client(Trigger, 'go')
    assert spin_until(executor, client.service_is_ready)
    future = client.call_async(Trigger.Request())
    executor.spin_until_future_complete(future, timeout_sec=5.0)
    assert future.done() and future.result().message == 'done'
    assert len(calls) == 1


def test_entities_destroyed_by_a_callback_are_skipped(lean):
    _, executor, node = lean
    fired = []
    runs = []   # (timer, what _run_timer returned): the path under test, observed
    run_timer = executor._run_timer

    def observed(tmr):
        ran = run_timer(tmr)
        runs.append((tmr, ran))
        return ran

    executor._run_timer = observed

    def first():
        fired.append('first')
        node.destroy_timer(later)      # ready in the same wake-up: skipped, no error
        node.destroy_timer(timer)

    # made in this order, the wait set reports them in it: the first runs, then the later one
    # is taken from that same wake-up's ready list after its destruction
    timer = node.create_timer(0.001, first)
    later = node.create_timer(0.001, lambda: fired.append('later'))
    time.sleep(0.01)   # both timers due before the first wait
    assert spin_until(executor, lambda: 'first' in fired)
    executor.spin_once(timeout_sec=0.02)
    assert fired == ['first']
    assert (later, False) in runs, runs   # reported ready, destroyed, and skipped


def test_a_timeout_returns_and_a_shutdown_ends_spin(lean):
    context, executor, node = lean
    start = time.monotonic()
    executor.spin_once(timeout_sec=0.05)   # nothing to do
    assert time.monotonic() - start < 2.0
    node.create_timer(0.02, lambda: context.shutdown())
    executor.spin()   # returns: the timer shuts the context down after 20 ms
    assert not context.ok()
    with pytest.raises(ExternalShutdownException):
        executor.spin_once(timeout_sec=0.05)


def test_a_stop_signal_ends_spin_though_the_shutdown_lands_after_the_wake_up(lean, monkeypatch):
    # rclpy's signal thread triggers the signal guard and then shuts the context down, without
    # the context's on-shutdown callbacks (the executor's wake): the wake-up it causes can find
    # the context valid and the next wait can begin before the shutdown
    context, executor, _ = lean
    executor._sigint_gc.trigger()
    executor.spin_once(timeout_sec=1.0)
    assert context.ok()
    built = threading.Event()
    wait_set = lean_executor._Table.wait_set

    def wait_set_built(table):
        made = wait_set(table)
        built.set()   # the context check is behind: the wait comes next
        return made

    monkeypatch.setattr(lean_executor._Table, 'wait_set', wait_set_built)
    ended = threading.Event()

    def spin():
        try:
            executor.spin()
        except ExternalShutdownException:
            pass
        ended.set()

    thread = threading.Thread(target=spin, daemon=True)
    thread.start()
    try:
        assert built.wait(5.0)
        context.handle.shutdown()
        assert ended.wait(2.0), 'spin went on waiting after the context was shut down'
    finally:
        executor.wake()
        thread.join(5.0)


def _spin_in_a_thread(executor, monkeypatch):
    """Spin ``executor`` in a thread; return (built, ended): set once it waits, once it ended."""
    built, ended = threading.Event(), threading.Event()
    wait_set = lean_executor._Table.wait_set

    def wait_set_built(table):
        made = wait_set(table)
        built.set()   # the context check is behind: the wait comes next
        return made

    monkeypatch.setattr(lean_executor._Table, 'wait_set', wait_set_built)

    def spin():
        try:
            executor.spin()
        except ExternalShutdownException:
            pass
        ended.set()

    thread = threading.Thread(target=spin, daemon=True)
    thread.start()
    return thread, built, ended


@pytest.mark.parametrize('how', ['rclpy.shutdown', 'rcl'])
def test_a_shutdown_from_another_thread_ends_spin_waiting_on_nothing(lean, monkeypatch, how):
    # rclpy.shutdown wakes the executor (the context's on-shutdown callback); the context shut
    # down in rcl, as rclpy's signal thread does it, calls no callback, and this executor's
    # signal guard has not fired (one made between the signal thread's trigger and its
    # shutdown): only a bounded wait that checks the context again ends it
    context, executor, _ = lean
    thread, built, ended = _spin_in_a_thread(executor, monkeypatch)
    try:
        assert built.wait(5.0)
        time.sleep(0.05)   # into the wait: nothing is ready, nothing will be
        if how == 'rcl':
            context.handle.shutdown()
        else:
            rclpy.shutdown(context=context)
        # 2 s: the slice is 0.1 s (lean_executor.IDLE_POLL_SEC)
        assert ended.wait(2.0), 'spin went on waiting after the context was shut down'
    finally:
        executor.wake()
        thread.join(5.0)


SPIN_UNTIL_SIGNAL = """
import signal, sys, time
got = []
signal.signal(signal.SIGINT, lambda *_: got.append(time.monotonic()))  # rclpy chains to it
import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from manip_observer.ros.executor import LeanExecutor
rclpy.init()
node = Node('idle', parameter_overrides=[])
executor = LeanExecutor()
executor.add_node(node)
print('spinning', flush=True)
try:
    executor.spin()
except ExternalShutdownException:
    pass
print(f'ended {time.monotonic() - got[0]:.3f} s after the signal', flush=True)
"""


def test_a_stop_signal_ends_spin_waiting_on_nothing(tmp_path):
    import signal
    import subprocess
    proc = subprocess.Popen([sys.executable, '-c', SPIN_UNTIL_SIGNAL], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    try:
        assert proc.stdout.readline().strip() == 'spinning'
        time.sleep(0.3)   # into spin's wait
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
    line = [x for x in out.splitlines() if x.startswith('ended')]
    assert line, out[-2000:]
    assert float(line[0].split()[1]) < 2.0, line[0]


def test_an_executor_stopped_while_it_is_made_goes_without_a_traceback(monkeypatch):
    # a stop signal inside rclpy's Executor.__init__, before its signal guard is made (the
    # process stopped as it starts): the half-made executor is collected without a word
    import rclpy.executors

    def interrupted(context):
        raise KeyboardInterrupt

    unraisable = []
    monkeypatch.setattr(rclpy.executors, 'SignalHandlerGuardCondition', interrupted)
    monkeypatch.setattr(sys, 'unraisablehook', unraisable.append)
    context = Context()
    rclpy.init(context=context)
    try:
        with pytest.raises(KeyboardInterrupt):
            LeanExecutor(context=context)
        gc.collect()
    finally:
        rclpy.try_shutdown(context=context)
    assert unraisable == []


def test_a_suspending_coroutine_callback_is_refused(lean):
    _, executor, node = lean

    class Suspend:
        def __await__(self):
            yield   # gives control back to an event loop the executor does not have

    async def suspends():
        await Suspend()

    node.create_timer(0.001, suspends)
    with pytest.raises(RuntimeError, match='does not await'):
        spin_until(executor, lambda: False, timeout=2.0)


def test_a_node_added_or_removed_while_spinning_is_waited_on_or_not(lean):
    context, executor, node = lean
    pub = node.create_publisher(JointState, 'js', 10)
    got = []
    executor.spin_once(timeout_sec=0.01)   # the executor has read its entities
    other = Node('lean_other', context=context)
    try:
        other.create_subscription(JointState, 'js', got.append, 10)   # before it is added
        executor.add_node(other)
        assert spin_until(executor, lambda: pub.get_subscription_count() == 1)
        pub.publish(encode_joint_state(1, ('a',), [1.0]))
        assert spin_until(executor, lambda: len(got) == 1)
        executor.remove_node(other)
        pub.publish(encode_joint_state(2, ('a',), [2.0]))
        executor.spin_once(timeout_sec=0.1)
        assert len(got) == 1   # not this executor's node any more
    finally:
        other.destroy_node()
