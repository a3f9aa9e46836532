"""
Where a batch's tasks run: in this process, a process pool on this machine, or a Dask cluster.

:func:`map_tasks` is the one map of every batch stage (closed-loop runs, identification fits,
bag replays, a fleet of bags): ``jobs`` 1 runs the tasks here, ``jobs`` N in a fork pool of N
processes on this machine, and a ``cluster`` (:class:`Cluster`: a ``dask.distributed`` scheduler
at an address, or a LocalCluster of ``jobs`` single-threaded worker processes) on its workers.
The results come back in the order of the items however they ran; ``on_result`` hears of each
task as it finishes (a progress bar, the :class:`TaskStore` that lets a killed study resume).

A task's result depends on its item alone (its seed is in it), never on the process or on the
tasks that ran there before it. The per-process model caches (``runs.cached_arm``) hand one
ArmModel, with its mutable Pinocchio data, to every task of a process: safe while a process
runs one task at a time, as a fork-pool process does and a Dask worker with one thread does. A
worker started with more threads still runs its tasks one at a time (:data:`_ONE_TASK`), and
:class:`Cluster` says so in one line.

Dask (``dask`` and ``distributed``, the package's optional ``cluster`` extra) is imported only
when a cluster is opened. Its workers read every file a task names (URDF, MODEL.yaml, bags, a
study's output folder) at the path the task gives: nothing is shipped with the tasks but their
settings, and :meth:`Cluster.check_paths` refuses, in one line, a path a worker cannot read.
"""

import dataclasses
import functools
import hashlib
import json
import multiprocessing
import os
from pathlib import Path
import secrets
import sys
import threading
from typing import Callable, Dict, Iterable, List, Optional, Sequence, Union

from .. import exits


#: s, how long to wait for a scheduler to answer and for its first worker to join
CONNECT_TIMEOUT = 30.0


#: the address that starts a LocalCluster on this machine instead of connecting to a scheduler
LOCAL = 'local'


#: the file of a study's finished tasks under its output folder (:class:`TaskStore`)
STORE_NAME = 'finished_tasks.jsonl'


#: one task at a time per process: the model caches' Pinocchio data is shared by its tasks
_ONE_TASK = threading.Lock()


def _one_at_a_time(func: Callable, item):
    with _ONE_TASK:
        return func(item)


def _import_distributed():
    try:
        import distributed
    except ImportError:
        raise exits.BadInput('--cluster: needs dask.distributed, which is not installed (pip '
                             "install 'dask[distributed]': the package's cluster "
                             'extra)') from None
    return distributed


