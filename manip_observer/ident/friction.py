"""
The friction model of each joint, chosen by held-out residual after the rigid-body fit.

:func:`~manip_observer.ident.identification.identify` fits the links, the rotor inertia and a
viscous + smooth Coulomb friction with a fixed v_s (linear in its parameters). On a real arm
the friction's shape matters where the velocity crosses zero, and the wrist's inertia is so
small that its friction dominates there. So, per joint, the torque the identified rigid body
leaves, r = tau - (H a + C v + g), is fitted against the joint's own velocity by each of

- ``coulomb``: F v + F_c tanh(v / v_s) + offset, v_s fitted;
- ``stribeck``: F v + (F_c + F_e exp(-(v / v_st)^2)) tanh(v / v_s) + offset;
- ``sigmoid``: F v + phi1 / (1 + exp(-phi2 (v + phi3))) - phi1 / (1 + exp(-phi2 phi3)) +
  offset (Gaz et al. 2019, the Panda's published form, with a viscous part and an offset);

on the fit part; the one with the lowest RMS on the held-out part wins, against the rigid-body
fit's own friction too (``fit``: kept where no model explains the held-out part better, e.g. a
short recording that barely moves a joint), a model with more parameters only when it is
:data:`PARSIMONY` better. Each fit is a small bounded least-squares problem from a few starts
(v_s, v_st and phi2 on log scales).
"""

from dataclasses import dataclass, field
from typing import Dict, List, Optional, Sequence

import numpy as np
from scipy import optimize

from ..core.model import ArmModel, gaussian, logistic

#: the models, fewest parameters first
FRICTION_MODELS = ('coulomb', 'stribeck', 'sigmoid')
#: a model with more parameters is chosen over a simpler one only when its held-out RMS is
#: below this share of the simpler one's
PARSIMONY = 0.99
#: rad/s: the range of v_s and v_st
VELOCITY_RANGE = (1e-3, 2.0)
#: s/rad: the range of phi2
SIGMOID_SHARPNESS = (0.1, 1e3)


