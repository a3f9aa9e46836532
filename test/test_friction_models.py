"""The friction model per joint, chosen by held-out residual: the right shape wins."""

from manip_observer.ident import friction
import numpy as np
import pytest


def velocities(n: int = 2000, seed: int = 0) -> np.ndarray:
    """Return an excitation-like velocity record crossing zero often (rad/s)."""
    t = np.linspace(0.0, 20.0, n)
    rng = np.random.default_rng(seed)
    return 0.6 * np.sin(1.3 * t) + 0.3 * np.sin(3.1 * t + 1.0) + 0.01 * rng.standard_normal(n)


def split_fit(v: np.ndarray, r: np.ndarray, **kw) -> friction.JointFriction:
    k = int(0.7 * v.size)
    return friction.fit_joint('j', v[:k], r[:k], v[k:], r[k:], **kw)


@pytest.mark.parametrize('truth, model, p', [
    ('coulomb', 'coulomb', np.array([0.2, 0.3, np.log(0.1), 0.02])),
    ('sigmoid', 'sigmoid', np.array([0.0, 0.56489, np.log(10.336), 0.0035526, 0.0])),
    ('stribeck', 'stribeck', np.array([0.1, 0.2, 0.4, np.log(0.02), np.log(0.15), 0.0])),
])
def test_the_model_that_made_the_data_is_chosen_and_its_slope_found(truth, model, p):
    v = velocities()
    rng = np.random.default_rng(1)
    r = friction.evaluate(model, p, v) + 0.005 * rng.standard_normal(v.size)   # N m
    fit = split_fit(v, r)
    h = 1e-7
    slope = (friction.evaluate(model, p, np.array([h]))[0]
             - friction.evaluate(model, p, np.array([-h]))[0]) / (2 * h)
    print(truth, fit.chosen, fit.heldout_rms, fit.slope_at_rest, slope)
    assert fit.chosen == truth
    assert fit.heldout_rms[truth] < 0.006                       # the noise's 0.005
    assert fit.slope_at_rest == pytest.approx(slope, rel=0.25)


def test_without_an_offset_none_is_fitted():
    v = velocities()
    r = friction.evaluate('coulomb', np.array([0.2, 0.3, np.log(0.1), 0.05]), v)
    with_offset = split_fit(v, r)
    without = split_fit(v, r, offset=False)
    assert with_offset.params['coulomb'][3] == pytest.approx(0.05, abs=1e-3)
    assert abs(without.params['coulomb'][3]) < 1e-9
    assert without.heldout_rms['coulomb'] > 10.0 * with_offset.heldout_rms['coulomb']