class Cluster:
    """
    A Dask client: connected to a scheduler, or to a LocalCluster it started; a context manager.

    ``dask scheduler`` starts a scheduler, ``dask worker ADDRESS --nthreads 1`` a worker on any
    machine that has the package and sees the paths the tasks name (docs/cluster.md).
    """

    def __init__(self, address: str, workers: int = 1, timeout: float = CONNECT_TIMEOUT,
                 prog: str = ''):
        """
        Connect to the scheduler at ``address``, or start a LocalCluster for ``local``.

        :param address: ``tcp://HOST:PORT`` (or ``HOST:PORT``) of a running scheduler, or
            :data:`LOCAL`
        :param workers: the LocalCluster's worker processes (one thread each); unused with an
            address
        :param timeout: s, the wait for the scheduler and for its first worker
        :param prog: the prefix of a warning line on stderr
        :raises exits.BadInput: dask missing, no scheduler at the address, or no worker joined
        """
        distributed = _import_distributed()
        self._distributed = distributed
        self.address = address
        self._local = None
        self.client = None
        try:
            if address == LOCAL:
                if workers < 1:
                    raise exits.BadInput(f'--cluster local: needs --jobs >= 1, got {workers}')
                self._local = distributed.LocalCluster(
                    n_workers=workers, threads_per_worker=1, processes=True,
                    dashboard_address=None)
                self.client = distributed.Client(self._local)
            else:
                self.client = distributed.Client(address, timeout=f'{timeout}s')
                self.client.wait_for_workers(1, timeout=timeout)
        except (OSError, TimeoutError, ValueError) as exc:
            what = f'no worker joined its scheduler within {timeout:g} s' \
                if self.client is not None else 'cannot reach a scheduler there'
            self.close()
            raise exits.BadInput(f'--cluster {address}: {what} ({exits.first_line(exc)})') \
                from None
        except BaseException:
            self.close()
            raise
        busy = {w: n for w, n in self.client.nthreads().items() if n > 1}
        if busy:
            worker, n = next(iter(busy.items()))
            sys.stderr.write(f'{prog}{": " if prog else ""}--cluster {address}: warning: worker '
                             f'{worker} has {n} threads; '
                             'its tasks run one at a time (start workers with --nthreads 1)\n')

    def __enter__(self) -> 'Cluster':
        """Return the cluster."""
        return self

    def __exit__(self, *exc) -> None:
        """Close the client and a LocalCluster it started."""
        self.close()

    def close(self) -> None:
        """Close the client and a LocalCluster it started."""
        if self.client is not None:
            self.client.close()
            self.client = None
        if self._local is not None:
            self._local.close()
            self._local = None

    def run(self, func: Callable, items: Sequence,
            on_result: Optional[Callable[[int, object], None]] = None) -> list:
        """
        Run ``func`` on every item on the workers; return the results in the items' order.

        The scheduler runs again the tasks of a worker that is lost (results are a task's own,
        so a second run gives the same); a task's exception is raised here, the others cancelled.

        :param func: a module-level function (sent by reference; the workers import it)
        :param items: its arguments, one task each
        :param on_result: called with (index, result) as each task finishes
        """
        if not items:
            return []
        futures = self.client.map(functools.partial(_one_at_a_time, func), list(items),
                                  pure=False)
        where = {f.key: i for i, f in enumerate(futures)}
        out: List[object] = [None] * len(futures)
        try:
            for future, result in self._distributed.as_completed(futures, with_results=True):
                i = where[future.key]
                out[i] = result
                futures[i] = None            # the worker may drop it now
                if on_result is not None:
                    on_result(i, result)
        except BaseException:
            self.client.cancel([f for f in futures if f is not None])
            raise
        return out

    def check_paths(self, read: Iterable[Union[str, Path]] = (),
                    write: Iterable[Union[str, Path]] = ()) -> None:
        """
        Check that every worker reads the files at ``read`` and writes into the folders ``write``.

        A path passes when the worker sees there what this process sees (a file's size, a
        folder's entries and their sizes); a folder to write into, when a file written into it
        here is read back there. Workers that join later are not checked.

        :raises exits.BadInput: one line naming the worker and the path
        """
        read = [str(p) for p in dict.fromkeys(str(p) for p in read if str(p))]
        probes = {}
        try:
            for folder in dict.fromkeys(str(p) for p in write):
                token = secrets.token_hex(8)
                probe = Path(folder) / f'.cluster_probe_{token}'
                probe.write_text(token)
                probes[str(probe)] = token
            mine = {p: fingerprint(p) for p in read}
            seen = self.client.run(path_problems, mine, probes)
        finally:
            for probe in probes:
                Path(probe).unlink(missing_ok=True)
        for worker, problems in sorted(seen.items()):
            if problems:
                path, why = problems[0]
                raise exits.BadInput(f'--cluster {self.address}: worker {worker} cannot read '
                                     f'{path} ({why}); the workers read every file at the path '
                                     'given: put it where each worker sees it at that path '
                                     '(docs/cluster.md)')


def fingerprint(path: str) -> Optional[list]:
    """Return what identifies a file or folder cheaply: sizes and names; None if unreadable."""
    p = Path(path)
    try:
        if p.is_dir():
            return sorted([e.name, e.stat().st_size if e.is_file() else -1]
                          for e in p.iterdir() if not e.name.startswith('.cluster_probe_'))
        return [p.stat().st_size] if os.access(p, os.R_OK) else None
    except OSError:
        return None


