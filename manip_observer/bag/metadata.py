"""
What a rosbag2 bag says about itself: its topics, per-file counts and ``metadata.yaml``.

A bag folder without ``metadata.yaml`` is an incomplete bag: the recorder writes it on close
(:func:`write_metadata`, atomically), :func:`manip_observer.bag.reindex.reindex` rebuilds it.
"""

from collections import Counter
import os
from pathlib import Path
from typing import Dict, List, NamedTuple, Optional, Tuple

import yaml

from .bagfile import BAG_VERSION, typestore

#: the storage file's extension per storage
EXT = {'sqlite3': '.db3', 'mcap': '.mcap'}
NO_QOS = '[]'  # offered QoS profiles: none recorded (YAML of an empty list)


class Topic(NamedTuple):
    """A recorded topic; ``id`` is its connection id in every storage file of the bag."""

    id: int  # noqa: A003 - the rosbag2 name
    name: str
    msgtype: str
    msgdef: str
    rihs01: str


class FileStats:
    """Messages, first and last log time (ns) of one storage file, per topic id."""

    def __init__(self, name: str):
        """Start counting for the storage file ``name`` (relative to the bag)."""
        self.name = name
        self.counts: Counter = Counter()
        self.start = None
        self.end = None

    def add(self, topic_id: int, timestamp: int) -> None:
        """Count one message."""
        self.counts[topic_id] += 1
        self.start = timestamp if self.start is None else min(self.start, timestamp)
        self.end = timestamp if self.end is None else max(self.end, timestamp)

    @property
    def count(self) -> int:
        """Return the messages in the file."""
        return sum(self.counts.values())


def message_encoding(msgdef: str) -> str:
    """Return the encoding of a message definition: ``'ros2idl'`` or ``'ros2msg'``."""
    return 'ros2idl' if msgdef.startswith('=' * 80 + '\nIDL: ') else 'ros2msg'


def definition(msgtype: str) -> Tuple[str, str]:
    """
    Return ``(message definition, RIHS01 hash)`` of a type of the Jazzy typestore.

    :raises KeyError: when the type is not in the typestore
    """
    store = typestore()
    if msgtype not in store.types:
        raise KeyError(msgtype)
    msgdef, _ = store.generate_msgdef(msgtype, ros_version=2)
    return msgdef, store.hash_rihs01(msgtype)


def metadata_dict(storage: str, topics: List[Topic], files: List[FileStats],
                  custom_data: Optional[Dict[str, str]] = None) -> dict:
    """Return the rosbag2 ``metadata.yaml`` content (version 9) of a bag."""
    counts: Counter = Counter()
    for f in files:
        counts.update(f.counts)
    starts = [f.start for f in files if f.start is not None]
    ends = [f.end for f in files if f.end is not None]
    start = min(starts) if starts else 0
    duration = max(ends) - start if ends else 0
    return {'rosbag2_bagfile_information': {
        'version': BAG_VERSION,
        'storage_identifier': storage,
        'relative_file_paths': [f.name for f in files],
        'duration': {'nanoseconds': duration},
        'starting_time': {'nanoseconds_since_epoch': start},
        'message_count': sum(counts.values()),
        'topics_with_message_count': [
            {'topic_metadata': {'name': t.name, 'type': t.msgtype,
                                'serialization_format': 'cdr', 'offered_qos_profiles': [],
                                'type_description_hash': t.rihs01},
             'message_count': counts[t.id]} for t in topics],
        'compression_format': '',
        'compression_mode': '',
        'files': [{'path': f.name,
                   'starting_time': {'nanoseconds_since_epoch': f.start or 0},
                   'duration': {'nanoseconds': (f.end - f.start) if f.count else 0},
                   'message_count': f.count} for f in files],
        'custom_data': dict(custom_data) if custom_data else None,
        'ros_distro': 'jazzy',
    }}


def write_metadata(bag: Path, metadata: dict) -> None:
    """Write ``bag/metadata.yaml`` atomically (a temporary file, fsynced, renamed)."""
    tmp = bag / '.metadata.yaml.tmp'
    with open(tmp, 'w', encoding='utf8') as f:
        yaml.safe_dump(metadata, f, default_flow_style=False, sort_keys=False)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, bag / 'metadata.yaml')


__all__ = ['EXT', 'FileStats', 'NO_QOS', 'Topic', 'definition', 'message_encoding',
           'metadata_dict', 'write_metadata']
