"""
``reindex_bag BAG``: rebuild a missing or stale ``metadata.yaml`` from the bag's storage files.

As ``ros2 bag reindex`` does: a bag whose recorder was killed (SIGKILL, a power cut) has its
storage files but no ``metadata.yaml``. For sqlite3 the committed rows are the bag (the WAL is
folded into the database); for mcap the complete chunks on disk are kept, the torn tail is cut
off and the summary and footer are written again. The new metadata marks the bag as recovered
in its ``custom_data`` (``recovered: 'true'``, ``recovered_by``, ``recovered_at``,
``recovered_from``).
"""

import sys
from typing import Optional, Sequence

from .. import exits
from ..bag.bagfile import BagError, BagReader
from ..bag.reindex import reindex

PROG = 'reindex_bag'


def build_parser() -> exits.Parser:
    """Return the command-line parser."""
    p = exits.Parser(
        prog=PROG, usage='%(prog)s BAG',
        description='Rebuild the metadata.yaml of a rosbag2 bag (sqlite3 or mcap) from its '
                    'storage files, e.g. after its recorder was killed, and mark it as '
                    'recovered. Exit 0 on success, 2 on bad usage or a bag that cannot be '
                    'recovered, 1 on any other failure.')
    p.add_argument('bag', metavar='BAG', help='the bag folder')
    return p


def _main(argv: Optional[Sequence[str]]) -> int:
    args = build_parser().parse_args(argv)
    summary = reindex(args.bag)
    with BagReader(args.bag) as reader:  # proves that the result reads
        count = reader.message_count
    topics = ', '.join(f'{t} {n}' for t, n in summary['topics'].items()) or 'no topics'
    was = 'a stale' if summary['had_metadata'] else 'no'
    sys.stdout.write(f'{PROG}: {args.bag} ({summary["storage"]}, {len(summary["files"])} '
                     f'file(s), had {was} metadata.yaml): {count} messages ({topics})\n')
    return exits.EXIT_OK


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Entry point of ``reindex_bag``; returns the exit code (0, 1 or 2)."""
    return exits.run(PROG, _main, argv, bad_input=(BagError,))


if __name__ == '__main__':
    sys.exit(main())
