"""
A bag's ``metadata.yaml`` rebuilt from its storage files, and the bag marked as recovered.

sqlite3: from the rows (the WAL folded in); mcap: the complete chunks on disk, the torn tail
cut off, summary and footer rewritten. The bag's ``custom_data`` says it was recovered.
"""

from collections import Counter
from datetime import datetime, timezone
from pathlib import Path
import re
from typing import Dict, List, Tuple, Union

from .bagfile import BagError, STORAGES
from .mcap_repair import repair_mcap
from .metadata import EXT, FileStats, metadata_dict, Topic, write_metadata
from .sqlite_storage import reindex_sqlite3


def _storage_files(bag: Path) -> Tuple[str, List[Path]]:
    def index(p: Path):
        m = re.search(r'_(\d+)$', p.stem)
        return (int(m.group(1)) if m else -1, p.name)

    found = {s: sorted((p for p in bag.iterdir() if p.suffix == ext and p.is_file()), key=index)
             for s, ext in EXT.items()}
    present = [s for s in STORAGES if found[s]]
    if not present:
        raise BagError(f'{bag}: no .db3 or .mcap storage file to reindex')
    if len(present) > 1:
        raise BagError(f'{bag}: holds both .db3 and .mcap files; cannot tell the bag apart')
    return present[0], found[present[0]]


def reindex(bag: Union[str, Path]) -> dict:
    """
    Rebuild ``metadata.yaml`` of a bag from its storage files and mark it recovered.

    :param bag: the bag folder
    :returns: ``{'bag', 'storage', 'files', 'message_count', 'topics': {name: count},
        'had_metadata', 'cut_bytes'}``
    :raises BagError: on a folder without storage files or a file that cannot be recovered
    """
    bag = Path(bag)
    if not bag.is_dir():
        raise BagError(f'{bag}: not a bag folder')
    storage, paths = _storage_files(bag)
    had_metadata = (bag / 'metadata.yaml').is_file()
    files: List[FileStats] = []
    topics: Dict[tuple, Topic] = {}
    cut = 0
    for path in paths:
        if storage == 'sqlite3':
            stats, _ = reindex_sqlite3(path, topics)
        else:
            stats, channels, n = repair_mcap(path)
            cut += n
            remap = {}
            for ch in channels:
                key = (ch.name, ch.msgtype)
                if key not in topics:
                    topics[key] = ch._replace(id=len(topics) + 1)
                remap[ch.id] = topics[key].id
            counts: Counter = Counter()
            for cid, n_msgs in stats.counts.items():
                counts[remap[cid]] += n_msgs
            stats.counts = counts
        files.append(stats)
    custom = {'recovered': 'true', 'recovered_by': 'reindex_bag',
              'recovered_at': datetime.now(timezone.utc).isoformat(timespec='seconds'),
              'recovered_from': 'stale metadata.yaml' if had_metadata else
              'missing metadata.yaml'}
    if storage == 'mcap':
        custom['recovered_cut_bytes'] = str(cut)
    topic_list = sorted(topics.values(), key=lambda t: t.id)
    meta = metadata_dict(storage, topic_list, files, custom)
    write_metadata(bag, meta)
    info = meta['rosbag2_bagfile_information']
    return {'bag': str(bag), 'storage': storage, 'files': [f.name for f in files],
            'message_count': info['message_count'],
            'topics': {t['topic_metadata']['name']: t['message_count']
                       for t in info['topics_with_message_count']},
            'had_metadata': had_metadata, 'cut_bytes': cut}


__all__ = ['reindex']
