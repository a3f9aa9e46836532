"""
Bag input and output on the pure-Python ``rosbags`` library (no rclpy, no rosbag2).

Every failure to read or write a bag comes out as :class:`BagError`, whose message is one line
naming the bag and the problem. :class:`BagReader` reads rosbag2 bags in sqlite3 and mcap
storage (a bag directory, or a bare ``.db3`` / ``.mcap`` file); :class:`BagWriter` writes one
into a temporary sibling directory and renames it into place only when it is closed cleanly,
so no half-written bag ever sits under the name asked for.
"""

from collections import Counter
from functools import lru_cache
import heapq
import os
from pathlib import Path
import shutil
import sqlite3
import tempfile
from typing import Iterator, NamedTuple, Optional, Sequence, Union

from rosbags.interfaces import Connection
from rosbags.rosbag2 import Reader, StoragePlugin, Writer
from rosbags.typesys import get_typestore, Stores
from rosbags.typesys.store import Typestore

from ..core.clock import ns_to_seconds, stamp_seconds
from ..exits import BadInput, first_line


#: the storage formats this module writes (and reads)
STORAGES = ('sqlite3', 'mcap')


#: rosbag2 metadata version written
BAG_VERSION = 9


class BagError(Exception):
    """A bag that cannot be read or written; the message is one line naming the bag."""


@lru_cache(maxsize=1)
def typestore() -> Typestore:
    """Return the ROS 2 Jazzy typestore, built once and then shared."""
    return get_typestore(Stores.ROS2_JAZZY)


def check_type(reader: 'BagReader', topic: str, expected: str) -> bool:
    """
    Return whether ``topic`` is in the bag; refuse it with one line when of another type.

    :raises manip_observer.exits.BadInput: when the topic's type is not ``expected``
    """
    types = {c.msgtype for c in reader.connections if c.topic == topic}
    if not types:
        return False
    if types != {expected}:
        raise BadInput(f'{reader.path}: topic {topic} has type {", ".join(sorted(types))}, '
                       f'expected {expected}')
    return True


def serialize(msg: object, msgtype: str) -> bytes:
    """
    Serialize a message of the Jazzy typestore to CDR.

    :param msg: a message object of :func:`typestore`
    :param msgtype: its type name, e.g. ``'sensor_msgs/msg/JointState'``
    :raises BagError: on an unknown type or a message that does not fit it
    """
    try:
        return bytes(typestore().serialize_cdr(msg, msgtype))
    except KeyError:
        raise BagError(f'{msgtype}: unknown message type') from None
    except Exception as exc:  # noqa: B902 - rosbags' serializer raises many kinds
        raise BagError(f'{msgtype}: cannot serialize message ({first_line(exc)})') from None


def deserialize(rawdata: bytes, msgtype: str) -> object:
    """
    Deserialize CDR data of a Jazzy type.

    :param rawdata: the serialized message
    :param msgtype: its type name
    :raises BagError: on an unknown type or data that does not decode
    """
    try:
        return typestore().deserialize_cdr(rawdata, msgtype)
    except KeyError:
        raise BagError(f'{msgtype}: unknown message type') from None
    except Exception as exc:  # noqa: B902
        raise BagError(f'{msgtype}: cannot decode message ({first_line(exc)})') from None


def ns_to_sec(t_ns: int) -> float:
    """
    Return integer nanoseconds as float seconds (:func:`manip_observer.core.clock.ns_to_seconds`).

    Stamps and log times both go through this one conversion, the live nodes' too, so equal
    times stay equal and a stamp is the same float live and in replay.
    """
    return ns_to_seconds(t_ns)


def stamp_to_sec(stamp: object) -> float:
    """Return a ``builtin_interfaces/msg/Time`` as seconds (float), as :func:`ns_to_sec`."""
    return stamp_seconds(stamp.sec, stamp.nanosec)


