"""Placeholder for `observer_node` until its issue lands."""

import sys


def main(argv=None) -> int:
    """Say that this executable is not there yet and exit 2."""
    sys.stderr.write('observer_node: not implemented yet in this version of manip_observer\n')
    return 2


if __name__ == '__main__':
    sys.exit(main())
