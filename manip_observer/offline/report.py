"""
The paper's comparison written out, and the figure helpers the studies share.

metrics.json, summary.md and the counterparts of the paper's Figs. 2-4.
"""

import json
from pathlib import Path
from typing import Dict, List

import numpy as np

from .closed_loop import METRIC_KEYS, Run


def summary_markdown(result: dict) -> str:
    """Return the result table and the per-claim verdicts as Markdown."""
    joints = result['joints']
    names = [k for k in result if isinstance(result[k], dict) and 'per_seed' in result[k]]
    pair = 'observer' in names and 'filtered_diff' in names
    head = '| metric | joint | ' + ' | '.join(names) + ' |'
    if pair:
        head += ' observer / filtered_diff |'
    lines = [head, '|---|---|' + '---|' * (len(names) + pair)]
    units = {'pos_err_rms_deg': 'deg', 'vel_err_rms': 'rad/s', 'est_err_rms': 'rad/s',
             'dtau_rms': 'N m'}
    for key in METRIC_KEYS:
        for j, name in enumerate(joints):
            cells = [f'{result[e][key][j]:.4g} ± {result[e][key + "_std"][j]:.2g}'
                     for e in names]
            row = f'| {key} ({units[key]}) | {name} | ' + ' | '.join(cells) + ' |'
            if pair:
                o, f = result['observer'][key][j], result['filtered_diff'][key][j]
                # a diverged run's zero or NaN figure has no ratio
                ok = f != 0.0 and np.isfinite(o) and np.isfinite(f)
                row += f' {o / f:.3f} |' if ok else ' - |'
            lines.append(row)
    n = len(result['seeds'])
    lines += ['', f'Mean ± standard deviation over {n} seeds '
              f'({result["seeds"][0]}..{result["seeds"][-1]}).']
    if 'claims' in result:
        lines += ['', '| paper claim | joint | seeds where the observer is better | '
                  'holds on the mean |', '|---|---|---|---|']
        for c in result['claims'].values():
            for j, name in enumerate(joints):
                lines.append(f'| {c["claim"]} | {name} | {c["seeds_observer_better"][j]} / '
                             f'{c["seeds"]} | {"yes" if c["holds_on_mean"][j] else "no"} |')
    div = ', '.join(f'{e} {result[e]["diverged_runs"]}' for e in names)
    lines += ['', f'Diverged runs: {div}.']
    return '\n'.join(lines) + '\n'


def figures(runs: Dict[str, Run], out: Path) -> List[Path]:
    """
    Draw the counterparts of the paper's Figs. 2-4 for one seed.

    :param runs: ``{estimator: Run}`` of the same seed
    :param out: the folder to write PNGs into
    """
    plt = pyplot()

    paths = []
    fig, axes = plt.subplots(2, 1, figsize=(8, 6), sharex=True, sharey=True)
    for ax, (name, title) in zip(axes, (('filtered_diff', '(a) numerical differentiation'),
                                        ('observer', '(b) observer'))):
        run = runs[name]
        for j, joint in enumerate(run.joint_names):
            ax.plot(run.t_ctrl, run.tau[:, j], lw=0.7, label=joint)
        ax.set_title(f'Applied torque, {title}')
        ax.set_ylabel('torque (N m)')
        ax.grid(True, lw=0.3)
        ax.legend(loc='upper right')
    axes[-1].set_xlabel('time (s)')
    p = save_figure(fig, out / 'fig2_torques.png')
    paths.append(p)

    for fig_no, name, label in ((3, 'filtered_diff', 'numerical differentiation'),
                                (4, 'observer', 'observer')):
        run = runs[name]
        j = 0
        fig, axes = plt.subplots(2, 2, figsize=(10, 6), sharex=True)
        axes[0, 0].plot(run.t_ctrl, np.rad2deg(run.q_des[:, j]), 'k--', lw=1, label='desired')
        axes[0, 0].plot(run.t_ctrl, np.rad2deg(run.q_true[:, j]), lw=0.8, label='actual')
        axes[0, 0].set_ylabel('position (deg)')
        axes[0, 0].set_title('(a) desired vs. actual position')
        axes[0, 0].legend()
        axes[1, 0].plot(run.t_ctrl, np.rad2deg(run.q_true[:, j] - run.q_des[:, j]), lw=0.8)
        axes[1, 0].set_ylabel('position error (deg)')
        axes[1, 0].set_title('(b) position error')
        axes[0, 1].plot(run.t_ctrl, run.v_des[:, j], 'k--', lw=1, label='desired')
        axes[0, 1].plot(run.t_ctrl, run.v_true[:, j], lw=0.8, label='actual')
        axes[0, 1].plot(run.t_sample, run.v_est[:, j], lw=0.5, alpha=0.6, label='estimate')
        axes[0, 1].set_ylabel('velocity (rad/s)')
        axes[0, 1].set_title('(c) desired vs. actual velocity')
        axes[0, 1].legend()
        axes[1, 1].plot(run.t_ctrl, run.v_true[:, j] - run.v_des[:, j], lw=0.8)
        axes[1, 1].set_ylabel('velocity error (rad/s)')
        axes[1, 1].set_title('(d) velocity error')
        for ax in axes.flat:
            ax.grid(True, lw=0.3)
        for ax in axes[1]:
            ax.set_xlabel('time (s)')
        fig.suptitle(f'Trajectory tracking with the {label}, joint {run.joint_names[j]} '
                     f'(seed {run.seed})')
        p = save_figure(fig, out / f'fig{fig_no}_{name}_joint1.png')
        paths.append(p)
    return paths


def write_results(result: dict, out: Path, with_figures: bool = True) -> List[Path]:
    """Write metrics.json, summary.md and the figures into ``out``; return the paths."""
    out.mkdir(parents=True, exist_ok=True)
    runs = result.get('_runs', {})
    serial = {k: v for k, v in result.items() if not k.startswith('_')}
    paths = [out / 'metrics.json', out / 'summary.md']
    paths[0].write_text(json.dumps(finite_json(serial), indent=1, sort_keys=False) + '\n')
    paths[1].write_text(summary_markdown(result))
    if with_figures and 'observer' in runs and 'filtered_diff' in runs:
        paths += figures(runs, out)
    return paths


def finite_json(value):
    """Return ``value`` with every non-finite float as None (JSON has no inf or NaN)."""
    if isinstance(value, dict):
        return {k: finite_json(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [finite_json(v) for v in value]
    if isinstance(value, float) and not np.isfinite(value):
        return None
    return value


# -- figures ---------------------------------------------------------------------------------
def pyplot():
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    return plt


def save_figure(fig, path: Path) -> Path:
    """Lay ``fig`` out, write it as a 110 dpi PNG at ``path``, close it and return ``path``."""
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    pyplot().close(fig)
    return path
