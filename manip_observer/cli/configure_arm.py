"""``configure_arm``: a complete, commented parameter file for any fixed-base arm."""

import math
from pathlib import Path
import sys
import tempfile
from typing import Optional, Sequence

import numpy as np

from .. import exits
from ..bag.bagfile import BagError
from ..config.params import ConfigError, is_shipped_urdf, load_params
from ..config.tables import CONTROLLER, default, OBSERVER, SHARED
from ..config.writer import param_file_text, write_param_file
from ..core.model import ModelError
from ..estimators import NOMINAL_NOISE_STDDEV_DEG, NOMINAL_PERIOD
from ..runtime.pipeline import EFFORT_SOURCES
from ..studies import arm_config as ac

PROG = 'configure_arm'
USAGE = ('%(prog)s --urdf FILE [--joints J...] [--bag BAG] -o PARAMS.yaml\n'
         '       [--joint-states-topic T] [--effort-source command|joint_states]')
#: s after the first estimate at which the demonstration move starts, and the rest after it
MOVE_START = float(default(CONTROLLER, 'move_start'))
SETTLE = 2.0


def build_parser() -> exits.Parser:
    """Return the command-line parser."""
    p = exits.Parser(
        prog=PROG, usage=USAGE,
        description=('Write a complete, commented ROS 2 parameter file for an arm from its URDF: '
                     "urdf_path and joints; K_p, K_d and the estimators' gains by the any-arm "
                     'rule (manip_observer.studies.arms) at the largest loop bandwidth whose '
                     'values pass every check the nodes make (sampled stability, delay margins '
                     'with max_loop_delay and input_timeout, noise torque within the effort '
                     "limits); a demonstration quintic from the middle of each joint's range to "
                     'the middle + 0.25 x the range, within 0.8 of the URDF velocity and effort '
                     'limits (feed-forward with gravity), lengthened until the offline closed '
                     'loop on the file tracks it within 2 degrees; the sim arm starting at '
                     'mid-range; the '
                     "sensor's sigma and sample period measured from --bag (else the paper's "
                     "0.0818 degrees and 1/150 s). Every per-joint list has the arm's length. "
                     'Exit 2 with one line on a URDF or joint list it cannot configure, or when '
                     'no gains pass.'))
    p.add_argument('--urdf', metavar='FILE', required=True, help="the arm's URDF")
    p.add_argument('--joints', metavar='J', nargs='+',
                   help='the joints to configure (default every movable joint; needed when '
                        'the URDF has continuous, prismatic or mimic joints, e.g. a gripper)')
    p.add_argument('--bag', metavar='BAG',
                   help="a bag of the arm's joint states: sigma (the residual of a local cubic "
                        'fit) and the sample period (median stamp step) are measured from it')
    p.add_argument('--joint-states-topic', metavar='T', default='/joint_states',
                   help="the bag's joint states (default: %(default)s)")
    p.add_argument('--effort-source', choices=EFFORT_SOURCES,
                   default=default(OBSERVER, 'effort_source'),
                   help="the observer's effort_source (default: %(default)s)")
    p.add_argument('-o', '--output', metavar='PARAMS.yaml', required=True,
                   help='the parameter file to write')
    return p


