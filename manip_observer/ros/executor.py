"""
The nodes' executor: single-threaded, one wait per wake-up, every ready callback run in turn.

rclpy's SingleThreadedExecutor runs each ready callback as a Task (a coroutine, a handler, a
callback-group check) and triggers its own guard condition twice per callback, so that the next
wait returns at once and the wait set is built again: two waits and two wait-set builds per
message. The live loop's nodes take 400-900 messages a second each, and that machinery was
their largest single cost (docs/performance.md). :class:`LeanExecutor` builds one wait set per
wake-up, waits once, and runs every ready entity's callback directly (timers, subscriptions,
guard conditions, clients, services, then waitables such as QoS event handlers), one message
per ready subscription per wake-up, as rclpy takes them.

What it does not do: run callbacks in parallel or in callback groups of their own (it is one
thread: every callback runs to its end before the next), or await coroutines (a callback
whose coroutine suspends raises RuntimeError). The package's nodes use plain callbacks only.
Tasks (``create_task``, a Future's done callbacks) run at the start of each wake-up.

With ``drain=True`` a ready subscription gives every message queued on it (up to
:data:`MAX_TAKE`) at each wake-up: the recorder's mode, which then waits only every few tens of
milliseconds and takes its 1000 messages a second in batches.

A stop signal: rclpy's signal thread first triggers the executors' signal guard condition and
only then shuts the context down. A wake-up by that guard can therefore find the context still
valid, and the next wait would start after the check and before the shutdown, with nothing left
to end it. Once the signal guard has fired, waits are cut into slices of
:data:`SIGNAL_POLL_SEC`, each followed by the context check, so that ``spin`` ends within a slice
of the shutdown. A context shut down without either (in rcl, by another thread, with no
on-shutdown callback run) is caught the same way: no wait is longer than :data:`IDLE_POLL_SEC`
before the context is checked again, so ``spin`` cannot wait on after the shutdown.
"""

import inspect
from typing import Callable, Optional

from rclpy.exceptions import InvalidHandle
from rclpy.executors import (ConditionReachedException, Executor, ExternalShutdownException,
                             ShutdownException, TimeoutException)
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.subscription import Subscription
from rclpy.timer import Timer
from rclpy.utilities import timeout_sec_to_nsec


#: the most messages one ready subscription gives at a wake-up in ``drain`` mode
MAX_TAKE = 1000

#: after a stop signal, the longest wait before the context is checked again (s)
SIGNAL_POLL_SEC = 0.01

#: the longest wait before the context is checked again, signal or not (s)
IDLE_POLL_SEC = 0.1


