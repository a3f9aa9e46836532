"""
Plants that differ from the model: the model-mismatch cases of the closed-loop study.

The estimators and the controller keep the nominal model (the URDF's, with its rotor inertia);
the simulated arm, the plant, is built here from that nominal model with one thing off:

- every link's mass and rotational inertia scaled (centres of mass kept): H, C and g of the
  links scale by the factor, the rotor inertia does not;
- a payload: a point mass on the last link, at a stated point of its joint frame;
- the viscous friction F scaled;
- an unmodelled Coulomb friction, smooth near zero: tau_c = -F_c tanh(q' / v_s) per joint, a
  plant-side torque (:class:`CoulombFriction`, given to :class:`~manip_observer.core.plant.Plant`
  as its ``extra_torque``), not a change of the model's friction;
- the rotor inertia (``model.armature``) scaled;
- the arm in sea water: buoyancy, added mass and drag of ``config/underwater.yaml``
  (:mod:`manip_observer.core.hydro`).

:data:`CASES` maps a case name to its :class:`PlantCase` (what is off and by how much, and a
one-line description); :func:`plant_for` builds the plant of a case from the nominal arm as a
:class:`MismatchedPlant` (its ArmModel, its water and its extra torque), the three things
:class:`~manip_observer.core.plant.Plant` takes. No ROS here.
"""

from dataclasses import dataclass
from typing import Callable, Dict, Optional, Sequence, Tuple

import numpy as np
import pinocchio as pin

from ..config.params import load_params, node_params
from ..config.paths import share_file
from ..core.hydro import HydroParams
from ..core.model import ArmModel, ModelError


#: kg, the payload of the ``payload`` case
PAYLOAD_MASS = 2.0


#: m, where the payload sits in the last joint's frame: the PUMA forearm's tip, 0.4318 m along
#: the link (PUMA-560 link 3's length, the same as the shipped URDF's upper arm, 0.432 m)
PAYLOAD_POINT = (0.4318, 0.0, 0.0)


#: the Coulomb level of the ``coulomb`` case as a fraction of the viscous torque F_j v_ref
COULOMB_FRACTION = 0.25


#: rad/s, the reference speed v_ref of the Coulomb level (the move's peak joint speeds on the
#: paper's trajectory are 0.63 and 0.94 rad/s)
COULOMB_REFERENCE_SPEED = 1.0


#: rad/s, v_s of tanh(q' / v_s): the Coulomb torque reaches 76 % of its level at v_s
COULOMB_SMOOTHING_SPEED = 0.01


@dataclass(frozen=True)
class PlantCase:
    """
    One way the plant differs from the nominal model (the defaults: not at all).

    :param description: one line, for tables
    :param mass_scale: every link's mass and rotational inertia times this (> 0)
    :param payload_mass: kg, a point mass on the last link
    :param payload_point: m, x y z of the payload in the last joint's frame
    :param friction_scale: the viscous friction F times this (>= 0)
    :param coulomb_fraction: Coulomb level F_c,j = this x F_j x :data:`COULOMB_REFERENCE_SPEED`
    :param rotor_scale: the rotor inertia times this (>= 0)
    :param water: the arm in sea water (``config/underwater.yaml``)
    :param published_friction: a name of :data:`PUBLISHED_FRICTION`: the plant's friction is
        that published identified friction instead of the nominal's (the arm's joints must be
        the ones it was published for)
    """

    description: str
    mass_scale: float = 1.0
    payload_mass: float = 0.0
    payload_point: Tuple[float, float, float] = PAYLOAD_POINT
    friction_scale: float = 1.0
    coulomb_fraction: float = 0.0
    rotor_scale: float = 1.0
    water: bool = False
    published_friction: str = ''