def stamp_to_ns(stamp: object) -> int:
    """Return a ``builtin_interfaces/msg/Time`` as integer nanoseconds."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def time_msg(t_ns: int) -> object:
    """Return a ``builtin_interfaces/msg/Time`` for ``t_ns`` nanoseconds (>= 0)."""
    time_type = typestore().types['builtin_interfaces/msg/Time']
    return time_type(sec=int(t_ns // 1_000_000_000), nanosec=int(t_ns % 1_000_000_000))


def joint_state(t_ns: int, names: Sequence[str], position: Sequence[float] = (),
                velocity: Sequence[float] = (), effort: Sequence[float] = (),
                *, frame_id: str = '') -> object:
    """
    Build a ``sensor_msgs/msg/JointState``.

    :param t_ns: header stamp (ns)
    :param names: joint names
    :param position: rad
    :param velocity: rad/s
    :param effort: N m
    :param frame_id: the header's frame
    """
    import numpy as np
    types = typestore().types
    header = types['std_msgs/msg/Header'](stamp=time_msg(t_ns), frame_id=frame_id)
    return types['sensor_msgs/msg/JointState'](
        header=header, name=list(names),
        position=np.asarray(position, dtype=np.float64).ravel(),
        velocity=np.asarray(velocity, dtype=np.float64).ravel(),
        effort=np.asarray(effort, dtype=np.float64).ravel())


def float64_multi_array(values: Sequence[float]) -> object:
    """Build a ``std_msgs/msg/Float64MultiArray`` with an empty layout."""
    import numpy as np
    types = typestore().types
    layout = types['std_msgs/msg/MultiArrayLayout'](dim=[], data_offset=0)
    return types['std_msgs/msg/Float64MultiArray'](
        layout=layout, data=np.asarray(values, dtype=np.float64).ravel())


class BagMessage(NamedTuple):
    """One message of a bag, raw."""

    connection: Connection
    topic: str
    msgtype: str
    timestamp: int      # ns, the bag log time
    rawdata: bytes


class BagReader:
    """
    Read a rosbag2 bag (sqlite3 or mcap storage); a context manager.

    Every failure, on opening or in the middle of the messages, is raised as :class:`BagError`.
    """

    def __init__(self, path: Union[str, Path]):
        """
        Name the bag; nothing is opened until :meth:`open` or ``with``.

        :param path: a bag directory (holding ``metadata.yaml``) or a ``.db3``/``.mcap`` file
        """
        self.path = Path(path)
        self._reader: Optional[Reader] = None

    def _fail(self, problem: str) -> BagError:
        return BagError(f'{self.path}: {problem}')

    def _check_path(self) -> None:
        path = self.path
        if not path.exists():
            raise self._fail('no such bag (the path does not exist)')
        if path.is_dir():
            if (path / 'metadata.yaml').is_file():
                return
            storage = [p.name for p in path.iterdir() if p.suffix in ('.db3', '.mcap')]
            if storage:
                raise self._fail(f'metadata.yaml is missing: an incomplete bag (found '
                                 f'{", ".join(sorted(storage))}; its recorder did not close '
                                 f'it); recover it with `reindex_bag {path}`')
            raise self._fail('directory holds no bag (no metadata.yaml, no .db3/.mcap file)')
        if path.suffix not in ('.db3', '.mcap'):
            raise self._fail('not a rosbag2 bag (expected a bag directory, .db3 or .mcap file)')

    def open(self) -> 'BagReader':  # noqa: A003 - the rosbags name
        """
        Open the bag.

        :raises BagError: on a missing path, a directory without a bag, a missing or corrupt
            ``metadata.yaml``, a truncated or corrupt storage file
        """
        if self._reader is not None:
            return self
        self._check_path()
        try:
            reader = Reader(self.path)
            reader.open()
        except FileNotFoundError as exc:
            raise self._fail(f'missing file ({first_line(exc)})') from None
        except PermissionError as exc:
            raise self._fail(f'permission denied ({first_line(exc)})') from None
        except Exception as exc:  # noqa: B902 - ReaderError, sqlite3, struct...: bad bag
            problem = first_line(exc)
            if 'metadata' in problem.lower() or 'YAML' in problem:
                raise self._fail(f'corrupt metadata.yaml ({problem})') from None
            raise self._fail(f'cannot open bag ({problem})') from None
        self._reader = reader
        return self

    def close(self) -> None:
        """Close the bag (idempotent)."""
        reader, self._reader = self._reader, None
        if reader is not None:
            try:
                reader.close()
            except Exception:  # noqa: B902 - closing a broken bag must not mask the first error
                pass

    def __enter__(self) -> 'BagReader':
        """Open the bag."""
        return self.open()

    def __exit__(self, *exc) -> None:
        """Close the bag."""
        self.close()

    def _open_reader(self) -> Reader:
        if self._reader is None:
            raise self._fail('bag is not open')
        return self._reader

    @property
    def storage(self) -> str:
        """Return the storage format, ``'sqlite3'`` or ``'mcap'``."""
        reader = self._open_reader()
        inner = getattr(reader.storage, 'storages', None) or [reader.storage]
        return 'mcap' if 'mcap' in type(inner[0]).__name__.lower() else 'sqlite3'

    @property
    def connections(self) -> list:
        """Return the bag's connections, rosbags ``Connection`` tuples."""
        return list(self._open_reader().connections)

    @property
    def topics(self) -> dict:
        """Return ``{topic: msgtype}`` (the first type seen when a topic has several)."""
        out: dict = {}
        for conn in self.connections:
            out.setdefault(conn.topic, conn.msgtype)
        return out

    @property
    def message_count(self) -> int:
        """Return the message count of the metadata."""
        return int(self._open_reader().message_count)

    def messages(self, topics: Optional[Sequence[str]] = None) -> Iterator[BagMessage]:
        """
        Yield the messages in log-time order, raw.

        :param topics: only these topics; default all
        :raises BagError: when the storage fails part-way (truncated or corrupt file)
        """
        reader = self._open_reader()
        conns = [c for c in reader.connections if topics is None or c.topic in topics]
        if not conns:
            return
        try:
            for conn, timestamp, rawdata in self._merged(reader, conns):
                yield BagMessage(conn, conn.topic, conn.msgtype, int(timestamp), bytes(rawdata))
        except BagError:
            raise
        except (sqlite3.Error, OSError) as exc:
            raise self._fail(f'corrupt or truncated storage ({first_line(exc)})') from None
        except Exception as exc:  # noqa: B902 - ReaderError, struct.error, EOFError, ...
            raise self._fail(f'corrupt or truncated storage ({first_line(exc)})') from None

    @staticmethod
    def _merged(reader: Reader, conns: list) -> Iterator[tuple]:
        """
        Yield ``(connection, log time, data)`` of every storage file merged by log time.

        rosbags reads a multi-file (split) bag file by file; each file is in log-time order,
        so a heap merge of the files gives the whole bag in order (ties: the earlier file).
        """
        storages = getattr(reader.storage, 'storages', None)
        if not storages or len(storages) < 2 or reader.compression_mode == 'message':
            yield from reader.messages(connections=conns)
            return
        wanted = {(c.topic, c.msgtype): c for c in conns}

        def one_file(index: int, storage) -> Iterator[tuple]:
            mine = {x.id: wanted[(x.topic, x.msgtype)] for x in storage.connections
                    if (x.topic, x.msgtype) in wanted}
            own = [x for x in storage.connections if x.id in mine]
            if not own:
                return
            for seq, (conn, timestamp, data) in enumerate(storage.messages(own, None, None)):
                yield int(timestamp), index, seq, mine[conn.id], data

        merged = heapq.merge(*(one_file(i, s) for i, s in enumerate(storages)))
        for timestamp, _, _, conn, data in merged:
            yield conn, timestamp, data

    def deserialize(self, rawdata: bytes, msgtype: str) -> object:
        """
        Decode a message of this bag.

        :raises BagError: naming this bag, on an unknown type or undecodable data
        """
        try:
            return deserialize(rawdata, msgtype)
        except BagError as exc:
            raise self._fail(str(exc)) from None


