"""
The one writer of ROS 2 parameter files (``configure_arm``, ``tune_estimator``).

A file is a header of comment lines and sections (``/**``, then one per node), each a list of
entries ``(key, value, comment)``; an entry whose key is None is a comment line of its own. The
layout is that of ``config/manip_observer.yaml``: ``NAME:``, ``ros__parameters:``, one key a line
with its comment after it.
"""

from pathlib import Path
from typing import Any, Optional, Sequence, Tuple

import yaml

from .params import ConfigError, PUMA_ROTOR_INERTIA
from .tables import NODES

#: one line of a section: key (None: a comment line), value, comment ('' for none)
Entry = Tuple[Optional[str], Any, str]


def _flow(value: Any) -> str:
    """Return ``value`` as one line of YAML (lists in flow style)."""
    if isinstance(value, tuple):
        value = list(value)
    text = yaml.safe_dump(value, default_flow_style=True, width=10 ** 6, sort_keys=False)
    text = text.strip()
    if text.endswith('\n...'):
        text = text[:-4].strip()
    elif text.endswith('...'):
        text = text[:-3].strip()
    return text


def param_file_text(header: Sequence[str], sections: Sequence[Tuple[str, Sequence[Entry]]]) -> str:
    """
    Return the text of a parameter file.

    :param header: comment lines (without ``#``) at the top
    :param sections: ``(section name, entries)`` in order; ``'/**'`` for the shared keys
    """
    lines = [f'# {h}'.rstrip() for h in header]
    for name, entries in sections:
        if not entries:
            continue
        lines += ['', f'{name}:', '  ros__parameters:']
        for key, value, comment in entries:
            if key is None:
                lines.append(f'    # {comment}'.rstrip())
                continue
            line = f'    {key}: {_flow(value)}'
            if comment:
                line = f'{line:<33}  # {comment}' if len(line) < 33 else f'{line}  # {comment}'
            lines.append(line)
    return '\n'.join(lines) + '\n'


def write_param_file(path: 'str | Path', header: Sequence[str],
                     sections: Sequence[Tuple[str, Sequence[Entry]]]) -> None:
    """
    Write :func:`param_file_text` to ``path``.

    :raises ConfigError: when the file cannot be written (one line)
    """
    try:
        Path(path).write_text(param_file_text(header, sections))
    except OSError as exc:
        raise ConfigError(f'{path}: cannot write ({exc.strerror})') from None


#: the keys whose lists hold one value per joint (or one for all): double[] of the node tables
#: described per joint (the flattened x y z and excitation_coefficients lists are not)
PER_JOINT_KEYS = frozenset(
    p.name for table in NODES.values() for p in table
    if p.kind == 'double[]' and 'per joint' in p.description
    or p.kind == 'double[]' and 'per link (or one for all)' in p.description
    and 'x y z' not in p.description)


def doc_sections(doc: dict, n: int, shipped: bool) -> list:
    """
    Return a parameter file's mapping as the writer's sections, fitted to an arm of ``n`` joints.

    A per-joint list (:data:`PER_JOINT_KEYS`) of neither one nor ``n`` values is another arm's
    and is dropped (the node's default applies), as is the PUMA's rotor inertia on another arm.

    :param doc: ``{section: {'ros__parameters': {...}}}`` as read from a parameter file
    :param n: the arm's joint count
    :param shipped: whether the arm is the shipped PUMA URDF
    """
    out = []
    for name, section in doc.items():
        params = (section or {}).get('ros__parameters', {}) if isinstance(section, dict) else {}
        entries = []
        for key, value in params.items():
            if isinstance(value, list) and key in PER_JOINT_KEYS and len(value) not in (1, n):
                continue
            if key == 'rotor_inertia' and not shipped and isinstance(value, list) and \
                    [float(v) for v in value] == list(PUMA_ROTOR_INERTIA.values()):
                continue
            entries.append((key, value, ''))
        out.append((name, entries))
    return out


__all__ = ['Entry', 'param_file_text', 'write_param_file', 'doc_sections', 'PER_JOINT_KEYS']
