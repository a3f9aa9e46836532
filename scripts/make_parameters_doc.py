#!/usr/bin/env python3
"""
Write docs/parameters.md from the parameter tables.

The tables are manip_observer/config/tables.py's.
"""

from pathlib import Path
import sys

from manip_observer.config.tables import markdown

DOCS = Path(__file__).resolve().parent.parent / 'docs'
OUT = DOCS / 'parameters.md'


def main() -> int:
    """Write the file; with ``--check``, exit 1 when it differs from the tables instead."""
    stale = 0
    for path, text in ((OUT, markdown()),):
        if '--check' in sys.argv[1:]:
            same = path.exists() and path.read_text() == text
            stale += not same
            print(f'{path}: {"up to date" if same else "stale: run scripts/make_parameters_doc.py"}')
        elif not path.exists() or path.read_text() != text:
            path.write_text(text)
            print(f'wrote {path}')
    return 1 if stale else 0


if __name__ == '__main__':
    sys.exit(main())
