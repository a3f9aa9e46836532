"""
An mcap file of a killed recorder made whole: cut after its last complete chunk, closed again.

The data section is scanned record by record; a torn or foreign (compressed) chunk ends it. The
message indexes of the last chunk are written again and the summary and footer rewritten.
"""

from collections import Counter
import os
from pathlib import Path
import struct
from typing import Dict, List, NamedTuple, Optional, Tuple
import zlib

from .bagfile import BagError
from .mcap_storage import ChunkInfo, MCAP_MAGIC, mcap_tail, message_indexes
from .metadata import definition, FileStats, Topic


class _McapScan(NamedTuple):
    schemas: Dict[int, Topic]
    channels: Dict[int, Topic]
    chunks: List[ChunkInfo]
    counts: Counter
    end: int            # offset after the last record kept
    complete: bool      # a data end record and a valid footer are there already
    last_index: Optional[Dict[int, List[Tuple[int, int]]]]  # to rewrite, if cut after a chunk


def _read_string(buf: bytes, pos: int) -> Tuple[str, int]:
    (n,) = struct.unpack_from('<I', buf, pos)
    return buf[pos + 4:pos + 4 + n].decode(), pos + 4 + n


def _parse_schema(body: bytes) -> Tuple[int, str, str]:
    (sid,) = struct.unpack_from('<H', body, 0)
    name, pos = _read_string(body, 2)
    _, pos = _read_string(body, pos)
    data, _ = _read_string(body, pos)
    return sid, name, data


def _parse_channel(body: bytes) -> Tuple[int, int, str, str]:
    cid, sid = struct.unpack_from('<HH', body, 0)
    topic, pos = _read_string(body, 4)
    _, pos = _read_string(body, pos)
    (n,) = struct.unpack_from('<I', body, pos)
    meta, rihs01, p = body[pos + 4:pos + 4 + n], '', 0
    while p < len(meta):
        key, p = _read_string(meta, p)
        value, p = _read_string(meta, p)
        if key == 'topic_type_hash':
            rihs01 = value
    return cid, sid, topic, rihs01


def _scan_mcap(path: Path) -> _McapScan:
    data = path.read_bytes()
    if not data.startswith(MCAP_MAGIC):
        raise BagError(f'{path}: not an mcap file (bad magic)')
    schemas_raw: Dict[int, Tuple[str, str]] = {}
    schemas: Dict[int, Topic] = {}
    channels: Dict[int, Topic] = {}
    chunks: List[ChunkInfo] = []
    counts: Counter = Counter()
    pos = len(MCAP_MAGIC)
    kept = pos
    complete = False
    last_chunk = None  # (offset, length, size, start, end, index) of the last chunk
    indexes_after_last = {}

    def on_schema(body):
        sid, name, msgdef = _parse_schema(body)
        schemas_raw[sid] = (name, msgdef)

    def on_channel(body):
        cid, sid, topic, rihs01 = _parse_channel(body)
        name, msgdef = schemas_raw.get(sid, ('', ''))
        if not rihs01:
            try:
                rihs01 = definition(name)[1]
            except KeyError:
                rihs01 = ''
        channels[cid] = Topic(cid, topic, name, msgdef, rihs01)
        schemas.setdefault(sid, channels[cid])
        counts[cid] += 0

    while pos + 9 <= len(data):
        op = data[pos]
        (length,) = struct.unpack_from('<Q', data, pos + 1)
        body_start = pos + 9
        if body_start + length > len(data):
            break  # torn record
        body = data[body_start:body_start + length]
        if op == 0x0F:
            kept = pos
            tail = data[body_start + length:]
            complete = (tail.endswith(MCAP_MAGIC) and len(tail) >= 37 + 8)
            break
        try:
            if op == 0x03:
                on_schema(body)
            elif op == 0x04:
                on_channel(body)
            elif op == 0x06:
                start, end, size, crc = struct.unpack_from('<QQQI', body, 0)
                comp, p = _read_string(body, 28)
                (n,) = struct.unpack_from('<Q', body, p)
                records = body[p + 8:p + 8 + n]
                if comp or len(records) != n or n != size or (crc and zlib.crc32(records) != crc):
                    break  # a compressed chunk (not ours) or a torn one: cut here
                index: Dict[int, List[Tuple[int, int]]] = {}
                chunk_counts: Counter = Counter()
                q = 0
                while q + 9 <= len(records):
                    rop = records[q]
                    (rlen,) = struct.unpack_from('<Q', records, q + 1)
                    rbody = records[q + 9:q + 9 + rlen]
                    if rop == 0x05:
                        cid, _, log_time = struct.unpack_from('<HIQ', rbody, 0)
                        index.setdefault(cid, []).append((log_time, q))
                        chunk_counts[cid] += 1
                    elif rop == 0x03:
                        on_schema(rbody)
                    elif rop == 0x04:
                        on_channel(rbody)
                    q += 9 + rlen
                counts.update(chunk_counts)
                last_chunk = (pos, 9 + length, n, start, end, index)
                indexes_after_last = {}
                chunks.append(ChunkInfo(start, end, pos, 9 + length, indexes_after_last, 0, n))
            elif op == 0x07:
                (cid,) = struct.unpack_from('<H', body, 0)
                indexes_after_last[cid] = pos
            elif op not in (0x01, 0x05, 0x09, 0x0C):
                break  # a summary record without a data end: the data section ends here
        except (struct.error, UnicodeDecodeError):
            break
        pos = body_start + length
        kept = pos
    last_index = None
    if chunks and not complete and last_chunk is not None:
        offset, length, _, _, _, index = last_chunk
        if _only_indexes(data, offset + length, kept):
            # cut after the last chunk and write its message indexes again: some may be torn
            kept = offset + length
            last_index = index
            chunks[-1] = chunks[-1]._replace(index_offsets={})
    return _McapScan(schemas, channels, chunks, counts, kept, complete, last_index)