#: published identified joint friction: name -> (joints, phi1 (N m), phi2 (s/rad), phi3 (rad/s))
#: of the shifted sigmoid phi1 / (1 + exp(-phi2 (v + phi3))) - phi1 / (1 + exp(-phi2 phi3)).
#: ``gaz_panda``: the Franka Emika Panda, C. Gaz, M. Cognetti, A. Oliva, P. Robuffo Giordano,
#: A. De Luca, "Dynamic Identification of the Franka Emika Panda Robot With Retrieval of
#: Feasible Parameters Using Penalty-Based Optimization", IEEE RA-L 4(4), 2019 (the values of
#: the authors' published model, FrankaEmikaPandaDynModel). Its slope at rest is 1.3-1.5
#: N m s/rad on joints 6 and 7, whose effective inertia is a few 10^-3 kg m^2. (The same
#: paper's identified link inertias are those of example-robot-data's panda.urdf.)
PUBLISHED_FRICTION: Dict[str, tuple] = {
    'gaz_panda': (tuple(f'panda_joint{i}' for i in range(1, 8)),
                  (0.54615, 0.87224, 0.64068, 1.2794, 0.83904, 0.30301, 0.56489),
                  (5.1181, 9.0657, 10.136, 5.5903, 8.3469, 17.133, 10.336),
                  (0.039533, 0.025882, -0.04607, 0.036194, 0.026226, -0.021047, 0.0035526)),
}


def _mass_case(scale: float) -> PlantCase:
    return PlantCase(f'every link mass and inertia x{scale:g}', mass_scale=scale)


#: the study's cases, in table order; ``nominal`` is the exact model
CASES: Dict[str, PlantCase] = {
    'nominal': PlantCase('the exact model'),
    **{f'mass_x{s:g}': _mass_case(s)
       for s in (0.7, 0.8, 0.9, 0.95, 0.98, 1.02, 1.05, 1.1, 1.2, 1.3)},
    'payload': PlantCase(f'{PAYLOAD_MASS:g} kg point mass at the tip of the last link '
                         f'({PAYLOAD_POINT[0]:g} m along it)', payload_mass=PAYLOAD_MASS),
    'friction_x0.5': PlantCase('viscous friction x0.5', friction_scale=0.5),
    'friction_x2': PlantCase('viscous friction x2', friction_scale=2.0),
    'coulomb': PlantCase(f'unmodelled Coulomb friction F_c = {COULOMB_FRACTION:g} F x '
                         f'{COULOMB_REFERENCE_SPEED:g} rad/s, tanh(v / '
                         f'{COULOMB_SMOOTHING_SPEED:g} rad/s)',
                         coulomb_fraction=COULOMB_FRACTION),
    'rotor_x0.5': PlantCase('rotor inertia x0.5', rotor_scale=0.5),
    'rotor_x1.5': PlantCase('rotor inertia x1.5', rotor_scale=1.5),
    'gaz_friction': PlantCase("the Panda's published identified friction (Gaz et al. 2019: "
                              'a shifted sigmoid per joint, no viscous term); Panda only',
                              published_friction='gaz_panda'),
    'water': PlantCase('in sea water (config/underwater.yaml: buoyancy, added mass, drag)',
                       water=True),
}