def evaluate(model: str, p: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Return the friction torque (N m) of ``model`` with its parameters ``p`` at ``v``."""
    if model == 'coulomb':
        f_v, f_c, log_vs, off = p
        return f_v * v + f_c * np.tanh(v / np.exp(log_vs)) + off
    if model == 'stribeck':
        f_v, f_c, f_e, log_vs, log_vst, off = p
        return (f_v * v + (f_c + f_e * gaussian(v / np.exp(log_vst)))
                * np.tanh(v / np.exp(log_vs)) + off)
    f_v, phi1, log_phi2, phi3, off = p
    phi2 = np.exp(log_phi2)
    return f_v * v + phi1 * (logistic(phi2 * (v + phi3)) - logistic(phi2 * phi3)) + off


def _bounds(model: str, offset: bool) -> tuple:
    lo_v, hi_v = np.log(VELOCITY_RANGE)
    # without an offset its parameter is held (within rounding) at 0
    off = np.inf if offset else 1e-12
    if model == 'coulomb':
        return [0.0, 0.0, lo_v, -off], [np.inf, np.inf, hi_v, off]
    if model == 'stribeck':
        return [0.0, 0.0, 0.0, lo_v, lo_v, -off], [np.inf] * 3 + [hi_v, hi_v, off]
    lo_s, hi_s = np.log(SIGMOID_SHARPNESS)
    return [0.0, 0.0, lo_s, -0.5, -off], [np.inf, np.inf, hi_s, 0.5, off]


def _starts(model: str, scale: float) -> List[np.ndarray]:
    out = []
    for vs in (0.01, 0.05, 0.2):
        if model == 'coulomb':
            out.append(np.array([0.0, scale, np.log(vs), 0.0]))
        elif model == 'stribeck':
            out.append(np.array([0.0, scale, 0.5 * scale, np.log(vs), np.log(4.0 * vs), 0.0]))
        else:
            out.append(np.array([0.0, 2.0 * scale, np.log(1.0 / vs), 0.0, 0.0]))
    return out


@dataclass
class JointFriction:
    """One joint's friction fits: per model its parameters and held-out RMS, and the choice."""

    joint: str
    params: Dict[str, np.ndarray] = field(default_factory=dict)
    heldout_rms: Dict[str, float] = field(default_factory=dict)
    chosen: str = 'coulomb'
    slope_at_rest: float = 0.0     # N m s/rad, d f / d v at v = 0 of the chosen model


def fit_joint(joint: str, v_fit: np.ndarray, r_fit: np.ndarray, v_hold: np.ndarray,
              r_hold: np.ndarray, models: Sequence[str] = FRICTION_MODELS,
              offset: bool = True, kept: Optional[np.ndarray] = None) -> JointFriction:
    """
    Fit each model to one joint's residual torque and choose by held-out RMS.

    :param joint: the joint's name
    :param v_fit: rad/s, the fit part's velocities
    :param r_fit: N m, the torque the rigid body leaves there
    :param v_hold: rad/s, the held-out part's velocities
    :param r_hold: N m, the torque the rigid body leaves there
    :param models: the candidates, fewest parameters first
    :param offset: fit a constant offset (False: held at 0)
    :param kept: N m, the held-out part's friction of the rigid-body fit, the candidate ``fit``
        (None: not a candidate)
    """
    out = JointFriction(joint)
    candidates = list(models)
    if kept is not None:
        out.heldout_rms['fit'] = float(np.sqrt(np.mean((r_hold - kept) ** 2)))
        candidates.insert(0, 'fit')
    scale = max(float(np.std(r_fit)), 1e-6)
    for model in models:
        lo, hi = _bounds(model, offset)
        best = None
        for start in _starts(model, scale):
            x0 = np.clip(start, lo, hi)
            sol = optimize.least_squares(lambda p: evaluate(model, p, v_fit) - r_fit, x0,
                                         bounds=(lo, hi), x_scale='jac', max_nfev=400)
            if best is None or sol.cost < best.cost:
                best = sol
        out.params[model] = best.x
        resid = r_hold - evaluate(model, best.x, v_hold)
        out.heldout_rms[model] = float(np.sqrt(np.mean(resid ** 2)))
    chosen = candidates[0]
    for model in candidates[1:]:
        if out.heldout_rms[model] < PARSIMONY * out.heldout_rms[chosen]:
            chosen = model
    out.chosen = chosen
    if chosen != 'fit':
        h = 1e-7
        out.slope_at_rest = float((evaluate(chosen, out.params[chosen], np.array([h]))[0]
                                   - evaluate(chosen, out.params[chosen], np.array([-h]))[0])
                                  / (2.0 * h))
    return out


def apply(arm: ArmModel, fits: Sequence[JointFriction]) -> None:
    """Put each joint's chosen friction into ``arm`` (joint order of ``arm``; ``fit``: kept)."""
    n = arm.nv
    f_v, f_c = arm.F.copy(), arm.coulomb.copy()
    vs, off = arm.coulomb_velocity.copy(), arm.offset.copy()
    stribeck = np.zeros((2, n))
    stribeck[1] = 0.1
    sigmoid = np.zeros((3, n))
    for k, fit in enumerate(fits):
        if fit.chosen == 'fit':
            continue
        p = fit.params[fit.chosen]
        if fit.chosen == 'coulomb':
            f_v[k], f_c[k], vs[k], off[k] = p[0], p[1], np.exp(p[2]), p[3]
        elif fit.chosen == 'stribeck':
            f_v[k], f_c[k], vs[k], off[k] = p[0], p[1], np.exp(p[3]), p[5]
            stribeck[:, k] = p[2], np.exp(p[4])
        else:
            f_v[k], off[k] = p[0], p[4]
            sigmoid[:, k] = p[1], np.exp(p[2]), p[3]
    arm.set_friction(f_v, f_c, vs, off)
    arm.set_stribeck_friction(*stribeck)
    arm.set_sigmoid_friction(*sigmoid)


def select(arm: ArmModel, q: np.ndarray, v: np.ndarray, a: np.ndarray, tau: np.ndarray,
           split: int, models: Sequence[str] = FRICTION_MODELS,
           offset: bool = True) -> List[JointFriction]:
    """
    Fit and choose every joint's friction on the residual of ``arm``'s rigid body; apply it.

    :param arm: the identified model (its friction is replaced)
    :param q: rad, (N, n) smoothed positions
    :param v: rad/s, (N, n) their velocities
    :param a: rad/s^2, (N, n) their accelerations
    :param tau: N m, (N, n) the smoothed effort
    :param split: the first held-out sample (samples before it are fitted)
    :param models: the candidates
    :param offset: fit a constant offset per joint (False: held at 0)
    :returns: per joint, its fits (``arm``'s friction set to the chosen ones)
    """
    own = np.array([arm.friction(v_i) for v_i in v])     # the rigid-body fit's friction
    # the torque the rigid body leaves: inverse_dynamics holds that friction, added back
    r = tau - np.array([arm.inverse_dynamics(q_i, v_i, a_i) for q_i, v_i, a_i in zip(q, v, a)]) \
        + own
    hold = slice(split, None) if split < q.shape[0] else slice(0, None)
    fits = [fit_joint(name, v[:split, k], r[:split, k], v[hold, k], r[hold, k], models,
                      offset, own[hold, k]) for k, name in enumerate(arm.joint_names)]
    for fit, slope in zip(fits, arm.friction_derivative(np.zeros(arm.nv))):
        if fit.chosen == 'fit':
            fit.slope_at_rest = float(slope)
    apply(arm, fits)
    return fits
