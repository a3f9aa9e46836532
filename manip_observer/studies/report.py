"""A study's metrics.json, summary.md and figures, written by the study's kind."""

import json
from pathlib import Path
from typing import List


from . import identified
from .arms import rule_markdown
from .sweeps import (mismatch_figures, mismatch_markdown, noise_figures, noise_markdown,
                     sweep_figures, sweep_markdown)
from ..offline.report import finite_json


def mismatch_text(result: dict) -> str:
    """Return the mismatch study's summary: on another arm than the PUMA, the rule's line first."""
    return (rule_markdown(result) + '\n' if 'rule' in result else '') + mismatch_markdown(result)


def write_study(result: dict, out: Path, with_figures: bool = True) -> List[Path]:
    """Write a sweep's or noise study's metrics.json, summary.md and figures into ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / 'metrics.json', out / 'summary.md']
    paths[0].write_text(json.dumps(finite_json(result), indent=1) + '\n')
    if result['study'] == 'sweep':
        paths[1].write_text(sweep_markdown(result))
        if with_figures:
            paths += sweep_figures(result, out)
    elif result['study'] == 'mismatch':
        paths[1].write_text(mismatch_text(result))
        if with_figures:
            paths += mismatch_figures(result, out)
    elif result['study'] == 'identified':
        paths[1].write_text(identified.identified_markdown(result))
        if with_figures:
            paths.append(identified.identified_figure(result, out))
    else:
        paths[1].write_text(noise_markdown(result))
        if with_figures:
            paths += noise_figures(result, out)
    return paths
