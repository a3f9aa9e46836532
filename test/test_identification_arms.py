"""
identify on other arms than the PUMA: the Panda's stalled continuation rescued by the linear
optimum made physical, and a short, poorly excited UR5 recording kept near its URDF.
"""

from pathlib import Path
import sys

from manip_observer.cli import identify_model
from manip_observer.config.params import load_arm
from manip_observer.core.model_file import read_model_file
from manip_observer.ident.identification import check_physical, residual_rms
import numpy as np
import pytest

pytestmark = pytest.mark.timeout(300)


def test_a_stalled_continuation_is_rescued_by_the_physical_linear_optimum():
    # the Panda with every link x1.3, torques of random states with noise of the recorded
    # residuals' size: the linear optimum is not physical (light wrist links), and from the
    # continuation's start (the large weight's optimum) the solver stops at 2-4x the
    # true parameters' residual (1.8 N m on the shoulder against 0.49). Started also from the
    # linear optimum made physical, the better of the two reaches the true parameters' level.
    from manip_observer.ident import identification as ident
    from manip_observer.offline.mismatch import scale_links
    import sysconfig
    urdf = Path(sysconfig.get_paths()['purelib']) / 'cmeel.prefix' / 'share' / \
        'example-robot-data' / 'robots' / 'panda_description' / 'urdf' / 'panda.urdf'
    arm = load_arm(str(urdf), [f'panda_joint{i}' for i in range(1, 8)])
    reg = ident.Regressor(arm, np.full(7, 0.05), False, False)
    rng = np.random.default_rng(0)
    q = arm.configurations(150, seed=1)
    W = reg.matrix(q, rng.standard_normal(q.shape), rng.standard_normal(q.shape))
    truth, prior = reg.theta(scale_links(arm, 1.3)), reg.theta(arm)
    tau = (W @ truth).reshape(q.shape) + rng.standard_normal(q.shape) * np.array(
        [0.5, 0.5, 0.4, 0.3, 0.02, 0.04, 0.002])
    linear = np.linalg.lstsq(W, tau.ravel(), rcond=None)[0]
    assert not all(ident.is_physical(linear[10 * k:10 * k + 10]) for k in range(7))
    res = ident.fit(W, tau, reg, prior, 1e-4, ident.reference_scale(reg, prior))
    got, best = residual_rms(W, tau, res.theta), residual_rms(W, tau, truth)
    assert np.all(got <= 1.15 * best), (got, best)
    assert check_physical(reg.to_arm(res.theta, arm)) == ''


UR5 = next(Path(sys.prefix).glob('lib/python3*/site-packages/cmeel.prefix/share/'
                                 'example-robot-data/robots/ur_description/urdf/ur5_robot.urdf'),
           None)
UR5_BAG = Path(__file__).resolve().parent.parent / 'bags' / 'ur5_pd_gravity_sqlite3'


@pytest.mark.skipif(UR5 is None, reason='example-robot-data is not installed')
def test_a_short_poor_recording_of_another_arm_stays_near_its_urdf(tmp_path, capsys):
    # 3 s of the UR5 held by PD + gravity: six joints, hardly any excitation
    model = tmp_path / 'ur5.yaml'
    assert identify_model.main([str(UR5_BAG), '--urdf', str(UR5), '-o', str(model)]) == 0
    assert 'poor excitation' in capsys.readouterr().err
    doc = read_model_file(model)
    assert len(doc['joints']) == 6
    before, after = np.array(doc['torque_residual_rms_urdf']), np.array(
        doc['torque_residual_rms'])
    print(f'UR5 held-out residual (N m): URDF {before}, identified {after}, regularisation '
          f'{doc["regularisation"]}')
    # the weight chosen by validation keeps it from fitting the noise: no joint is worse than
    # with the URDF by more than 2 % (the weakest weight, 1e-4, makes the wrists 3-9x worse)
    assert np.all(after <= 1.02 * before)
    arm = load_arm(str(UR5), model_params=str(model))
    assert check_physical(arm) == ''
