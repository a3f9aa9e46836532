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
"""

import inspect
from typing import Callable, List, Optional

from rclpy.exceptions import InvalidHandle
from rclpy.executors import (ConditionReachedException, Executor, ExternalShutdownException,
                             ShutdownException, TimeoutException)
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.subscription import Subscription
from rclpy.timer import Timer
from rclpy.utilities import timeout_sec_to_nsec


class LeanExecutor(Executor):
    """Run a process's nodes in the calling thread with one wait set per wake-up."""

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

    def _wait_and_run(self, timeout_sec, condition: Callable[[], bool]) -> None:
        if self._is_shutdown:
            raise ShutdownException()
        if not self._context.ok():
            raise ExternalShutdownException()
        if self._run_tasks() or condition():
            return
        timeout = getattr(timeout_sec, 'timeout', timeout_sec)  # a TimeoutObject's seconds
        timeout_nsec = timeout_sec_to_nsec(timeout)
        nodes = self.get_nodes()
        subs: List[Subscription] = [s for n in nodes for s in n.subscriptions]
        timers: List[Timer] = [t for n in nodes for t in n.timers]
        clients = [c for n in nodes for c in n.clients]
        services = [s for n in nodes for s in n.services]
        guards = [g for n in nodes for g in n.guards]
        waitables = [w for n in nodes for w in n.waitables]
        own = [self._guard, self._sigint_gc]
        events = 0
        counts = [0, 0, 0, 0, 0]
        for w in waitables:
            entities = w.get_num_entities()
            counts[0] += entities.num_subscriptions
            counts[1] += entities.num_guard_conditions
            counts[2] += entities.num_timers
            counts[3] += entities.num_clients
            counts[4] += entities.num_services
            events += entities.num_events
        wait_set = _rclpy.WaitSet(len(subs) + counts[0], len(guards) + len(own) + counts[1],
                                  len(timers) + counts[2], len(clients) + counts[3],
                                  len(services) + counts[4], events, self._context.handle)
        wait_set.clear_entities()
        added = []
        for kind, entities in (('subscription', subs), ('timer', timers), ('client', clients),
                               ('service', services), ('guard_condition', guards + own)):
            add = getattr(wait_set, f'add_{kind}')
            for entity in entities:
                try:
                    add(entity.handle)
                    added.append(entity)
                except InvalidHandle:
                    pass   # destroyed since the lists were read
        for w in waitables:
            w.add_to_wait_set(wait_set)
        wait_set.wait(timeout_nsec)
        if self._is_shutdown:
            raise ShutdownException()
        if not self._context.ok():
            raise ExternalShutdownException()
        ready = {kind: set(wait_set.get_ready_entities(kind)) for kind in (
            'subscription', 'guard_condition', 'timer', 'client', 'service')}
        ready_waitables = [w for w in waitables if w.is_ready(wait_set)]
        del wait_set
        ran = False
        for tmr in timers:
            ran |= self._run_timer(tmr, ready['timer'])
        for sub in subs:
            ran |= self._run_subscription(sub, ready['subscription'])
        for gc in guards:
            if _pointer(gc) in ready['guard_condition'] and gc.callback is not None:
                self._call(gc.callback)
                ran = True
        for client in clients:
            ran |= self._run_client(client, ready['client'])
        for srv in services:
            ran |= self._run_service(srv, ready['service'])
        for w in ready_waitables:
            self._call(w.execute, w.take_data())
            ran = True
        if not ran and timeout_nsec >= 0 and not any(
                _pointer(g) in ready['guard_condition'] for g in own):
            raise TimeoutException()

    # -- one entity each; an entity destroyed by an earlier callback is skipped -----------------
    def _run_timer(self, tmr: Timer, ready: set) -> bool:
        try:
            with tmr.handle:
                if tmr.handle.pointer not in ready or not tmr.handle.is_timer_ready():
                    return False
                tmr.handle.call_timer()
        except InvalidHandle:
            return False
        self._call(tmr.callback)
        return True

    def _run_subscription(self, sub: Subscription, ready: set) -> bool:
        try:
            with sub.handle:
                if sub.handle.pointer not in ready:
                    return False
                taken = sub.handle.take_message(sub.msg_type, sub.raw)
        except InvalidHandle:
            return False
        if taken is None:
            return False
        if sub._callback_type is Subscription.CallbackType.MessageOnly:
            self._call(sub.callback, taken[0])
        else:
            self._call(sub.callback, *taken)
        return True

    def _run_client(self, client, ready: set) -> bool:
        try:
            with client.handle:
                if client.handle.pointer not in ready:
                    return False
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

    def _run_service(self, srv, ready: set) -> bool:
        try:
            with srv.handle:
                if srv.handle.pointer not in ready:
                    return False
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


def _pointer(entity) -> int:
    try:
        return entity.handle.pointer
    except InvalidHandle:
        return -1


__all__ = ['LeanExecutor']