class LeanExecutor(Executor):
    """Run a process's nodes in the calling thread with one wait set per wake-up."""

    def __init__(self, *, context=None, drain: bool = False):
        """
        Create the executor.

        :param context: the context (default: rclpy's default context)
        :param drain: take every queued message of a ready subscription, not only one
        """
        super().__init__(context=context)
        self.drain = drain
        self._signalled = False

    def __del__(self):
        """Destroy the signal guard, if ``__init__`` got as far as making it."""
        # a stop signal during rclpy's Executor.__init__ (a process stopped as it starts)
        # leaves an object without one, and rclpy's __del__ would print a traceback for it
        if getattr(self, '_sigint_gc', None) is not None:
            super().__del__()

    def spin_once(self, timeout_sec: Optional[float] = None) -> None:
        """Wait up to ``timeout_sec`` (None: forever) and run what is ready."""
        self._spin_once_impl(timeout_sec)

    def spin_once_until_future_complete(self, future, timeout_sec=None) -> None:
        """Wait and run what is ready, returning early once ``future`` is done."""
        future.add_done_callback(lambda _: self.wake())
        self._spin_once_impl(timeout_sec, future.done)

    def _spin_once_impl(self, timeout_sec=None,
                        condition: Callable[[], bool] = lambda: False) -> None:
        try:
            self._wait_and_run(timeout_sec, condition)
        except (ShutdownException, TimeoutException, ConditionReachedException):
            pass

    def _run_tasks(self) -> bool:
        with self._tasks_lock:
            tasks = list(self._tasks)
        ran = False
        for task, _, _ in tasks:
            if not task.executing() and not task.done():
                task()
                ran = True
                if task.exception() is not None:
                    raise task.exception()
        if tasks:
            with self._tasks_lock:
                self._tasks = [t for t in self._tasks if not (t[0].done() or t[0].cancelled())]
        return ran

    def add_node(self, node) -> bool:
        """Add ``node``: its entities are waited on from the next wake-up."""
        self._table = None
        return super().add_node(node)

    def remove_node(self, node) -> None:
        """Remove ``node``: its entities are no longer waited on."""
        self._table = None
        super().remove_node(node)

    def shutdown(self, timeout_sec=None) -> bool:
        """Stop, and let go of the entities' handles (as rclpy's executor keeps none)."""
        self._table = None
        return super().shutdown(timeout_sec)

    def wake(self) -> None:
        """Wake the executor; the nodes' entities are read again (one was created or destroyed)."""
        self._table = None
        super().wake()

    def _entities(self) -> '_Table':
        # rclpy wakes the executor whenever a node creates or destroys an entity: the table of
        # what to wait on is built again only then
        table = getattr(self, '_table', None)
        if table is None:
            table = self._table = _Table(self.get_nodes(), [self._guard, self._sigint_gc],
                                         self._context)
        return table

    def _wait_and_run(self, timeout_sec, condition: Callable[[], bool]) -> None:
        if self._is_shutdown:
            raise ShutdownException()
        if not self._context.ok():
            raise ExternalShutdownException()
        if self._run_tasks() or condition():
            return
        timeout = getattr(timeout_sec, 'timeout', timeout_sec)  # a TimeoutObject's seconds
        timeout_nsec = timeout_sec_to_nsec(timeout)
        table = self._entities()
        wait_set = table.wait_set()
        poll = _SIGNAL_POLL_NSEC if self._signalled else _IDLE_POLL_NSEC
        sliced = not 0 <= timeout_nsec <= poll
        wait_set.wait(poll if sliced else timeout_nsec)
        if self._is_shutdown:
            raise ShutdownException()
        if not self._context.ok():
            raise ExternalShutdownException()
        ready = {kind: wait_set.get_ready_entities(kind) for kind in _KINDS}
        if table.sigint in ready['guard_condition']:
            self._signalled = True
        ready_waitables = [w for w in table.waitables if w.is_ready(wait_set)]
        del wait_set
        ran = False
        by_pointer = table.by_pointer
        for tmr in _in_order(ready['timer'], by_pointer):
            ran |= self._run_timer(tmr)
        for sub in _in_order(ready['subscription'], by_pointer):
            ran |= self._run_subscription(sub)
        for gc in _in_order(ready['guard_condition'], by_pointer):
            if gc.callback is not None:
                self._call(gc.callback)
                ran = True
        for client in _in_order(ready['client'], by_pointer):
            ran |= self._run_client(client)
        for srv in _in_order(ready['service'], by_pointer):
            ran |= self._run_service(srv)
        for w in ready_waitables:
            self._call(w.execute, w.take_data())
            ran = True
        if not ran and timeout_nsec >= 0 and not sliced and not any(
                p in table.own for p in ready['guard_condition']):
            raise TimeoutException()

    # -- one entity each; an entity destroyed by an earlier callback is skipped -----------------
    def _run_timer(self, tmr: Timer) -> bool:
        try:
            with tmr.handle:
                # rclpy's check too: a cancelled timer can be reported ready
                if not tmr.handle.is_timer_ready():
                    return False
                tmr.handle.call_timer()
        except InvalidHandle:
            return False
        self._call(tmr.callback)
        return True

    def _run_subscription(self, sub: Subscription) -> bool:
        with_info = sub._callback_type is not Subscription.CallbackType.MessageOnly
        for count in range(MAX_TAKE if self.drain else 1):
            try:
                with sub.handle:
                    taken = sub.handle.take_message(sub.msg_type, sub.raw)
            except InvalidHandle:
                return count > 0
            if taken is None:
                return count > 0
            if with_info:
                self._call(sub.callback, *taken)
            else:
                self._call(sub.callback, taken[0])
        return True

    def _run_client(self, client) -> bool:
        try:
            with client.handle:
                header, response = client.handle.take_response(client.srv_type.Response)
        except InvalidHandle:
            return False
        if header is None:
            return False
        try:
            future = client.get_pending_request(header.request_id.sequence_number)
        except KeyError:
            return True   # the request was cancelled
        future._set_executor(self)
        future.set_result(response)
        return True

    def _run_service(self, srv) -> bool:
        try:
            with srv.handle:
                request, header = srv.handle.service_take_request(srv.srv_type.Request)
        except InvalidHandle:
            return False
        if header is None:
            return False
        response = self._call(srv.callback, request, srv.srv_type.Response())
        srv.send_response(response, header)
        return True

    def _call(self, callback: Callable, *args):
        result = callback(*args)
        if inspect.iscoroutine(result):
            # a waitable's execute() is a coroutine that does not suspend: run it to its end
            try:
                result.send(None)
            except StopIteration as done:
                return done.value
            result.close()
            raise RuntimeError(f'{callback!r}: a coroutine that suspends; LeanExecutor does '
                               'not await')
        return result