class CoulombFriction:
    """
    A smooth Coulomb friction torque, tau_c = -F_c tanh(q' / v_s) per joint (N m).

    Called as ``friction(q, v)``, the signature of a plant's extra torque.
    """

    def __init__(self, level: Sequence[float], smoothing_speed: float = COULOMB_SMOOTHING_SPEED):
        """
        Set the friction.

        :param level: N m per joint, F_c >= 0
        :param smoothing_speed: rad/s, v_s > 0
        :raises ModelError: on a negative level or a non-positive speed
        """
        self.level = np.asarray(level, dtype=float).copy()
        if not (np.all(np.isfinite(self.level)) and np.all(self.level >= 0.0)):
            raise ModelError(f'coulomb level: must be finite and >= 0 N m, got {self.level}')
        if not smoothing_speed > 0.0:
            raise ModelError(f'coulomb smoothing speed: must be > 0 rad/s, got {smoothing_speed}')
        self.smoothing_speed = float(smoothing_speed)

    def __call__(self, q: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Return the friction torque (N m) at joint velocities ``v`` (rad/s)."""
        return -self.level * np.tanh(np.asarray(v) / self.smoothing_speed)

    def slope(self) -> np.ndarray:
        """Return the largest d(-tau_c)/dq' per joint, F_c / v_s at rest (N m s/rad)."""
        return self.level / self.smoothing_speed


@dataclass
class MismatchedPlant:
    """
    The plant of a case: what :class:`~manip_observer.core.plant.Plant` takes.

    :param name: the case's name
    :param case: the case
    :param arm: the plant's model in air (its own Pinocchio model; the nominal one is untouched)
    :param hydro: the water around it, or None (in air)
    :param extra_torque: ``f(q, v) -> N m`` added to the effort at every stage, or None
    """

    name: str
    case: PlantCase
    arm: ArmModel
    hydro: Optional[HydroParams] = None
    extra_torque: Optional[Callable[[np.ndarray, np.ndarray], np.ndarray]] = None


def _copy(arm: ArmModel, model: pin.Model, what: str) -> ArmModel:
    out = ArmModel(model, arm.joint_names, f'{arm.source} ({what})')
    out.F = arm.F.copy()
    out.effort_limit = arm.effort_limit.copy()
    out.rotor_inertia = np.asarray(arm.rotor_inertia, dtype=float).copy()
    return out


def scale_links(arm: ArmModel, scale: float, last_only: bool = False) -> ArmModel:
    """
    Return a copy of ``arm`` with every link's mass and rotational inertia times ``scale``.

    Centres of mass are kept, so H's link part, C and g scale by ``scale``; the rotor inertia
    (``model.armature``) and the friction do not change.

    :param arm: the nominal model
    :param scale: > 0
    :param last_only: the last link only (a payload the model does not know about)
    :raises ModelError: on a non-positive scale
    """
    if not scale > 0.0:
        raise ModelError(f'mass scale: must be > 0, got {scale}')
    model = pin.Model(arm.model)
    for jid in ([model.njoints - 1] if last_only else range(1, model.njoints)):
        inert = model.inertias[jid]
        model.inertias[jid] = pin.Inertia(inert.mass * scale, inert.lever.copy(),
                                          inert.inertia * scale)
    return _copy(arm, model, f'{"last link" if last_only else "links"} x{scale:g}')


def with_payload(arm: ArmModel, mass: float, point: Sequence[float]) -> ArmModel:
    """
    Return a copy of ``arm`` with a point mass on its last link.

    :param arm: the nominal model
    :param mass: kg, >= 0
    :param point: m, x y z in the last joint's frame
    :raises ModelError: on a negative mass or a point that is not three finite numbers
    """
    p = np.asarray(point, dtype=float).ravel()
    if not mass >= 0.0 or p.size != 3 or not np.all(np.isfinite(p)):
        raise ModelError(f'payload: mass must be >= 0 kg and the point x y z, got {mass}, '
                         f'{list(point)}')
    model = pin.Model(arm.model)
    jid = model.njoints - 1
    model.inertias[jid] = model.inertias[jid] + pin.Inertia(float(mass), p, np.zeros((3, 3)))
    return _copy(arm, model, f'payload {mass:g} kg')


def scale_friction(arm: ArmModel, scale: float) -> ArmModel:
    """Return a copy of ``arm`` whose viscous friction F is ``scale`` (>= 0) times the nominal."""
    if not scale >= 0.0:
        raise ModelError(f'friction scale: must be >= 0, got {scale}')
    out = _copy(arm, pin.Model(arm.model), f'friction x{scale:g}')
    out.F = arm.F * scale
    return out


def scale_rotor_inertia(arm: ArmModel, scale: float) -> ArmModel:
    """Return a copy of ``arm`` whose rotor inertia is ``scale`` (>= 0) times the nominal."""
    if not scale >= 0.0:
        raise ModelError(f'rotor inertia scale: must be >= 0, got {scale}')
    out = _copy(arm, pin.Model(arm.model), f'rotor inertia x{scale:g}')
    out.set_rotor_inertia((np.asarray(arm.rotor_inertia, dtype=float) * scale).tolist())
    return out


def coulomb_level(arm: ArmModel, fraction: float = COULOMB_FRACTION,
                  reference_speed: float = COULOMB_REFERENCE_SPEED) -> np.ndarray:
    """
    Return the Coulomb level F_c per joint (N m): ``fraction`` of the viscous torque at a speed.

    :param arm: the nominal model (its F, N m s/rad)
    :param fraction: F_c,j / (F_j v_ref)
    :param reference_speed: rad/s, v_ref
    """
    return fraction * arm.F * reference_speed


def underwater_params(path: Optional[str] = None) -> HydroParams:
    """
    Return the water of ``config/underwater.yaml`` (its ``sim_arm`` section).

    :param path: another parameter file of that layout
    :raises ConfigError: on an unreadable file
    """
    params = load_params(path or share_file('underwater.yaml'))
    return HydroParams.from_mapping(node_params(params, 'sim_arm'))


def plant_for(case: 'str | PlantCase', nominal: ArmModel,
              water: Optional[HydroParams] = None) -> MismatchedPlant:
    """
    Build the plant of ``case`` from the nominal model.

    The changes of a case are applied in this order: link scale, payload, friction, rotor
    inertia; Coulomb friction and water come beside the model.

    :param case: a name of :data:`CASES` or a :class:`PlantCase`
    :param nominal: the model the estimators and the controller keep (not modified)
    :param water: the water of a ``water`` case (default :func:`underwater_params`)
    :raises ModelError: on an unknown case name or an unusable value
    """
    if isinstance(case, str):
        if case not in CASES:
            raise ModelError(f'mismatch case: unknown {case!r} (known: {", ".join(CASES)})')
        name, spec = case, CASES[case]
    else:
        name, spec = 'custom', case
    arm = nominal.fork()
    arm.rotor_inertia = np.asarray(nominal.rotor_inertia, dtype=float).copy()
    if spec.mass_scale != 1.0:
        arm = scale_links(arm, spec.mass_scale)
    if spec.payload_mass:
        arm = with_payload(arm, spec.payload_mass, spec.payload_point)
    if spec.friction_scale != 1.0:
        arm = scale_friction(arm, spec.friction_scale)
    if spec.rotor_scale != 1.0:
        arm = scale_rotor_inertia(arm, spec.rotor_scale)
    if spec.published_friction:
        arm = published_friction(arm, spec.published_friction)
    extra = CoulombFriction(coulomb_level(nominal, spec.coulomb_fraction)) \
        if spec.coulomb_fraction else None
    hydro = (water or underwater_params()) if spec.water else None
    return MismatchedPlant(name, spec, arm, hydro, extra)


#: the cases a study runs by default: those that apply to any arm (a published friction is
#: for the arm it was published for, run when named)
DEFAULT_CASES = tuple(name for name, case in CASES.items() if not case.published_friction)


def published_friction(arm: ArmModel, name: str) -> ArmModel:
    """
    Return a fork of ``arm`` whose friction is the published one ``name`` alone.

    :param arm: the nominal model; its joints must be those the friction was published for
    :param name: a key of :data:`PUBLISHED_FRICTION`
    :raises ModelError: on an unknown name or other joints
    """
    if name not in PUBLISHED_FRICTION:
        raise ModelError(f'published friction: unknown {name!r} '
                         f'(known: {", ".join(PUBLISHED_FRICTION)})')
    joints, phi1, phi2, phi3 = PUBLISHED_FRICTION[name]
    if sorted(arm.joint_names) != sorted(joints):
        raise ModelError(f'published friction {name}: for joints {", ".join(joints)}; the model '
                         f'has {", ".join(arm.joint_names)}')
    order = [joints.index(j) for j in arm.joint_names]
    out = arm.fork()
    out.rotor_inertia = np.asarray(arm.rotor_inertia, dtype=float).copy()
    out.set_friction(np.zeros(arm.nv))
    out.set_sigmoid_friction(*(np.asarray(p)[order] for p in (phi1, phi2, phi3)))
    return out


__all__ = ['CASES', 'DEFAULT_CASES', 'PlantCase', 'MismatchedPlant', 'CoulombFriction',
           'plant_for',
           'scale_links', 'with_payload', 'scale_friction', 'scale_rotor_inertia',
           'coulomb_level', 'underwater_params', 'PUBLISHED_FRICTION', 'published_friction']