def _sections(arm, rule: dict, omega: float, sensor: dict, move: tuple,
              effort_source: str) -> list:
    n = arm.nv
    start, goal, duration = move
    period = sensor['period']
    publish = ac.sim_publish_rate(period)
    gains = rule['estimators']
    zeros = [0.0] * n
    experiment_physics = 750.0 if abs(750.0 / publish - round(750.0 / publish)) < 1e-9 \
        else 1500.0
    shared = [
        (None, None, 'joints: the configured joints, in the order of every per-joint list'),
        ('urdf_path', str(Path(arm.source).resolve()), ''),
        ('joints', list(arm.joint_names), ''),
        ('rotor_inertia', [float(x) for x in arm.rotor_inertia],
         "kg m^2: the shipped PUMA's im1, im2" if is_shipped_urdf(arm.source)
         else 'kg m^2: none beyond the URDF inertias'),
        ('sample_period', period, f"s, the sensor's Delta ({sensor['source']})"),
        ('position_noise_stddev_deg', sensor['sigma_deg'],
         f"degrees, the sensor's sigma ({sensor['source']})"),
        ('model_params', '', "'' = the URDF's own values"),
        ('max_loop_delay', float(default(SHARED, 'max_loop_delay')),
         's: the extra loop delay the gains take twice over'),
        ('control_rate', float(default(SHARED, 'control_rate')),
         "Hz, the controller's timer"),
    ]
    sim = [
        ('publish_rate', publish, 'Hz, 1 / sample_period'),
        ('physics_rate', 1500.0, 'Hz, a multiple of publish_rate and control_rate'),
        ('noise_model', 'gaussian', 'of sigma position_noise_stddev_deg'),
        ('quantization_bits', 0, ''),
        ('seed', 0, ''),
        ('initial_position', [float(x) for x in start], "rad: the middle of each joint's range"),
        ('initial_velocity', zeros, 'rad/s'),
    ]
    observer = [
        ('estimator', 'observer', ''),
        (None, None, f'the gains by the any-arm rule at loop bandwidth {omega:.4g} rad/s (the '
                     "PUMA's sweep best scaled to it)"),
        ('gains', [gains['observer']] * n, '1/s, K of the observer'),
        ('kalman_gains', [gains['kalman']] * n, 'rad^2/s^5, S of kalman'),
        ('levant_gains', [gains['levant']] * n, 'rad/s^3, L of levant'),
        ('full_order_gains', [gains['full_order']] * n, '1/s, w of full_order'),
        ('friction_step', 'auto', ''),
        ('max_gap', float(default(OBSERVER, 'max_gap')), 's'),
        ('effort_source', effort_source, ''),
    ]
    controller = [
        ('control_trigger', 'estimate', 'a step on each estimate'),
        (None, None, f"K_p = M omega^2, K_d = 2 M omega at each joint's lightest effective "
                     f'inertia M, omega {omega:.4g} rad/s'),
        ('kp', rule['kp'], 'N m/rad'),
        ('kd', rule['kd'], 'N m s/rad'),
        ('fallback_gains', [gains['filtered_diff']] * n, '1/s, a of the own filtered_diff'),
        ('input_timeout', float(default(CONTROLLER, 'input_timeout')), 's'),
        ('hold_gain_scale', float(default(CONTROLLER, 'hold_gain_scale')), ''),
        ('on_stale_estimate', 'hold', ''),
        (None, None, f'the demonstration: a quintic to the middle + {ac.MOVE_SHARE:g} x the '
                     f'range, peak speed and feed-forward torque within {ac.SHARE:g} of the '
                     'limits'),
        ('trajectory', 'quintic', ''),
        ('goal_position', [float(x) for x in goal], 'rad'),
        ('move_start', MOVE_START, 's after the first estimate'),
        ('move_duration', float(duration), 's'),
        ('goal_effort_share', float(default(CONTROLLER, 'goal_effort_share')), ''),
        ('excitation_amplitude', [0.5] * n, 'rad'),
    ]
    experiment = [
        ('physics_rate', experiment_physics, 'Hz, the offline plant'),
        ('max_physics_step', 0.004, 's'),
        ('duration', float(round(MOVE_START + duration + SETTLE, 3)),
         's: the move and 2 s of rest after it'),
        ('seeds', 10, ''),
    ]
    return [('/**', shared), ('sim_arm', sim), ('observer', observer),
            ('controller', controller), ('run_experiment', experiment)]


def _header(arm, omega: float, sensor: dict, move: tuple, bound: float,
            error: Optional[np.ndarray] = None) -> list:
    start, goal, duration = move
    speed, torque = ac.feedforward_peak(arm, start, goal, duration)
    lines = [f'configure_arm: {Path(arm.source).name}, joints {" ".join(arm.joint_names)}',
             'Units: SI (rad, rad/s, N m, kg m^2, s, Hz).',
             "Every value below passes the controller's and the observer's start-up checks.",
             f"sensor: {sensor['source']}",
             f'loop bandwidth of the any-arm rule: {omega:.4g} rad/s (the largest of '
             f'{ac.BANDWIDTHS[0]:.4g} x 0.9^k that passes)',
             f'the move: {duration:g} s ({bound:g} s is the shortest within {ac.SHARE:g} of the '
             'limits); per joint: peak speed / velocity limit, peak feed-forward torque / '
             'effort limit' + (', offline tracking error (degrees, max)' if error is not None
                               else '') + ':']
    for k, (name, s, v, t, e) in enumerate(zip(arm.joint_names, speed, arm.velocity_limit,
                                               torque, arm.effort_limit)):
        track = f', {error[k]:.3g}' if error is not None else ''
        lines.append(f'  {name}: {s / v:.3f}, {t / e:.3f}{track}')
    return lines