_KINDS = ('subscription', 'guard_condition', 'timer', 'client', 'service')
_SIGNAL_POLL_NSEC = timeout_sec_to_nsec(SIGNAL_POLL_SEC)
_IDLE_POLL_NSEC = timeout_sec_to_nsec(IDLE_POLL_SEC)


class _Table:
    """What a wait waits on: the nodes' entities, their handles, and each one by pointer."""

    def __init__(self, nodes, own_guards, context):
        self.context = context
        self.handles = {kind: [] for kind in _KINDS}
        self.by_pointer = {}
        entities = {
            'subscription': [s for n in nodes for s in n.subscriptions],
            'timer': [t for n in nodes for t in n.timers],
            'client': [c for n in nodes for c in n.clients],
            'service': [s for n in nodes for s in n.services],
            'guard_condition': [g for n in nodes for g in n.guards] + own_guards,
        }
        for kind, found in entities.items():
            for entity in found:
                try:
                    handle = entity.handle
                    pointer = handle.pointer
                except InvalidHandle:
                    continue   # destroyed since the lists were read
                self.handles[kind].append(handle)
                self.by_pointer[pointer] = entity
        self.own = set()
        self.sigint = None   # the signal guard's pointer: the last of ``own_guards``
        for gc in own_guards:
            try:
                self.own.add(gc.handle.pointer)
                self.sigint = gc.handle.pointer
            except InvalidHandle:
                self.sigint = None
        self.waitables = [w for n in nodes for w in n.waitables]
        counts = [len(self.handles[k]) for k in ('subscription', 'guard_condition', 'timer',
                                                 'client', 'service')] + [0]
        for w in self.waitables:
            e = w.get_num_entities()
            for i, extra in enumerate((e.num_subscriptions, e.num_guard_conditions, e.num_timers,
                                       e.num_clients, e.num_services, e.num_events)):
                counts[i] += extra
        self.counts = tuple(counts)

    def wait_set(self):
        """Return a wait set holding every entity (built anew: rcl's wait set is one-shot)."""
        wait_set = _rclpy.WaitSet(*self.counts, self.context.handle)
        wait_set.clear_entities()
        handles = self.handles
        for handle in handles['subscription']:
            wait_set.add_subscription(handle)
        for handle in handles['timer']:
            wait_set.add_timer(handle)
        for handle in handles['client']:
            wait_set.add_client(handle)
        for handle in handles['service']:
            wait_set.add_service(handle)
        for handle in handles['guard_condition']:
            wait_set.add_guard_condition(handle)
        for w in self.waitables:
            w.add_to_wait_set(wait_set)
        return wait_set


def _in_order(pointers, by_pointer):
    """Yield the entities of ``pointers`` (ready ones, in the wait set's order)."""
    for pointer in pointers:
        entity = by_pointer.get(pointer)
        if entity is not None:
            yield entity


__all__ = ['LeanExecutor', 'MAX_TAKE', 'SIGNAL_POLL_SEC']
