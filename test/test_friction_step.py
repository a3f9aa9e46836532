"""The friction step: the shipped PUMA bag replayed is eq. (5) as printed; auto's choice."""

from pathlib import Path

import closed_forms as cf
from manip_observer.bag.bagfile import BagReader, ns_to_sec, stamp_to_ns
from manip_observer.cli.replay_bag import build_parser
from manip_observer.core.model import ArmModel, ModelError
from manip_observer.estimators import make_estimator
from manip_observer.offline.replay import replay, ReplaySettings
import numpy as np
import pytest

BAG = Path(__file__).resolve().parent.parent / 'bags' / 'puma_paper_sqlite3'
K = np.array([20.0, 30.0])   # 1/s, the paper's gains (the package's defaults on the PUMA)
JOINTS = ['shoulder', 'elbow']

#: a light joint with stiff friction: 0.002 kg m^2 about a vertical axis, 2 N m s/rad, i.e.
#: H^-1 f' = 1000 1/s, Delta H^-1 f' = 6.7 at 150 Hz (the explicit step diverges past 2)
STIFF_WRIST = """<robot name="stiff_wrist"><link name="base"/>
<link name="hand"><inertial><origin xyz="0 0 0"/><mass value="0.5"/>
<inertia ixx="0.001" ixy="0" ixz="0" iyy="0.001" iyz="0" izz="0.002"/></inertial></link>
<joint name="wrist" type="revolute"><parent link="base"/><child link="hand"/>
<axis xyz="0 0 1"/><limit lower="-2.9" upper="2.9" effort="12" velocity="2.6"/>
<dynamics damping="2.0"/></joint></robot>"""


def read_bag():
    """Return the bag's joint states (t, q) and effort commands (t, tau), in log-time order."""
    samples, commands = [], []
    with BagReader(BAG) as reader:
        for m in reader.messages(['/joint_states', '/effort_controller/commands']):
            msg = reader.deserialize(m.rawdata, m.msgtype)
            if m.topic == '/joint_states':
                order = [list(msg.name).index(j) for j in JOINTS]
                samples.append((ns_to_sec(stamp_to_ns(msg.header.stamp)),
                                np.asarray(msg.position, dtype=float)[order]))
            else:
                commands.append((ns_to_sec(m.timestamp), np.asarray(msg.data, dtype=float)))
    return samples, commands


def held_mean(times: np.ndarray, values: np.ndarray, t0: float, t1: float,
              before: np.ndarray) -> np.ndarray:
    """
    Return the time-weighted mean over [t0, t1] of the commands, each held from its time.

    Before the first command the arm is held: ``before`` (g(q)). Written here from the
    contract's words, not the package's HeldEffort.
    """
    total = np.zeros(2)
    first = max(int(np.searchsorted(times, t0, side='right')) - 1, 0)  # the one holding at t0
    for k in range(first, int(np.searchsorted(times, t1, side='left'))):
        end = times[k + 1] if k + 1 < len(times) else np.inf
        lo, hi = max(times[k], t0), min(end, t1)
        if hi > lo:
            total += values[k] * (hi - lo)
    if times[0] > t0:
        total += before * (min(times[0], t1) - t0)
    return total / (t1 - t0)


def eq5_transcription(samples, commands) -> np.ndarray:
    """
    Return eq. (5)'s estimates at every sample, from the paper's closed forms alone.

    x(i) = x(i-1) + K [q(i) - q(i-1)] + Delta [psi(i-1) - K x(i-1)], psi(i-1) =
    H^-1(q(i-1)) [tau(i-1) - C(q(i-1), x(i-1)) x(i-1) - F x(i-1) - g(q(i-1))], x(0) = 0.
    """
    times = np.array([t for t, _ in commands])
    values = np.array([tau for _, tau in commands])
    x = np.zeros(2)
    out = [x]
    for (t0, q0), (t1, q1) in zip(samples, samples[1:]):
        tau = held_mean(times, values, t0, t1, cf.g(q0))
        psi = np.linalg.solve(cf.H(q0), tau - cf.C(q0, x) @ x - cf.F @ x - cf.g(q0))
        x = x + K * (q1 - q0) + (t1 - t0) * (psi - K * x)
        out.append(x)
    return np.array(out)