def path_problems(read: Dict[str, Optional[list]], probes: Dict[str, str]) -> list:
    """
    Return the paths this process cannot read as another one does: [(path, why), ...].

    Run on each worker by :meth:`Cluster.check_paths`.

    :param read: path -> its :func:`fingerprint` where the check started
    :param probes: file -> the token written into it there (in a folder the tasks write into)
    """
    out = []
    for path, expected in read.items():
        got = fingerprint(path)
        if got is None:
            out.append((path, 'no such file, or not readable there'))
        elif expected is not None and got != expected:
            out.append((path, 'another file there: its size or entries differ'))
    for probe, token in probes.items():
        try:
            ok = Path(probe).read_text() == token and os.access(Path(probe).parent, os.W_OK)
        except OSError:
            ok = False
        if not ok:
            out.append((str(Path(probe).parent), 'not the same folder there, or not writable'))
    return out


class Progress:
    """A progress bar of finished tasks on a terminal, one line per task otherwise."""

    def __init__(self, total: int, quiet: bool = False, prog: str = 'run_experiment',
                 unit: str = 'run'):
        """
        Count ``total`` tasks.

        :param quiet: no output
        :param prog: the lines' prefix
        :param unit: what the bar calls a task
        """
        self.total = total
        self.prog = prog
        self.done = 0
        self.quiet = quiet
        self.bar = None
        if not quiet and sys.stderr.isatty():
            try:
                from tqdm import tqdm
                self.bar = tqdm(total=total, unit=unit, file=sys.stderr)
            except ImportError:
                self.bar = None

    def step(self, label: str) -> None:
        """Count one task done; ``label`` says which."""
        self.done += 1
        if self.bar is not None:
            self.bar.set_postfix_str(label)
            self.bar.update(1)
        elif not self.quiet:
            sys.stderr.write(f'{self.prog}: [{self.done}/{self.total}] {label}\n')

    def skip(self, count: int, label: str) -> None:
        """Count ``count`` tasks done without running them (found from an earlier run)."""
        self.done += count
        if self.bar is not None:
            self.bar.set_postfix_str(label)
            self.bar.update(count)
        elif not self.quiet:
            sys.stderr.write(f'{self.prog}: [{self.done}/{self.total}] {label}\n')

    def close(self) -> None:
        """Close the bar."""
        if self.bar is not None:
            self.bar.close()


def map_tasks(func: Callable, items: Sequence, jobs: int = 1,
              cluster: Union[None, str, Cluster] = None,
              on_result: Optional[Callable[[int, object], None]] = None) -> list:
    """
    Run ``func`` on every item: here, in a fork pool, or on a cluster; results in items' order.

    :param func: a module-level function of one argument
    :param items: one task each
    :param jobs: processes (1: in this process); a LocalCluster's workers with ``cluster``
        ``'local'``
    :param cluster: None (no Dask), an open :class:`Cluster`, or an address for one that is
        opened and closed around this map
    :param on_result: called with (index, result) as each task finishes (with a pool, in the
        items' order)
    """
    items = list(items)
    if isinstance(cluster, str):
        with Cluster(cluster, jobs) as opened:
            return opened.run(func, items, on_result)
    if cluster is not None:
        return cluster.run(func, items, on_result)
    out = []
    if jobs <= 1 or len(items) <= 1:
        results: Iterable = (func(x) for x in items)
        for i, result in enumerate(results):
            out.append(result)
            if on_result is not None:
                on_result(i, result)
        return out
    ctx = multiprocessing.get_context('fork')
    with ctx.Pool(min(jobs, len(items))) as pool:
        for i, result in enumerate(pool.imap(func, items, chunksize=1)):
            out.append(result)
            if on_result is not None:
                on_result(i, result)
    return out


