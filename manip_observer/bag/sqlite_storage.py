"""
The sqlite3 storage of a bag: a ``.db3`` written crash-safe, and one recovered after a kill.

The rosbag2 schema (version 4, as rosbags writes it) in WAL mode with ``synchronous=FULL``, one
transaction per commit (rosbag2's "resilient" preset does the same with ``synchronous=NORMAL``).
"""

from pathlib import Path
import sqlite3
from typing import Dict, List, Optional, Tuple

from .bagfile import BAG_VERSION, BagError
from .metadata import FileStats, message_encoding, NO_QOS, Topic

_SQLITE_SCHEMA = """
CREATE TABLE schema(schema_version INTEGER PRIMARY KEY, ros_distro TEXT NOT NULL);
CREATE TABLE metadata(id INTEGER PRIMARY KEY, metadata_version INTEGER NOT NULL,
                      metadata TEXT NOT NULL);
CREATE TABLE topics(id INTEGER PRIMARY KEY, name TEXT NOT NULL, type TEXT NOT NULL,
                    serialization_format TEXT NOT NULL, offered_qos_profiles TEXT NOT NULL,
                    type_description_hash TEXT NOT NULL);
CREATE TABLE message_definitions(id INTEGER PRIMARY KEY, topic_type TEXT NOT NULL,
                                 encoding TEXT NOT NULL,
                                 encoded_message_definition TEXT NOT NULL,
                                 type_description_hash TEXT NOT NULL);
CREATE TABLE messages(id INTEGER PRIMARY KEY, topic_id INTEGER NOT NULL,
                      timestamp INTEGER NOT NULL, data BLOB NOT NULL);
CREATE INDEX timestamp_idx ON messages (timestamp ASC);
INSERT INTO schema(schema_version, ros_distro) VALUES (4, 'jazzy');
"""


class Sqlite3File:
    """One ``.db3`` file being written: WAL, one transaction per commit."""

    def __init__(self, path: Path, topics: List[Topic]):
        self.path = path
        self.conn = sqlite3.connect(str(path), isolation_level=None, check_same_thread=False)
        self.conn.execute('PRAGMA journal_mode=WAL')
        self.conn.execute('PRAGMA synchronous=FULL')
        self.conn.executescript(_SQLITE_SCHEMA)
        self._types = set()
        self.conn.execute('BEGIN')
        for topic in topics:
            self.add_topic(topic)
        self.commit()

    def add_topic(self, topic: Topic) -> None:
        if topic.msgtype not in self._types:
            self._types.add(topic.msgtype)
            self.conn.execute(
                'INSERT INTO message_definitions (topic_type, encoding, '
                'encoded_message_definition, type_description_hash) VALUES (?, ?, ?, ?)',
                (topic.msgtype, message_encoding(topic.msgdef), topic.msgdef, topic.rihs01))
        self.conn.execute('INSERT INTO topics VALUES (?, ?, ?, ?, ?, ?)',
                          (topic.id, topic.name, topic.msgtype, 'cdr', NO_QOS, topic.rihs01))

    def write(self, topic_id: int, timestamp: int, data: bytes) -> None:
        self.conn.execute('INSERT INTO messages (topic_id, timestamp, data) VALUES (?, ?, ?)',
                          (topic_id, timestamp, data))

    def commit(self) -> None:
        self.conn.execute('COMMIT')
        self.conn.execute('BEGIN')

    def size(self) -> int:
        wal = self.path.with_name(self.path.name + '-wal')
        return sum(p.stat().st_size for p in (self.path, wal) if p.exists())

    def close(self, metadata: Optional[str] = None) -> None:
        if metadata is not None:
            self.conn.execute('INSERT INTO metadata (metadata_version, metadata) VALUES (?, ?)',
                              (BAG_VERSION, metadata))
        self.conn.execute('COMMIT')
        _finish_sqlite3(self.conn)
        self.conn.close()


def _finish_sqlite3(conn: sqlite3.Connection) -> None:
    """
    Fold the WAL into the database and leave one self-contained file.

    rosbags opens a db3 immutable, so it would not see what is still in a WAL.
    """
    conn.execute('PRAGMA wal_checkpoint(TRUNCATE)')
    conn.execute('PRAGMA journal_mode=DELETE')


def reindex_sqlite3(path: Path, topics: Dict[tuple, Topic]) -> Tuple[FileStats, Dict]:
    """Recover a db3 (fold in its WAL) and return its stats and ``{file topic id: key}``."""
    try:
        conn = sqlite3.connect(str(path), isolation_level=None)
        try:
            rows = conn.execute('SELECT id, name, type, type_description_hash FROM topics '
                                'ORDER BY id').fetchall()
            defs = dict(conn.execute('SELECT topic_type, encoded_message_definition FROM '
                                     'message_definitions').fetchall())
            stats = FileStats(path.name)
            ids = {}
            for tid, name, msgtype, rihs01 in rows:
                key = (name, msgtype)
                if key not in topics:
                    topics[key] = Topic(len(topics) + 1, name, msgtype, defs.get(msgtype, ''),
                                        rihs01)
                ids[tid] = topics[key].id
            for tid, n, lo, hi in conn.execute('SELECT topic_id, count(*), min(timestamp), '
                                               'max(timestamp) FROM messages GROUP BY '
                                               'topic_id'):
                if tid in ids:
                    stats.counts[ids[tid]] += n
                    stats.start = lo if stats.start is None else min(stats.start, lo)
                    stats.end = hi if stats.end is None else max(stats.end, hi)
            _finish_sqlite3(conn)
        finally:
            conn.close()
    except sqlite3.Error as exc:
        raise BagError(f'{path}: cannot recover the database ({exc})') from None
    return stats, ids


__all__ = ['Sqlite3File', 'reindex_sqlite3']
