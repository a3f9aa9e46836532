"""Placeholder for `replay_bag` until its issue lands."""

import sys


def main(argv=None) -> int:
    """Say that this executable is not there yet and exit 2."""
    sys.stderr.write('replay_bag: not implemented yet in this version of manip_observer\n')
    return 2


if __name__ == '__main__':
    sys.exit(main())
