"""
The water around a sub-sea arm: buoyancy, added mass and drag on each link, through Pinocchio.

Every term is per link, the link being the body moved by a joint of ``joints`` (in that order);
points are in that joint's frame (Pinocchio's joint frame, the URDF link frame when the link's
origin is its joint, as on the shipped PUMA URDF).

- Buoyancy: a force rho g V against gravity at the centre of buoyancy c_b. It changes the
  gravity moments only (no inertia).
- Added mass m_a: the water dragged along with the link. It is lumped as a point mass at the
  centre of buoyancy (the displaced volume's centroid) and added to a copy of the link's
  inertia, so it enters H(q) and C(q, q') of the plant; its weight is cancelled by an equal
  upward force at the same point, so it does not change g(q). (A rigid body's full 6x6
  added-mass matrix is not modelled: one scalar per link, for links that move mostly
  broadside through the water, as a planar arm's do.)
- Drag, Morison-style at a point p of the link: F = -(d_l + d_q |v_p|) v_p, v_p the point's
  linear velocity from Pinocchio's joint velocities; mapped to the joints as J_p^T F.

Buoyancy (with the added mass's weight cancelled) is a joint torque: minus the generalized
gravity of a "lift model" that holds only the upward-pushed point masses (one O(n) call). Drag is
a set of Pinocchio external forces (``fext`` of ``pin.aba``, one ``pin.Force`` per joint in the
joint's local frame): one forward-kinematics pass and a few 3-vector products per link, O(n).
The plant (:class:`~manip_observer.core.plant.Plant`) evaluates the drag once per physics step and
holds it over the step, as it holds the effort; buoyancy, a function of q only, at each RK4
stage (held, its error would not conserve energy). The estimators' and controller's model stays
the URDF's: the water is their model error.
"""

from dataclasses import dataclass, fields
import math
from typing import Mapping, Optional, Sequence

import numpy as np
import pinocchio as pin

from .model import ArmModel, ModelError, per_joint


#: kg/m^3, sea water at about 10 degrees C and 35 PSU
SEA_WATER_DENSITY = 1025.0


#: the parameter names (sim_arm, run_experiment), all off when unset
HYDRO_KEYS = ('water_density', 'buoyancy_volume', 'buoyancy_center', 'added_mass',
              'drag_linear', 'drag_quadratic', 'drag_point')


@dataclass(frozen=True)
class HydroParams:
    """
    The hydrodynamic parameters, as flat per-link lists (the layout ROS parameters carry).

    Scalars per link: one value per link in ``joints`` order, or one value for all. Points:
    x, y, z per link, flattened (or one x, y, z for all). Empty: zero (no water effect).
    """

    water_density: float = SEA_WATER_DENSITY    # kg/m^3
    buoyancy_volume: Sequence[float] = ()       # m^3 per link, displaced volume V
    buoyancy_center: Sequence[float] = ()       # m, x y z per link, centre of buoyancy
    added_mass: Sequence[float] = ()            # kg per link, lumped at the centre of buoyancy
    drag_linear: Sequence[float] = ()           # N s/m per link, d_l
    drag_quadratic: Sequence[float] = ()        # N s^2/m^2 per link, d_q
    drag_point: Sequence[float] = ()            # m, x y z per link, where the drag acts

    @classmethod
    def from_mapping(cls, values: Mapping[str, object]) -> 'HydroParams':
        """
        Take the hydrodynamic keys of a parameter mapping (others are ignored; None is unset).

        :param values: e.g. a node's parameters or a Setup's fields
        :raises ModelError: on a value that is not a number or a list of numbers
        """
        kwargs = {}
        for f in fields(cls):
            value = values.get(f.name)
            if value is None:
                continue
            try:
                if f.name == 'water_density':
                    kwargs[f.name] = float(value)
                else:
                    kwargs[f.name] = tuple(float(x) for x in value)
            except (TypeError, ValueError):
                raise ModelError(f'{f.name}: expected numbers, got {value!r}') from None
        return cls(**kwargs)

    def enabled(self) -> bool:
        """Return whether any term acts (a volume, an added mass or a drag coefficient)."""
        return any(np.any(np.asarray(getattr(self, name), dtype=float) != 0.0)
                   for name in ('buoyancy_volume', 'added_mass', 'drag_linear',
                                'drag_quadratic'))


def _points(values: Sequence[float], joints: Sequence[str], name: str) -> np.ndarray:
    """Return an (n, 3) array of points from x y z per link flattened (or one for all)."""
    n = len(joints)
    if values is None or len(values) == 0:
        return np.zeros((n, 3))
    arr = np.asarray(list(values), dtype=float).ravel()
    if arr.size == 3:
        arr = np.tile(arr, n)
    if arr.size != 3 * n:
        raise ModelError(f'{name}: {arr.size} values for {n} links ({", ".join(joints)}); '
                         'give x, y, z per link (flattened) or one x, y, z for all')
    if not np.all(np.isfinite(arr)):
        raise ModelError(f'{name}: values must be finite')
    return arr.reshape(n, 3)


