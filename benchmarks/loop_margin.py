#!/usr/bin/env python3
"""
The live loop's delay margin per estimator, at the paper's gains and at the live ones.

The margin is the extra command delay (beyond the sample's age, the 4 ms command hold and
2 ms of transport) the sampled loop of eq. (6) takes before it goes unstable
(:func:`manip_observer.runtime.loop_margin.delay_margin`), the worst joint over the joint range.
The controller's fallback filtered differentiation is the loop while the watchdog holds (at
``hold_gain_scale``). Prints a Markdown table (docs/performance.md quotes it).

usage: benchmarks/loop_margin.py [--params YAML ...]
"""

import argparse
import math

from manip_observer.config.params import load_arm, load_params, node_params
from manip_observer.config.paths import share_file
from manip_observer.estimators.kalman import DEFAULT_JERK_DENSITY
from manip_observer.runtime.loop_margin import LINEAR_ESTIMATORS, worst_margin

GAINS = {'observer': 'gains', 'filtered_diff': 'gains', 'kalman': 'kalman_gains'}


def main() -> None:
    """Print the table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    parser.add_argument('--params', nargs='+', default=[str(share_file('paper.yaml')),
                                                         str(share_file('manip_observer.yaml'))])
    args = parser.parse_args()
    print('| parameter file | kp | kd | loop | estimator gains | margin (ms) | joint |')
    print('|---|---|---|---|---|---|---|')
    for path in args.params:
        params = load_params(path)
        shared, obs, ctl = (node_params(params, n) for n in ('**', 'observer', 'controller'))
        arm = load_arm(shared.get('urdf_path') or '', shared.get('joints') or None)
        sigma = math.radians(shared.get('position_noise_stddev_deg', 0.0818))
        period, rate = shared.get('sample_period', 1 / 150), ctl.get('control_rate', 250.0)
        kp, kd = ctl['kp'], ctl['kd']
        scale = ctl.get('hold_gain_scale', 0.5)
        rows = []
        for est in LINEAR_ESTIMATORS:
            default = [DEFAULT_JERK_DENSITY] if est == 'kalman' else [20.0, 30.0]
            gains = obs.get(GAINS[est]) or default
            gains = gains * arm.nv if len(gains) == 1 else gains
            rows.append((f'tracking on {est}', est, gains, 1.0))
        rows.append((f'holding ({scale:g} x gains) on the fallback', 'filtered_diff',
                     ctl.get('fallback_gains') or [20.0, 30.0], scale))
        for label, est, gains, s in rows:
            margin, j = worst_margin(arm, [k * s for k in kp], [k * s for k in kd], est, gains,
                                     period, rate, sigma)
            print(f'| {path.rsplit("/", 1)[-1]} | {kp} | {kd} | {label} | {gains} | '
                  f'{margin * 1e3:.1f} | {arm.joint_names[j]} |')


if __name__ == '__main__':
    main()
