#!/usr/bin/env python3
"""
Check that every figure the README quotes is in the page it links for it.

Each bullet of the README's ``## Results`` must link at least one page under docs/, and every
number in the bullet's prose (code spans and link targets left out) must appear, as a number,
in one of the pages it links. Prints one line per figure not found; exit 1 when there is one,
0 otherwise.
"""

from pathlib import Path
import re
import sys
from typing import List, Set

ROOT = Path(__file__).resolve().parent.parent
#: a number as the docs write it: 0.05382, 2.065, 10 (a sign or a unit around it is prose)
NUMBER = re.compile(r'(?<![\w.])\d+(?:\.\d+)?')
LINK = re.compile(r'\]\(([^)#\s]+)(?:#[^)]*)?\)')
CODE_SPAN = re.compile(r'`[^`]*`')


def numbers(text: str) -> Set[str]:
    """Return the numbers of ``text``, normalised (``0.50`` and ``0.5`` are one figure)."""
    return {_norm(n) for n in NUMBER.findall(text)}


def _norm(number: str) -> str:
    return number.rstrip('0').rstrip('.') if '.' in number else number


def _prose(text: str) -> str:
    text = CODE_SPAN.sub(' ', text)
    text = LINK.sub('] ', text)              # the link's target, not its text
    return re.sub(r'\[[^\]]*\]', ' ', text)   # link texts are file names


def _targets(text: str, base: Path) -> List[Path]:
    return [(base / t).resolve() for t in LINK.findall(text) if not t.startswith('http')]


def _bullets(section: str) -> List[str]:
    out: List[str] = []
    for line in section.splitlines():
        if line.startswith('- '):
            out.append(line)
        elif out and line.startswith('  '):
            out[-1] += '\n' + line
    return out


def check(readme: Path) -> List[str]:
    """
    Return one line per figure of ``readme`` that its linked page does not hold.

    :param readme: the README, its links relative to its folder
    """
    text = readme.read_text()
    base = readme.parent
    problems: List[str] = []
    results = text.split('\n## Results', 1)[1].split('\n## ', 1)[0] if '\n## Results' in \
        text else ''
    if not results:
        problems.append('no ## Results section')
    for bullet in _bullets(results):
        pages = [p for p in _targets(bullet, base) if p.suffix == '.md' and p.exists()]
        head = bullet.splitlines()[0][:60]
        if not pages:
            problems.append(f'{head}...: links no page under docs/')
            continue
        held = set().union(*(numbers(p.read_text()) for p in pages))
        for n in sorted(numbers(_prose(bullet)) - held):
            problems.append(f'{head}...: {n} is not in {", ".join(p.name for p in pages)}')
    return problems


def main() -> int:
    """Check README.md (or the file given); print what is wrong."""
    readme = Path(sys.argv[1]) if len(sys.argv) > 1 else ROOT / 'README.md'
    problems = check(readme)
    for p in problems:
        print(f'{readme.name}: {p}')
    if not problems:
        print(f'{readme.name}: every quoted figure is in the page it links')
    return 1 if problems else 0


if __name__ == '__main__':
    sys.exit(main())