def _skew(p: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -p[2], p[1]], [p[2], 0.0, -p[0]], [-p[1], p[0], 0.0]])


class Hydrodynamics:
    """
    The water's forces on an arm, and the plant model that carries the added mass.

    ``arm`` is the model of the plant in water: the given arm with each link's added mass in its
    inertia. :meth:`lift_torque` is the buoyancy's joint torque (the added mass's weight
    cancelled), :meth:`drag_forces` the drag as Pinocchio external forces, both in Pinocchio's
    joint order.
    """

    def __init__(self, dry: ArmModel, params: HydroParams):
        """
        Build the plant model in water from the dry arm.

        :param dry: the arm in air (the URDF's model, or a perturbed copy of it)
        :param params: the water's parameters
        :raises ModelError: on a wrong count, a negative value or a non-finite one
        """
        names = dry.joint_names
        self.params = params
        rho = float(params.water_density)
        if not (np.isfinite(rho) and rho >= 0.0):
            raise ModelError(f'water_density: must be >= 0 kg/m^3, got {rho}')
        volume = per_joint(params.buoyancy_volume, names, 'buoyancy_volume', default=0.0)
        added = per_joint(params.added_mass, names, 'added_mass', default=0.0)
        self.drag_linear = per_joint(params.drag_linear, names, 'drag_linear', default=0.0)
        self.drag_quadratic = per_joint(params.drag_quadratic, names, 'drag_quadratic',
                                        default=0.0)
        for name, arr in (('buoyancy_volume', volume), ('added_mass', added),
                          ('drag_linear', self.drag_linear),
                          ('drag_quadratic', self.drag_quadratic)):
            if np.any(arr < 0.0):
                raise ModelError(f'{name}: values must be >= 0')
        self.center = _points(params.buoyancy_center, names, 'buoyancy_center')   # m
        self.drag_point = _points(params.drag_point, names, 'drag_point')          # m
        self.volume = volume      # m^3
        self.added_mass = added   # kg

        model = pin.Model(dry.model)
        self.jids = [model.getJointId(name) for name in names]
        # the lift model: only the upward-pushed point masses, rho V + m_a at each c_b; its g(q)
        # is the joint torque of buoyancy plus the lift that cancels the added mass's weight
        lift = pin.Model(dry.model)
        for jid in range(lift.njoints):
            lift.inertias[jid] = pin.Inertia.Zero()
        for jid, V, m_a, c in zip(self.jids, volume, added, self.center):
            if m_a > 0.0:
                model.inertias[jid] = model.inertias[jid] + pin.Inertia(
                    float(m_a), c.copy(), np.zeros((3, 3)))
            lift.inertias[jid] = pin.Inertia(float(rho * V + m_a), c.copy(), np.zeros((3, 3)))
        arm = ArmModel(model, names, f'{dry.source} (in water)')
        arm.F = dry.F.copy()
        arm.set_friction(dry.F, dry.coulomb, dry.coulomb_velocity, dry.offset)
        if dry.sigmoid is not None:
            arm.set_sigmoid_friction(*dry.sigmoid)
        if dry.stribeck is not None:
            arm.set_stribeck_friction(*dry.stribeck)
        arm.effort_limit = dry.effort_limit.copy()
        arm.rotor_inertia = dry.rotor_inertia
        self.arm = arm
        self.data = model.createData()
        self.lift_model = lift
        self.lift_data = lift.createData()
        self.has_lift = bool(np.any(rho * volume + added > 0.0))
        # drag: v_p = [I, -[p]x] v_joint (local), wrench = [I; [p]x] F
        self._drag = [(jid, dl, dq, np.hstack([np.eye(3), -_skew(p)]),
                       np.vstack([np.eye(3), _skew(p)]))
                      for jid, dl, dq, p in zip(self.jids, self.drag_linear,
                                                self.drag_quadratic, self.drag_point)
                      if dl != 0.0 or dq != 0.0]
        self.fext = pin.StdVec_Force()
        for _ in range(model.njoints):
            self.fext.append(pin.Force.Zero())
        self._zero_tau = np.zeros(model.nv)

    def lift_torque(self, q_pin: np.ndarray) -> np.ndarray:
        """
        Return the joint torque (N m) of the upward forces, in Pinocchio's joint order.

        Buoyancy plus the lift that cancels the added mass's weight: the generalized gravity
        of the lift model (one O(n) call), with the sign of a force that holds it up.

        :param q_pin: positions (rad) in Pinocchio's joint order
        """
        if not self.has_lift:
            return self._zero_tau
        return pin.computeGeneralizedGravity(self.lift_model, self.lift_data, q_pin)

    def drag_forces(self, q_pin: np.ndarray, v_pin: np.ndarray) -> 'pin.StdVec_Force':
        """
        Return the drag on each joint's body as Pinocchio external forces (local joint frame).

        :param q_pin: positions (rad) in Pinocchio's joint order
        :param v_pin: velocities (rad/s) in Pinocchio's joint order
        :returns: ``fext`` for ``pin.aba`` (reused between calls: copy it to keep it)
        """
        if not self._drag:
            return self.fext
        model, data = self.arm.model, self.data
        pin.forwardKinematics(model, data, q_pin, v_pin)
        for jid, dl, dq, to_point, to_wrench in self._drag:
            vp = to_point @ pin.getVelocity(model, data, jid, pin.LOCAL).vector   # m/s
            f = -(dl + dq * math.sqrt(vp @ vp)) * vp    # N
            self.fext[jid] = pin.Force(to_wrench @ f)
        return self.fext

    def torque(self, q: np.ndarray, v: np.ndarray) -> np.ndarray:
        """
        Return the water's forces at (q, v) as joint torques in N m, in ``joints`` order.

        Buoyancy and drag (J^T F), and the lift that cancels the added mass's weight (so that
        ``arm.gravity(q) - torque(q, 0)`` is the dry arm's g(q) less the buoyancy's moment).

        :param q: positions (rad)
        :param v: velocities (rad/s)
        """
        arm = self.arm
        qp, vp = arm.to_pin(q), arm.to_pin(v)
        return arm.from_pin(self.lift_torque(qp) + self.drag_torque(qp, vp))

    def drag_torque(self, q_pin: np.ndarray, v_pin: np.ndarray) -> np.ndarray:
        """
        Return the drag's joint torque sum_i J_i^T f_i (N m), in Pinocchio's joint order.

        :param q_pin: positions (rad) in Pinocchio's joint order
        :param v_pin: velocities (rad/s) in Pinocchio's joint order
        """
        model, data = self.arm.model, self.data
        zero = np.zeros(model.nv)
        fext = self.drag_forces(q_pin, v_pin)
        # rnea(q, v, 0) - rnea(q, v, 0, fext) = sum_i J_i^T f_i
        return (np.array(pin.rnea(model, data, q_pin, v_pin, zero))
                - np.array(pin.rnea(model, data, q_pin, v_pin, zero, fext)))

    def gravity(self, q: np.ndarray) -> np.ndarray:
        """Return the plant's static torque in water (N m): the dry g(q) less buoyancy."""
        return self.arm.gravity(q) - self.torque(q, np.zeros_like(q))

    def energy(self, q: np.ndarray, v: np.ndarray) -> float:
        """
        Return the plant's kinetic plus potential energy in J, buoyancy included.

        Kinetic: with the rotor and added inertia. Potential: the links' weight less the
        buoyancy, i.e. the plant model's potential (added mass included) minus that of the
        upward forces at the centres of buoyancy.

        :param q: positions (rad)
        :param v: velocities (rad/s)
        """
        arm = self.arm
        qp, vp = arm.to_pin(q), arm.to_pin(v)
        model, data = arm.model, self.data
        kinetic = 0.5 * float(vp @ pin.crba(model, data, qp) @ vp)   # armature included
        potential = float(pin.computePotentialEnergy(model, data, qp)
                          - pin.computePotentialEnergy(self.lift_model, self.lift_data, qp))
        return kinetic + potential


