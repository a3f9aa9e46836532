"""
The mcap storage of a bag, written crash-safe: records encoded by hand, no mcap library.

Schema and channel records go straight into the data section, messages into one uncompressed
chunk (with its CRC) per commit, followed by its message indexes, flushed and fsynced. The
summary and footer (:func:`mcap_tail`) are written on close only.
"""

from collections import Counter
from io import BytesIO
import os
from pathlib import Path
import struct
from typing import Dict, List, NamedTuple, Optional, Tuple
import zlib

from .metadata import message_encoding, NO_QOS, Topic

MCAP_MAGIC = b'\x89MCAP0\r\n'


def _u16(v: int) -> bytes:
    return struct.pack('<H', v)


def _u32(v: int) -> bytes:
    return struct.pack('<I', v)


def _u64(v: int) -> bytes:
    return struct.pack('<Q', v)


def _string(s: str) -> bytes:
    data = s.encode()
    return _u32(len(data)) + data


def _record(op: int, body: bytes) -> bytes:
    return bytes([op]) + _u64(len(body)) + body


def _schema_record(schema_id: int, topic: Topic) -> bytes:
    return _record(0x03, _u16(schema_id) + _string(topic.msgtype) +
                   _string(message_encoding(topic.msgdef)) + _string(topic.msgdef))


def _channel_record(schema_id: int, topic: Topic) -> bytes:
    meta = (_string('offered_qos_profiles') + _string(NO_QOS) +
            _string('topic_type_hash') + _string(topic.rihs01))
    return _record(0x04, _u16(topic.id) + _u16(schema_id) + _string(topic.name) +
                   _string('cdr') + _u32(len(meta)) + meta)


def message_indexes(index: Dict[int, List[Tuple[int, int]]], base: int) -> Tuple[bytes, dict]:
    """Return the message index records of a chunk and their offsets ``{channel: offset}``."""
    out = BytesIO()
    offsets = {}
    for cid in sorted(index):
        offsets[cid] = base + out.tell()
        entries = b''.join(_u64(ts) + _u64(off) for ts, off in index[cid])
        out.write(_record(0x07, _u16(cid) + _u32(len(entries)) + entries))
    return out.getvalue(), offsets


class ChunkInfo(NamedTuple):
    start_time: int
    end_time: int
    offset: int        # of the chunk record
    length: int        # of the chunk record
    index_offsets: dict
    index_length: int
    size: int          # records bytes (uncompressed = compressed here)


def _chunk_index_record(c: ChunkInfo) -> bytes:
    offsets = b''.join(_u16(k) + _u64(v) for k, v in sorted(c.index_offsets.items()))
    return _record(0x08, _u64(c.start_time) + _u64(c.end_time) + _u64(c.offset) +
                   _u64(c.length) + _u32(len(offsets)) + offsets + _u64(c.index_length) +
                   _string('') + _u64(c.size) + _u64(c.size))


def _chunk_bytes(records: bytes, start: int, end: int) -> bytes:
    return _record(0x06, _u64(start) + _u64(end) + _u64(len(records)) +
                   _u32(zlib.crc32(records)) + _string('') + _u64(len(records)) + records)


