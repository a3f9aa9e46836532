"""
Crash-safe rosbag2 recording (sqlite3 and mcap), without rosbag2 or rclpy.

:class:`RecordingBag` writes a bag in place under its own path and commits what it has every
``commit_period`` seconds, so a recorder killed by SIGKILL (or a power cut) loses at most that
last period (the storage files: :mod:`.sqlite_storage`, :mod:`.mcap_storage`).
``metadata.yaml`` is written on close only: a bag folder without it is an incomplete bag, which
:func:`manip_observer.bag.reindex.reindex` recovers.
"""

from collections import Counter
from pathlib import Path
import shutil
import sqlite3
import time
from typing import Callable, Dict, List, Optional, Union

import yaml

from .bagfile import BagError, STORAGES
from .mcap_storage import McapFile
from .metadata import definition, EXT, FileStats, metadata_dict, Topic, write_metadata
from .sqlite_storage import Sqlite3File


#: seconds between commits by default: a SIGKILL loses at most this much
DEFAULT_COMMIT_PERIOD = 0.5


class RecordingBag:
    """
    A bag recorded in place, committed every ``commit_period`` seconds, optionally split.

    ``counts`` holds the messages written per topic name.
    """

    def __init__(self, path: Union[str, Path], storage: str = 'sqlite3', *,
                 commit_period: float = DEFAULT_COMMIT_PERIOD,
                 split_seconds: Optional[float] = None, split_size_mb: Optional[float] = None,
                 custom_data: Optional[Dict[str, str]] = None,
                 clock: Callable[[], float] = time.monotonic):
        """
        Name the bag; :meth:`open` creates it.

        :param path: the bag folder; must not exist
        :param storage: ``'sqlite3'`` or ``'mcap'``
        :param commit_period: s between commits (a SIGKILL loses at most this)
        :param split_seconds: start a new storage file when a file spans this many seconds of
            log time (default: one file)
        :param split_size_mb: start a new storage file at a commit once a file holds this many
            MB (10^6 bytes; checked at each commit, so a file exceeds it by up to one period)
        :param custom_data: the metadata's ``custom_data`` (strings)
        :param clock: the clock of the commit period (s)
        :raises BagError: on an existing path, an unknown storage or a bad option
        """
        self.path = Path(path)
        if storage not in STORAGES:
            raise BagError(f'{self.path}: unknown storage {storage!r} '
                           f'(known: {", ".join(STORAGES)})')
        if self.path.exists() or self.path.is_symlink():
            raise BagError(f'{self.path}: exists already, not overwriting')
        self.storage = storage
        self.commit_period = float(commit_period)
        self.split_ns = None if split_seconds is None else int(split_seconds * 1e9)
        self.split_bytes = None if split_size_mb is None else int(split_size_mb * 1e6)
        self.custom_data = dict(custom_data or {})
        self.clock = clock
        self.topics: List[Topic] = []
        self.files: List[FileStats] = []
        self.counts: Counter = Counter()
        self._file = None
        self._last_commit = 0.0
        self.closed = False

    def _fail(self, problem: str) -> BagError:
        return BagError(f'{self.path}: {problem}')

    def open(self) -> 'RecordingBag':  # noqa: A003 - the rosbags name
        """
        Create the bag folder and its first storage file.

        :raises BagError: when the folder cannot be created
        """
        try:
            self.path.mkdir(parents=True)
        except FileExistsError:
            raise self._fail('exists already, not overwriting') from None
        except OSError as exc:
            raise self._fail(f'cannot create the bag ({exc.strerror or exc})') from None
        self._open_file()
        return self

    def _open_file(self) -> None:
        name = f'{self.path.name}_{len(self.files)}{EXT[self.storage]}'
        cls = McapFile if self.storage == 'mcap' else Sqlite3File
        try:
            self._file = cls(self.path / name, self.topics)
        except (OSError, sqlite3.Error) as exc:
            raise self._fail(f'cannot create {name} ({exc})') from None
        self.files.append(FileStats(name))
        self._last_commit = self.clock()

    def add_topic(self, name: str, msgtype: str, *, msgdef: Optional[str] = None,
                  rihs01: Optional[str] = None) -> int:
        """
        Add a topic (committed at once) and return its id for :meth:`write`.

        :param name: absolute topic name
        :param msgtype: e.g. ``'sensor_msgs/msg/JointState'``
        :param msgdef: the definition, for a type outside the Jazzy typestore
        :param rihs01: the type hash, for a type outside the Jazzy typestore
        :raises BagError: on a topic added twice or a type without a definition
        """
        if any(t.name == name and t.msgtype == msgtype for t in self.topics):
            raise self._fail(f'topic {name} ({msgtype}) added twice')
        if not msgdef or not rihs01:
            try:
                msgdef, rihs01 = definition(msgtype)
            except KeyError:
                raise self._fail(f'topic {name}: unknown message type {msgtype} and no '
                                 'definition') from None
        topic = Topic(len(self.topics) + 1, name, msgtype, msgdef, rihs01)
        self.topics.append(topic)
        self.counts[name] += 0
        self._file.add_topic(topic)
        self.commit()
        return topic.id

    def write(self, topic_id: int, timestamp_ns: int, data: bytes) -> None:
        """
        Write one serialized message with its log time; commits when the period is over.

        :param topic_id: from :meth:`add_topic`
        :param timestamp_ns: log time (ns)
        :param data: the CDR bytes
        """
        if self.closed:
            raise self._fail('bag is closed')
        stats = self.files[-1]
        if (self.split_ns is not None and stats.start is not None
                and timestamp_ns - stats.start >= self.split_ns):
            self.split()
            stats = self.files[-1]
        self._file.write(topic_id, int(timestamp_ns), bytes(data))
        stats.add(topic_id, int(timestamp_ns))
        self.counts[self.topics[topic_id - 1].name] += 1
        self.tick()

    def tick(self) -> None:
        """Commit if ``commit_period`` has passed since the last commit."""
        if not self.closed and self.clock() - self._last_commit >= self.commit_period:
            self.commit()

    def commit(self) -> None:
        """Make everything written so far durable; split by size if due."""
        self._file.commit()
        self._last_commit = self.clock()
        if (self.split_bytes is not None and self.files[-1].count
                and self._file.size() >= self.split_bytes):
            self.split()

    def split(self) -> None:
        """Close the current storage file and continue in a new one."""
        self._file.close()
        self._open_file()

    def abort(self) -> None:
        """Close and delete the bag (for a recorder that failed before recording)."""
        if self.closed:
            return
        self.closed = True
        try:
            self._file.close()
        except Exception:  # noqa: B902 - the bag is being thrown away
            pass
        shutil.rmtree(self.path, ignore_errors=True)

    def close(self) -> None:
        """Commit, finish the storage file and write ``metadata.yaml``; idempotent."""
        if self.closed:
            return
        self.closed = True
        meta = metadata_dict(self.storage, self.topics, self.files, self.custom_data)
        self._file.close(yaml.safe_dump(meta['rosbag2_bagfile_information'], sort_keys=False))
        write_metadata(self.path, meta)


__all__ = ['DEFAULT_COMMIT_PERIOD', 'RecordingBag']