def replayed(tmp_path, friction_step: str) -> tuple:
    """Return replay_bag's summary and estimates (one row per sample) with ``friction_step``."""
    params = tmp_path / f'{friction_step}.yaml'
    params.write_text('observer:\n  ros__parameters:\n    estimator: observer\n'
                      f'    friction_step: {friction_step}\n')
    out = tmp_path / f'out_{friction_step}'
    args = build_parser().parse_args([str(BAG), '-o', str(out), '--params', str(params)])
    # one bag, as replay_bag's main takes it
    summary = replay(ReplaySettings.from_options(args, input=args.input[0]))
    estimates = []
    with BagReader(out) as reader:
        for m in reader.messages(['/joint_states_estimated']):
            msg = reader.deserialize(m.rawdata, m.msgtype)
            estimates.append(np.asarray(msg.velocity, dtype=float))
    return summary, np.array(estimates)


@pytest.fixture(scope='module')
def transcription():
    samples, commands = read_bag()
    limits = np.array([np.max(np.abs(tau)) for _, tau in commands])
    assert np.max(limits) < 97.6     # within the URDF's effort limits: no command is clamped
    return eq5_transcription(samples, commands)


def test_the_replayed_puma_bag_is_eq_5_as_printed(tmp_path, transcription):
    summary, est = replayed(tmp_path, 'auto')
    assert summary['rejected'] == {} and summary['restarts'] == {}
    assert est.shape == transcription.shape and len(est) > 1600
    # Both sides compute the same law in float64 from the same stamps, positions and held
    # efforts; they differ by rounding only (Pinocchio's ABA against a 2 x 2 solve of the closed
    # forms, the URDF's H, C, g equal to those within 1e-13): a few ulp of |x| + Delta |psi|
    # (< 10 rad/s) per step, about 1e-14 rad/s, which the law's error dynamics contract by
    # 1 - (K + H^-1 F) Delta <= 0.87 per step, so they add up to at most ~1e-13 rad/s. 1e-9
    # leaves a margin of 10^4 and is still 10^6 below what the implicit step differs by.
    diff = float(np.max(np.abs(est - transcription)))
    print(f'auto: max |observer - eq. (5)| = {diff:.3g} rad/s')
    assert diff < 1e-9


def test_the_implicit_step_is_not_eq_5(tmp_path, transcription):
    # the same replay with the friction taken implicitly: the check above can fail
    _, est = replayed(tmp_path, 'implicit')
    diff = float(np.max(np.abs(est - transcription)))
    print(f'implicit: max |observer - eq. (5)| = {diff:.3g} rad/s')
    assert diff > 1e-3


def test_auto_takes_the_explicit_step_on_the_puma(arm):
    for name in ('observer', 'full_order'):
        est = make_estimator(name, arm)
        # H^-1 F of the PUMA over its joint range: about 5 1/s, Delta = 1/150 s
        assert 0.02 < est.friction_figure() < 0.05
        assert est.friction_step == 'explicit'
        assert est.describe() == (f'friction step explicit (max Δ·λ(H⁻¹f′) = '
                                  f'{est.friction_figure():.2f})')


@pytest.mark.parametrize('name', ['observer', 'full_order'])
def test_auto_takes_the_implicit_step_on_a_stiff_light_joint(name):
    arm = ArmModel.from_urdf_string(STIFF_WRIST)
    est = make_estimator(name, arm, [20.0])
    assert est.friction_figure() == pytest.approx(2.0 / 0.002 / 150.0, rel=1e-12)
    assert est.friction_step == 'implicit'
    assert make_estimator(name, arm, [20.0], friction_step='implicit').friction_step == \
        'implicit'
    # asked for, the explicit step is refused there in one line
    with pytest.raises(ModelError, match=r"gains \(w \+ H\^-1 f'\)|gains \(K \+ H\^-1 f'\)") \
            as exc:
        make_estimator(name, arm, [20.0], friction_step='explicit')
    assert '\n' not in str(exc.value) and 'friction_step explicit' in str(exc.value)


def test_auto_never_takes_an_unstable_explicit_step(arm):
    # K Delta = 0.99 passes the implicit step's check; (K + H^-1 F) Delta > 1 does not pass the
    # explicit one's: auto takes the implicit step, explicit is refused
    k = [0.99 * 150.0, 30.0]
    assert make_estimator('observer', arm, k).friction_step == 'implicit'
    with pytest.raises(ModelError, match='friction_step explicit'):
        make_estimator('observer', arm, k, friction_step='explicit')


def test_an_unknown_friction_step_is_refused_in_one_line(arm):
    with pytest.raises(ModelError, match='observer: friction_step must be one of explicit, '
                                         "implicit, auto, got 'backward'"):
        make_estimator('observer', arm, friction_step='backward')