def mcap_tail(position: int, schemas: Dict[int, Topic], topics: List[Topic],
              chunks: List[ChunkInfo], counts: Counter) -> bytes:
    """
    Return DataEnd, the summary (schemas, channels, chunk indexes, statistics, offsets), footer.

    :param position: the file offset the returned bytes are written at
    :param schemas: ``{schema id: a topic of that type}``
    :param topics: the channels
    :param chunks: the chunks of the data section
    :param counts: messages per channel id
    """
    out = BytesIO()
    out.write(_record(0x0F, _u32(0)))
    summary_start = position + out.tell()
    groups = []
    schema_of = {t.msgtype: sid for sid, t in schemas.items()}
    for op, records in ((0x03, [_schema_record(sid, t) for sid, t in sorted(schemas.items())]),
                        (0x04, [_channel_record(schema_of[t.msgtype], t) for t in topics]),
                        (0x08, [_chunk_index_record(c) for c in chunks])):
        start = position + out.tell()
        for rec in records:
            out.write(rec)
        if records:
            groups.append((op, start, position + out.tell() - start))
    times = [c.start_time for c in chunks] + [c.end_time for c in chunks]
    per_channel = b''.join(_u16(cid) + _u64(n) for cid, n in sorted(counts.items()))
    start = position + out.tell()
    out.write(_record(0x0B, _u64(sum(counts.values())) + _u16(len(schemas)) +
                      _u32(len(topics)) + _u32(0) + _u32(0) + _u32(len(chunks)) +
                      _u64(min(times) if times else 0) + _u64(max(times) if times else 0) +
                      _u32(len(per_channel)) + per_channel))
    groups.append((0x0B, start, position + out.tell() - start))
    offsets_start = position + out.tell()
    for op, start, length in groups:
        out.write(_record(0x0E, bytes([op]) + _u64(start) + _u64(length)))
    out.write(_record(0x02, _u64(summary_start) + _u64(offsets_start) + _u32(0)))
    out.write(MCAP_MAGIC)
    return out.getvalue()


class McapFile:
    """One ``.mcap`` file being written: a chunk per commit, the summary on close."""

    def __init__(self, path: Path, topics: List[Topic]):
        self.path = path
        self.f = open(path, 'xb')
        self.f.write(MCAP_MAGIC + _record(0x01, _string('ros2') + _string('manip_observer')))
        self.schemas: Dict[int, Topic] = {}
        self.topics: List[Topic] = []
        self.chunks: List[ChunkInfo] = []
        self.counts: Counter = Counter()
        self._new_chunk()
        for topic in topics:
            self.add_topic(topic)
        self.commit()

    def _new_chunk(self) -> None:
        self.records = BytesIO()
        self.index: Dict[int, List[Tuple[int, int]]] = {}
        self.start = self.end = None

    def add_topic(self, topic: Topic) -> None:
        # outside any chunk, so that a reindex finds every channel even before its messages
        sid = next((k for k, t in self.schemas.items() if t.msgtype == topic.msgtype), None)
        if sid is None:
            sid = len(self.schemas) + 1
            self.schemas[sid] = topic
            self.f.write(_schema_record(sid, topic))
        self.topics.append(topic)
        self.counts[topic.id] += 0
        self.f.write(_channel_record(sid, topic))

    def write(self, topic_id: int, timestamp: int, data: bytes) -> None:
        self.index.setdefault(topic_id, []).append((timestamp, self.records.tell()))
        self.records.write(_record(0x05, _u16(topic_id) + _u32(0) + _u64(timestamp) +
                                   _u64(timestamp) + data))
        self.start = timestamp if self.start is None else min(self.start, timestamp)
        self.end = timestamp if self.end is None else max(self.end, timestamp)
        self.counts[topic_id] += 1

    def commit(self) -> None:
        if self.index:
            records = self.records.getvalue()
            offset = self.f.tell()
            chunk = _chunk_bytes(records, self.start, self.end)
            indexes, index_offsets = message_indexes(self.index, offset + len(chunk))
            self.f.write(chunk + indexes)
            self.chunks.append(ChunkInfo(self.start, self.end, offset, len(chunk),
                                         index_offsets, len(indexes), len(records)))
            self._new_chunk()
        self.f.flush()
        os.fsync(self.f.fileno())

    def size(self) -> int:
        return self.f.tell() + self.records.tell()

    def close(self, metadata: Optional[str] = None) -> None:
        self.commit()
        self.f.write(mcap_tail(self.f.tell(), self.schemas, self.topics, self.chunks,
                               self.counts))
        self.f.flush()
        os.fsync(self.f.fileno())
        self.f.close()


__all__ = ['ChunkInfo', 'MCAP_MAGIC', 'McapFile', 'mcap_tail', 'message_indexes']