def _track(arm, trial: Path, write, move: tuple) -> tuple:
    """Return the move lengthened until the offline loop tracks it, and its tracking error."""
    start, goal, duration = move
    for _ in range(ac.TRACK_TRIES):
        write((start, goal, duration), None)
        error = ac.tracking_error(trial)
        if float(np.max(error)) <= ac.TRACK_DEG:
            break
        duration = math.ceil(duration * ac.TRACK_STRETCH * 100.0 - 1e-9) / 100.0
    return (start, goal, duration), error


def _main(argv: Optional[Sequence[str]]) -> int:
    args = build_parser().parse_args(argv)
    output = Path(args.output)
    if output.is_dir():
        raise exits.BadInput(f'-o {output}: is a folder')
    arm = ac.check_urdf(args.urdf, args.joints)
    if args.bag:
        sigma_deg, period, count = ac.measure_bag(args.bag, arm.joint_names,
                                                  args.joint_states_topic)
        measured = period
        period = ac.snap_period(period, args.bag)
        if not sigma_deg > 0.0:
            raise exits.BadInput(f'{args.bag}: the joint states have no noise to measure '
                                 '(sigma 0)')
        sensor = {'sigma_deg': float(f'{sigma_deg:.4g}'), 'period': period,
                  'source': f'measured from {Path(args.bag).name}: {count} samples, median '
                            f'step {measured:.6g} s'}
    else:
        sensor = {'sigma_deg': NOMINAL_NOISE_STDDEV_DEG, 'period': NOMINAL_PERIOD,
                  'source': "the paper's"}
    move = ac.demonstration(arm)
    bound = move[2]
    last = ''
    with tempfile.TemporaryDirectory(prefix='configure_arm') as tmp:
        trial = Path(tmp) / 'params.yaml'
        for omega in ac.BANDWIDTHS:
            rule = ac.rule_gains(arm, omega)

            def text(m: tuple, error) -> tuple:
                return (_header(arm, omega, sensor, m, bound, error),
                        _sections(arm, rule, omega, sensor, m, args.effort_source))

            trial.write_text(param_file_text(*text(move, None)))
            try:
                ac.check_nodes(load_params(trial))
            except (ModelError, ValueError) as exc:
                last = str(exc).splitlines()[0]
                continue
            move, error = _track(arm, trial,
                                 lambda m, e: trial.write_text(param_file_text(*text(m, e))),
                                 move)
            header, sections = text(move, error)
            trial.write_text(param_file_text(header, sections))
            ac.check_nodes(load_params(trial))   # the values written, checked once more
            write_param_file(output, header, sections)
            kp = ', '.join(f'{x:g}' for x in rule['kp'])
            sys.stdout.write(f'wrote {output}: {arm.nv} joints, omega {omega:.4g} rad/s, kp '
                             f'[{kp}], move {move[2]:g} s (tracked within '
                             f'{float(np.max(error)):.3g} deg offline), sigma '
                             f'{sensor["sigma_deg"]:g} deg, sample_period '
                             f'{sensor["period"]:.6g} s\n')
            return exits.EXIT_OK
    raise exits.BadInput(f'{args.urdf}: no gains of the any-arm rule down to '
                         f'{ac.BANDWIDTHS[-1]:.3g} rad/s pass the checks (the last: {last})')


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Entry point of ``configure_arm``; returns the exit code (0 or 2)."""
    return exits.run(PROG, _main, argv, bad_input=(BagError, ConfigError, ModelError))


if __name__ == '__main__':
    sys.exit(main())