def _canonical(value):
    # a task's settings as plain JSON values, so that equal settings have equal text
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {'__class__': type(value).__name__,
                **{f.name: _canonical(getattr(value, f.name))
                   for f in dataclasses.fields(value)}}
    if isinstance(value, dict):
        return {str(k): _canonical(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_canonical(v) for v in value]
    if isinstance(value, Path):
        return str(value)
    if hasattr(value, 'tolist'):   # numpy arrays and scalars
        return value.tolist()
    return value


def task_id(stage: str, item) -> str:
    """Return the identity of a task: a digest of its stage and every setting of its item."""
    text = json.dumps([stage, _canonical(item)], sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:32]


class TaskStore:
    """
    The results of a study's finished tasks, one JSON line each, written as each task finishes.

    A study given ``resume`` takes the results of tasks already in the file (the same stage and
    the same settings, seed included, :func:`task_id`) instead of running them again; without
    it the file starts empty. A line a kill cut short is ignored (that task runs again). JSON
    gives back the floats it was given, so a resumed study's metrics equal an uninterrupted
    one's. Only the process that runs the study writes the file.
    """

    def __init__(self, folder: Union[str, Path], resume: bool = False):
        """
        Open ``folder``'s :data:`STORE_NAME`, read it with ``resume``, empty it otherwise.

        :raises exits.BadInput: when the file cannot be written
        """
        self.path = Path(folder) / STORE_NAME
        self.resume = bool(resume)
        self.done: Dict[str, object] = {}
        try:
            text = self.path.read_text() if resume and self.path.is_file() else ''
            for line in text.splitlines():
                try:
                    entry = json.loads(line)
                    self.done[entry['id']] = entry['result']
                except (ValueError, KeyError, TypeError):
                    continue   # a line cut short by a kill
            self._file = self.path.open('a' if text else 'w')
            if text and not text.endswith('\n'):
                self._file.write('\n')
        except OSError as exc:
            raise exits.BadInput(f'{self.path}: cannot write ({exc.strerror})') from None

    def __enter__(self) -> 'TaskStore':
        """Return the store."""
        return self

    def __exit__(self, *exc) -> None:
        """Close the file."""
        self.close()

    def close(self) -> None:
        """Close the file."""
        self._file.close()

    def get(self, stage: str, item):
        """Return the stored result of the task (None when it has not finished)."""
        return self.done.get(task_id(stage, item))

    def put(self, stage: str, item, result) -> None:
        """Append a finished task's result (JSON values: lists, dicts, numbers, strings)."""
        key = task_id(stage, item)
        self.done[key] = _canonical(result)   # a copy: the caller may change its own
        self._file.write(json.dumps({'stage': stage, 'id': key, 'result': self.done[key]})
                         + '\n')
        self._file.flush()


def resumable_map(func: Callable, items: Sequence, stage: str, jobs: int = 1,
                  cluster: Union[None, str, Cluster] = None,
                  store: Optional[TaskStore] = None,
                  on_result: Optional[Callable[[int, object], None]] = None,
                  on_stored: Optional[Callable[[int], None]] = None,
                  encode: Callable = lambda item, result: result,
                  decode: Callable = lambda item, stored: stored,
                  identity: Callable = lambda item: item) -> list:
    """
    :func:`map_tasks` over the items ``store`` does not hold yet; every result in items' order.

    :param stage: the stage's name in the store
    :param store: the study's finished tasks (None: run every item, store nothing)
    :param on_result: called with (index into ``items``, result) for each task that ran
    :param on_stored: called once, before any task runs, with the count found in the store
    :param encode: (item, result) -> what the store keeps (JSON values)
    :param decode: (item, stored) -> the result the stage returns
    :param identity: item -> what identifies its task (None: never stored, always run)
    """
    items = list(items)
    out: List[object] = [None] * len(items)
    todo = []
    for i, item in enumerate(items):
        ident = identity(item)
        stored = store.get(stage, ident) if store is not None and ident is not None else None
        if stored is None:
            todo.append(i)
        else:
            out[i] = decode(item, stored)
    if on_stored is not None and len(todo) < len(items):
        on_stored(len(items) - len(todo))

    def finished(k: int, result) -> None:
        i = todo[k]
        out[i] = result
        ident = identity(items[i])
        if store is not None and ident is not None:
            store.put(stage, ident, encode(items[i], result))
        if on_result is not None:
            on_result(i, result)

    map_tasks(func, [items[i] for i in todo], jobs, cluster, finished)
    return out