def modelled_water(values: Mapping[str, object]) -> Optional[HydroParams]:
    """
    Return the water of the estimators' and the controller's model, None for the dry model.

    :param values: parameters by name (a node's, an observer section, a Setup's fields): their
        water keys when ``model_water`` is true
    :raises ModelError: on a water value that is not a number or a list of numbers
    """
    return HydroParams.from_mapping(values) if values.get('model_water') is True else None


def model_in_water(dry: ArmModel, params: HydroParams) -> ArmModel:
    """
    Return the estimators' and the controller's model of ``dry`` in water (``model_water``).

    The plant model of :class:`Hydrodynamics` (added mass in the links' inertia, so in H and
    C) with the water attached (:attr:`ArmModel.water`): its g(q) is the weight less the
    buoyancy and the added mass's lift, its :meth:`ArmModel.psi` and inverse dynamics carry the
    drag, exactly as the simulated arm integrates them. Friction, rotor inertia and effort
    limits are ``dry``'s.

    :param dry: the arm in air (the URDF's model, or an identified one without a net weight)
    :param params: the water's parameters
    :raises ModelError: when no term of the water acts, on a model that already carries a net
        weight (the water counted twice), or on a bad value
    """
    if not params.enabled():
        raise ModelError('model_water: true, but no water term is set (buoyancy_volume, '
                         'added_mass, drag_linear or drag_quadratic, in the shared /** section '
                         'for the observer and the controller)')
    if dry.net_weight is not None:
        raise ModelError('model_water: true with a model_params that has a net weight: the '
                         'water counted twice (one or the other)')
    water = Hydrodynamics(dry, params)
    wet = water.arm.fork()
    wet.source = dry.source   # the URDF's path: what the arm is (e.g. the shipped PUMA's)
    wet.water = water
    return wet


def hydrodynamics(dry: ArmModel, params: Optional[HydroParams]) -> Optional[Hydrodynamics]:
    """Return the water model of ``dry`` under ``params``, or None when no term acts."""
    if params is None or not params.enabled():
        return None
    return Hydrodynamics(dry, params)