def _only_indexes(data: bytes, start: int, end: int) -> bool:
    pos = start
    while pos < end:
        if data[pos] != 0x07:
            return False
        (length,) = struct.unpack_from('<Q', data, pos + 1)
        pos += 9 + length
    return True


def _end_of_indexes(data: bytes, chunk: ChunkInfo) -> int:
    if not chunk.index_offsets:
        return chunk.offset + chunk.length
    last = max(chunk.index_offsets.values())
    (length,) = struct.unpack_from('<Q', data, last + 1)
    return last + 9 + length


def repair_mcap(path: Path) -> Tuple[FileStats, List[Topic], int]:
    """
    Cut a killed mcap after its last complete chunk and write its summary and footer.

    :returns: the file's stats, its channels and the bytes cut off
    """
    scan = _scan_mcap(path)
    size = path.stat().st_size
    data = path.read_bytes()
    chunks = []
    for c in scan.chunks:
        length = 0
        if c.index_offsets:
            length = _end_of_indexes(data, c) - (c.offset + c.length)
        chunks.append(c._replace(index_length=length))
    cut = 0
    if not scan.complete:
        cut = size - scan.end
        with open(path, 'r+b') as f:
            f.truncate(scan.end)
            f.seek(scan.end)
            if scan.last_index is not None:
                last = chunks[-1]
                indexes, offsets = message_indexes(scan.last_index, scan.end)
                f.write(indexes)
                chunks[-1] = last._replace(index_offsets=offsets, index_length=len(indexes))
            topics = [scan.channels[k] for k in sorted(scan.channels)]
            f.write(mcap_tail(f.tell(), scan.schemas, topics, chunks, scan.counts))
            f.flush()
            os.fsync(f.fileno())
    stats = FileStats(path.name)
    stats.counts.update({k: v for k, v in scan.counts.items() if v})
    if chunks:
        stats.start = min(c.start_time for c in chunks)
        stats.end = max(c.end_time for c in chunks)
    return stats, [scan.channels[k] for k in sorted(scan.channels)], cut


__all__ = ['repair_mcap']