def read_bag(path: Union[str, Path]) -> BagReader:
    """Return an opened :class:`BagReader` (use it in ``with``)."""
    return BagReader(path).open()


class BagWriter:
    """
    Write a new rosbag2 bag; a context manager that only publishes a complete bag.

    Messages go into ``.<name>.partial-XXXX/<name>`` beside the target; a clean :meth:`close`
    renames that into place, an exception inside ``with`` (or :meth:`abort`) deletes it.
    ``counts`` holds the messages written per topic.
    """

    def __init__(self, path: Union[str, Path], storage: str = 'sqlite3'):
        """
        Name the new bag; it is created by :meth:`open` or ``with``.

        :param path: the bag directory to create; must not exist
        :param storage: ``'sqlite3'`` or ``'mcap'``
        :raises BagError: on an existing path or an unknown storage
        """
        self.path = Path(path)
        if storage not in STORAGES:
            raise BagError(f'{self.path}: unknown storage {storage!r} '
                           f'(known: {", ".join(STORAGES)})')
        self.storage = storage
        if self.path.exists() or self.path.is_symlink():
            raise BagError(f'{self.path}: exists already, not overwriting')
        self.counts: Counter = Counter()
        self._writer: Optional[Writer] = None
        self._tmpdir: Optional[Path] = None
        self._topics: dict = {}
        self._keys: dict = {}
        self._closed = False
        self._busy = False
        self._close_pending = False

    def _fail(self, problem: str) -> BagError:
        return BagError(f'{self.path}: {problem}')

    # -- life cycle ----------------------------------------------------------------------------
    def open(self) -> 'BagWriter':  # noqa: A003 - the rosbags name
        """
        Create the temporary bag.

        :raises BagError: when the target exists or its folder is not writable
        """
        if self._writer is not None:
            return self
        if self._closed:
            raise self._fail('writer already closed')
        if self.path.exists():
            raise self._fail('exists already, not overwriting')
        parent = self.path.parent
        try:
            parent.mkdir(parents=True, exist_ok=True)
            self._tmpdir = Path(tempfile.mkdtemp(prefix=f'.{self.path.name}.partial-',
                                                 dir=parent))
        except OSError as exc:
            raise self._fail(f'cannot create the bag ({exc.strerror or exc})') from None
        plugin = StoragePlugin.MCAP if self.storage == 'mcap' else StoragePlugin.SQLITE3
        try:
            writer = Writer(self._tmpdir / self.path.name, version=BAG_VERSION,
                            storage_plugin=plugin)
            writer.open()
        except Exception as exc:  # noqa: B902
            self._remove_tmp()
            raise self._fail(f'cannot create the bag ({first_line(exc)})') from None
        self._writer = writer
        return self

    def __enter__(self) -> 'BagWriter':
        """Open the bag."""
        return self.open()

    def __exit__(self, exc_type, exc, tb) -> None:
        """Publish the bag on a clean exit; delete it on an exception."""
        if exc_type is None:
            self.close()
        else:
            self.abort()

    @property
    def closed(self) -> bool:
        """Return whether :meth:`close` or :meth:`abort` has run."""
        return self._closed

    def close(self) -> None:
        """
        Finish the bag and rename it into place; idempotent.

        Safe from a signal handler: when it interrupts a :meth:`write`, the close is done as
        soon as that write returns.

        :raises BagError: when the bag cannot be finished (the partial bag is removed)
        """
        if self._closed:
            return
        if self._busy:
            self._close_pending = True
            return
        self._closed = True
        writer, self._writer = self._writer, None
        if writer is None:
            self._remove_tmp()
            return
        try:
            writer.close()
        except Exception as exc:  # noqa: B902
            self._remove_tmp()
            raise self._fail(f'cannot finish the bag ({first_line(exc)})') from None
        if self.path.exists():
            self._remove_tmp()
            raise self._fail('appeared while writing; not overwriting it')
        try:
            os.rename(self._tmpdir / self.path.name, self.path)
        except OSError as exc:
            self._remove_tmp()
            raise self._fail(f'cannot move the bag into place ({exc.strerror or exc})') from None
        self._remove_tmp()

    def abort(self) -> None:
        """Drop the bag being written (nothing is left on disk); idempotent."""
        if self._closed:
            return
        self._closed = True
        writer, self._writer = self._writer, None
        if writer is not None:
            try:
                writer.close()
            except Exception:  # noqa: B902 - the bag is being thrown away
                pass
        self._remove_tmp()

    def _remove_tmp(self) -> None:
        tmp, self._tmpdir = self._tmpdir, None
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)

    # -- content -------------------------------------------------------------------------------
    def _open_writer(self) -> Writer:
        if self._writer is None:
            raise self._fail('writer is closed' if self._closed else 'writer is not open')
        return self._writer

    def add_topic(self, name: str, msgtype: str, *, msgdef: Optional[str] = None,
                  rihs01: Optional[str] = None, qos: Sequence = ()) -> Connection:
        """
        Add a topic; types of the Jazzy typestore need no definition.

        :param name: absolute topic name
        :param msgtype: e.g. ``'sensor_msgs/msg/JointState'``
        :param msgdef: the message definition text (for types outside the typestore)
        :param rihs01: the type hash (for types outside the typestore)
        :param qos: offered QoS profiles (rosbags ``Qos``), default none
        :returns: the connection to :meth:`write` to
        :raises BagError: on a topic and type added twice or an unknown type without a definition
        """
        writer = self._open_writer()
        if (name, msgtype) in self._keys:
            raise self._fail(f'topic {name} ({msgtype}) added twice')
        store = typestore()
        if msgtype in store.types:
            msgdef = rihs01 = None
        elif not msgdef or not rihs01:
            raise self._fail(f'topic {name}: unknown message type {msgtype} and no definition')
        try:
            conn = writer.add_connection(name, msgtype, typestore=store, msgdef=msgdef,
                                         rihs01=rihs01, offered_qos_profiles=list(qos))
        except Exception as exc:  # noqa: B902
            raise self._fail(f'topic {name}: {first_line(exc)}') from None
        self._topics.setdefault(name, conn)
        self._keys[(name, msgtype)] = conn
        self.counts[name] += 0
        return conn

    def connection(self, topic: str) -> Connection:
        """Return the (first) connection added for ``topic``."""
        try:
            return self._topics[topic]
        except KeyError:
            raise self._fail(f'topic {topic} was not added') from None

    def write(self, connection: Union[Connection, str], timestamp_ns: int,
              rawdata: bytes) -> None:
        """
        Write one serialized (CDR) message.

        :param connection: from :meth:`add_topic`, or the topic name
        :param timestamp_ns: the log time (ns)
        :param rawdata: the CDR bytes
        :raises BagError: on a closed writer or an unknown topic
        """
        conn = self.connection(connection) if isinstance(connection, str) else connection
        writer = self._open_writer()
        self._busy = True
        try:
            writer.write(conn, int(timestamp_ns), rawdata)
        except Exception as exc:  # noqa: B902
            raise self._fail(f'cannot write to {conn.topic} ({first_line(exc)})') from None
        finally:
            self._busy = False
        self.counts[conn.topic] += 1
        if self._close_pending:
            self._close_pending = False
            self.close()

    def write_message(self, connection: Union[Connection, str], timestamp_ns: int,
                      msg: object) -> None:
        """Serialize ``msg`` with the connection's type and :meth:`write` it."""
        conn = self.connection(connection) if isinstance(connection, str) else connection
        self.write(conn, timestamp_ns, serialize(msg, conn.msgtype))


__all__ = ['BagError', 'BagMessage', 'BagReader', 'BagWriter', 'STORAGES', 'deserialize',
           'float64_multi_array', 'joint_state', 'ns_to_sec', 'read_bag', 'serialize',
           'stamp_to_ns', 'stamp_to_sec', 'time_msg', 'typestore']
