"""
Manipulator dynamics of eq. (1) from a URDF, through Pinocchio.

    H(q) q'' + C(q, q') q' + f(q') + g(q) = tau                                   (1)

H includes the rotor inertia (``model.armature``); f is the joint friction, which no Pinocchio
algorithm applies, so it is added here: with the URDF alone f(q') = F q', F the URDF's viscous
damping; with an identified model (``MODEL.yaml``, :mod:`manip_observer.core.model_file`)
f(q') = F q' + F_c tanh(q'/v_s) + offset (+ the shifted sigmoid of Gaz et al. 2019,
phi1 / (1 + exp(-phi2 (q' + phi3))) - phi1 / (1 + exp(-phi2 phi3)), when one is set), and g(q)
also holds a per-link net-weight term (an arm in water: buoyancy moves the gravity moments, not
the inertia). Every vector is in the order
of ``ArmModel.joint_names`` (the ``joints`` parameter when it is given, URDF order otherwise).
"""

from pathlib import Path
from typing import Optional, Sequence

import numpy as np
import pinocchio as pin


class ModelError(ValueError):
    """A URDF, joint list or model parameter that cannot be used; the message is one line."""


def _movable_joints(model: pin.Model) -> list:
    return [name for jid, name in enumerate(model.names) if jid > 0 and model.joints[jid].nv > 0]


class ArmModel:
    """
    A fixed-base serial chain: H, C, g, F and forward dynamics (psi of eq. 3).

    The Pinocchio model is built once and stays constant; each ArmModel owns its ``data``.
    Use :meth:`fork` to give another consumer its own data over the same model.
    """

    def __init__(self, model: pin.Model, joint_names: Sequence[str], source: str = ''):
        """
        Wrap a Pinocchio model whose joints are all one-dimensional.

        :param model: a reduced model holding exactly ``joint_names`` as movable joints
        :param joint_names: the order used for every vector of this class
        :param source: where the model came from, for messages
        """
        self.model = model
        self.data = model.createData()
        self.source = source
        self.joint_names = list(joint_names)
        self.nv = model.nv
        pin_order = [model.names[jid] for jid in range(1, model.njoints)
                     if model.joints[jid].nv > 0]
        idx_v = {model.names[jid]: model.joints[jid].idx_v for jid in range(1, model.njoints)}
        # perm[k] = Pinocchio index of joint_names[k]
        self._perm = np.array([idx_v[name] for name in self.joint_names], dtype=int)
        self._identity = pin_order == self.joint_names
        self._inv = np.argsort(self._perm)
        self.F = np.asarray(model.damping, dtype=float)[self._perm].copy()  # N m s/rad
        self.effort_limit = np.asarray(model.effortLimit, dtype=float)[self._perm].copy()
        self.lower_limit = np.asarray(model.lowerPositionLimit, dtype=float)[self._perm].copy()
        self.upper_limit = np.asarray(model.upperPositionLimit, dtype=float)[self._perm].copy()
        self.velocity_limit = np.asarray(model.velocityLimit, dtype=float)[self._perm].copy()
        # the identified model's terms (set_friction, set_net_weight); none with the URDF alone
        self.coulomb = np.zeros(self.nv)                # N m, F_c
        self.coulomb_velocity = np.full(self.nv, 0.01)  # rad/s, v_s of tanh(v / v_s)
        self.offset = np.zeros(self.nv)                 # N m
        self.net_weight: Optional[np.ndarray] = None    # (nv, 4): per link m, m c (kg, kg m)
        #: (3, nv): phi1 (N m), phi2 (s/rad), phi3 (rad/s) of the shifted sigmoid; None: none
        self.sigmoid: Optional[np.ndarray] = None
        #: (2, nv): the Stribeck excess F_e (N m) and velocity v_st (rad/s); None: none
        self.stribeck: Optional[np.ndarray] = None
        self._linear_friction = True
        #: N m per joint: the identification's held-out torque residual RMS (None: URDF values)
        self.torque_residual_rms: Optional[np.ndarray] = None
        #: the water in the model (``core.hydro.model_in_water``): its ``lift_torque(q)``,
        #: ``drag_forces(q, v)`` and ``drag_torque(q, v)`` in Pinocchio's order, over this
        #: model; None: in air
        self.water = None

    # -- construction --------------------------------------------------------------------------
    @classmethod
    def from_urdf(cls, urdf: 'str | Path', joints: Optional[Sequence[str]] = None,
                  rotor_inertia: Optional[Sequence[float]] = None) -> 'ArmModel':
        """
        Build the model of a fixed-base serial chain from a URDF file.

        :param urdf: path of the URDF file
        :param joints: the estimated joints, in the order wanted; default every movable joint of
            the URDF in URDF order. Movable joints outside the list are locked at neutral.
        :param rotor_inertia: kg m^2 per joint (or one value for all), added to H's diagonal;
            default 0
        :raises ModelError: on a missing or unreadable URDF, unknown or duplicate joint names,
            a joint with more than one coordinate, or a bad rotor inertia
        """
        path = Path(urdf)
        if not path.is_file():
            raise ModelError(f'{path}: URDF file not found')
        try:
            full = pin.buildModelFromUrdf(str(path))
        except Exception as exc:  # noqa: B902 - Pinocchio raises bare RuntimeError/ValueError
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise ModelError(f'{path}: not a usable URDF ({first})') from None
        return cls.from_pinocchio(full, joints, rotor_inertia, source=str(path))

    @classmethod
    def from_urdf_string(cls, xml: str, joints: Optional[Sequence[str]] = None,
                         rotor_inertia: Optional[Sequence[float]] = None,
                         source: str = '<urdf string>') -> 'ArmModel':
        """Build the model from URDF text (see :meth:`from_urdf`); ``source`` names it."""
        try:
            full = pin.buildModelFromXML(xml)
        except Exception as exc:  # noqa: B902
            first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
            raise ModelError(f'{source}: not a usable URDF ({first})') from None
        return cls.from_pinocchio(full, joints, rotor_inertia, source=source)

    @classmethod
    def from_pinocchio(cls, full: pin.Model, joints: Optional[Sequence[str]] = None,
                       rotor_inertia: Optional[Sequence[float]] = None,
                       source: str = '') -> 'ArmModel':
        """Reduce a Pinocchio model to ``joints`` and set its armature (see :meth:`from_urdf`)."""
        where = source or 'model'
        movable = _movable_joints(full)
        if joints is None or len(joints) == 0:
            joints = movable
        joints = [str(j) for j in joints]
        if len(set(joints)) != len(joints):
            dup = sorted({j for j in joints if joints.count(j) > 1})
            raise ModelError(f'{where}: joint names listed twice: {", ".join(dup)}')
        unknown = [j for j in joints if j not in movable]
        if unknown:
            raise ModelError(f'{where}: no movable joint named {", ".join(unknown)} '
                             f'(movable joints: {", ".join(movable)})')
        for name in joints:
            jid = full.getJointId(name)
            if full.joints[jid].nq != full.joints[jid].nv:
                raise ModelError(f'{where}: joint {name} is continuous (angle wrap-around is '
                                 'not handled); make it revolute with limits or lock it')
            if full.joints[jid].nv != 1:
                raise ModelError(f'{where}: joint {name} has {full.joints[jid].nv} degrees of '
                                 'freedom; only one-degree-of-freedom joints are supported')
        lock = [full.getJointId(name) for name in movable if name not in joints]
        if lock:
            model = pin.buildReducedModel(full, lock, pin.neutral(full))
        else:
            model = full
        arm = cls(model, joints, source=source)
        arm.set_rotor_inertia(rotor_inertia)
        return arm

    def fork(self) -> 'ArmModel':
        """Return an ArmModel over the same constant model with its own data."""
        other = ArmModel(self.model, self.joint_names, self.source)
        other.F = self.F.copy()
        other.effort_limit = self.effort_limit.copy()
        other.copy_model_terms(self)
        return other

    def copy_model_terms(self, other: 'ArmModel') -> None:
        """Take ``other``'s Coulomb friction, offset, net weight and residual (same joints)."""
        self.coulomb = other.coulomb.copy()
        self.coulomb_velocity = other.coulomb_velocity.copy()
        self.offset = other.offset.copy()
        self.net_weight = None if other.net_weight is None else other.net_weight.copy()
        self.sigmoid = None if other.sigmoid is None else other.sigmoid.copy()
        self.stribeck = None if other.stribeck is None else other.stribeck.copy()
        self._linear_friction = other._linear_friction
        self.torque_residual_rms = (None if other.torque_residual_rms is None
                                    else np.array(other.torque_residual_rms, dtype=float))
        self.water = other.water
        if hasattr(other, 'rotor_inertia'):
            self.rotor_inertia = np.array(other.rotor_inertia, dtype=float)

    def set_friction(self, viscous: Sequence[float], coulomb: Sequence[float] = (),
                     coulomb_velocity: Sequence[float] = (),
                     offset: Sequence[float] = ()) -> None:
        """
        Set the friction f(v) = F v + F_c tanh(v / v_s) + offset per joint.

        :param viscous: F, N m s/rad, >= 0
        :param coulomb: F_c, N m, >= 0 (default 0)
        :param coulomb_velocity: v_s, rad/s, > 0 (default 0.01)
        :param offset: N m (default 0)
        :raises ModelError: on a wrong count, a non-finite or an out-of-range value
        """
        names = self.joint_names
        f = per_joint(viscous, names, 'viscous')
        fc = per_joint(coulomb, names, 'coulomb', default=0.0)
        vs = per_joint(coulomb_velocity, names, 'coulomb_velocity', default=0.01)
        off = per_joint(offset, names, 'offset', default=0.0)
        if np.any(f < 0.0) or np.any(fc < 0.0):
            raise ModelError('friction: viscous and coulomb must be >= 0')
        if not np.all(vs > 0.0):
            raise ModelError('friction: coulomb_velocity must be > 0 rad/s')
        self.F, self.coulomb, self.coulomb_velocity, self.offset = f, fc, vs, off
        self._update_linearity()

    def set_sigmoid_friction(self, phi1: Sequence[float], phi2: Sequence[float],
                             phi3: Sequence[float]) -> None:
        """
        Add the shifted sigmoid of Gaz et al. (2019) to the friction, per joint.

            f_s(v) = phi1 / (1 + exp(-phi2 (v + phi3))) - phi1 / (1 + exp(-phi2 phi3))

        zero at rest, a Coulomb-like step of height phi1 of slope phi1 phi2 / 4 at v = -phi3.

        :param phi1: N m, >= 0
        :param phi2: s/rad, >= 0
        :param phi3: rad/s
        :raises ModelError: on a wrong count, a non-finite or a negative phi1 or phi2
        """
        names = self.joint_names
        p = np.array([per_joint(phi1, names, 'phi1'), per_joint(phi2, names, 'phi2'),
                      per_joint(phi3, names, 'phi3')])
        if np.any(p[:2] < 0.0):
            raise ModelError('friction sigmoid: phi1 and phi2 must be >= 0')
        self.sigmoid = p if np.any(p[0] * p[1] != 0.0) else None
        self._update_linearity()

    def set_stribeck_friction(self, excess: Sequence[float], velocity: Sequence[float]) -> None:
        """
        Add a Stribeck term to the Coulomb friction: F_e exp(-(v / v_st)^2) tanh(v / v_s).

        The breakaway friction at rest is F_c + F_e, falling to F_c above v_st.

        :param excess: F_e, N m, >= 0
        :param velocity: v_st, rad/s, > 0
        :raises ModelError: on a wrong count, a non-finite or an out-of-range value
        """
        names = self.joint_names
        p = np.array([per_joint(excess, names, 'stribeck excess'),
                      per_joint(velocity, names, 'stribeck velocity')])
        if np.any(p[0] < 0.0) or not np.all(p[1] > 0.0):
            raise ModelError('friction stribeck: excess must be >= 0 and velocity > 0 rad/s')
        self.stribeck = p if np.any(p[0] != 0.0) else None
        self._update_linearity()

    def _update_linearity(self) -> None:
        self._linear_friction = not (np.any(self.coulomb != 0.0) or np.any(self.offset != 0.0)
                                     or self.sigmoid is not None or self.stribeck is not None)

    def set_net_weight(self, net_weight: Optional[np.ndarray]) -> None:
        """
        Set the per-link net-weight term of g(q): extra mass and first moment per link.

        The term is the gravity torque of a mass m and first moment m c (joint frame) per link
        that has no inertia (buoyancy, a float): g(q) gains Y_g(q) w, Y_g the gravity columns
        of the joint-torque regressor for m and m c.

        :param net_weight: (nv, 4) in ``joint_names`` order: kg, kg m, kg m, kg m; None: none
        :raises ModelError: on a wrong shape or a non-finite value
        """
        if net_weight is None:
            self.net_weight = None
            return
        w = np.asarray(net_weight, dtype=float)
        if w.shape != (self.nv, 4) or not np.all(np.isfinite(w)):
            raise ModelError(f'net_weight: expected {self.nv} rows of 4 finite values '
                             '(m, m cx, m cy, m cz)')
        self.net_weight = None if not np.any(w) else w.copy()

    @property
    def linear_friction(self) -> bool:
        """Return whether the friction is F v alone (no Coulomb term, no offset)."""
        return self._linear_friction

    @property
    def linear_dynamics(self) -> bool:
        """Return whether the model is the URDF's alone: friction F v, no net weight, dry."""
        return self._linear_friction and self.net_weight is None and self.water is None

    def net_weight_torque(self, q: np.ndarray) -> np.ndarray:
        """Return the net-weight term of g(q) (N m); zero without one."""
        if self.net_weight is None:
            return np.zeros(self.nv)
        qp = self.to_pin(q)
        zero = np.zeros(self.nv)
        y = pin.computeJointTorqueRegressor(self.model, self.data, qp, zero, zero)
        w = np.zeros(10 * self.nv)
        for k, jpin in enumerate(self._perm):
            w[10 * jpin:10 * jpin + 4] = self.net_weight[k]
        return self.from_pin(np.asarray(y) @ w)

    def set_rotor_inertia(self, rotor_inertia: Optional[Sequence[float]]) -> None:
        """
        Put the rotor inertia (kg m^2, reflected to the joint) into ``model.armature``.

        :param rotor_inertia: one value per joint, one value for all, or None/empty for zero
        """
        values = per_joint(rotor_inertia, self.joint_names, 'rotor_inertia', default=0.0)
        if np.any(values < 0.0):
            raise ModelError('rotor_inertia: values must be >= 0')
        armature = np.zeros(self.model.nv)
        armature[self._perm] = values
        self.model.armature = armature
        self.rotor_inertia = values

    # -- order conversion ----------------------------------------------------------------------
    @property
    def pin_index(self) -> np.ndarray:
        """Return the Pinocchio velocity index of each joint, in ``joint_names`` order."""
        return self._perm

    @property
    def in_pin_order(self) -> bool:
        """Return whether ``joint_names`` is Pinocchio's order: the conversions change nothing."""
        return self._identity

    def to_pin(self, x: np.ndarray) -> np.ndarray:
        """Return a per-joint vector in ``joint_names`` order as one in Pinocchio's order."""
        return x if self._identity else x[self._inv]

    def from_pin(self, x: np.ndarray) -> np.ndarray:
        """Return a per-joint vector in Pinocchio's order as one in ``joint_names`` order."""
        return x if self._identity else x[self._perm]

    def matrix_from_pin(self, m: np.ndarray) -> np.ndarray:
        """Return an (nv, nv) matrix in Pinocchio's order with rows and columns as the joints'."""
        return m if self._identity else m[np.ix_(self._perm, self._perm)]

    # -- dynamics ------------------------------------------------------------------------------
    def inertia(self, q: np.ndarray) -> np.ndarray:
        """Return H(q) (kg m^2), rotor inertia included, symmetric."""
        # Pinocchio's Python bindings return new arrays (copies of data's): no copy here
        return self.matrix_from_pin(pin.crba(self.model, self.data, self.to_pin(q)))

    def coriolis(self, q: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Return C(q, v) (N m s/rad), Christoffel symbols of the first kind (Property 3 holds)."""
        return self.matrix_from_pin(
            pin.computeCoriolisMatrix(self.model, self.data, self.to_pin(q), self.to_pin(v)))

    def gravity(self, q: np.ndarray) -> np.ndarray:
        """Return g(q) (N m), the net-weight term included; in water, less the buoyancy."""
        qp = self.to_pin(q)
        g = pin.computeGeneralizedGravity(self.model, self.data, qp)
        if self.water is not None:
            g = g - self.water.lift_torque(qp)
        g = self.from_pin(g)
        if self.net_weight is not None:
            g = g + self.net_weight_torque(q)
        return g

    def water_drag(self, q: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Return the torque (N m) the water's drag puts on the joints at (q, v); 0 in air."""
        if self.water is None:
            return np.zeros(self.nv)
        return self.from_pin(self.water.drag_torque(self.to_pin(q), self.to_pin(v)))

    def friction(self, v: np.ndarray) -> np.ndarray:
        """Return f(v) = F v + F_c tanh(v / v_s) + offset (+ f_s(v)) (N m); F v with the URDF."""
        if self._linear_friction:
            return self.F * v
        f = self.F * v + self.coulomb * np.tanh(v / self.coulomb_velocity) + self.offset
        if self.stribeck is not None:
            fe, vst = self.stribeck
            f = f + fe * gaussian(v / vst) * np.tanh(v / self.coulomb_velocity)
        if self.sigmoid is not None:
            p1, p2, p3 = self.sigmoid
            f = f + p1 * (logistic(p2 * (v + p3)) - logistic(p2 * p3))
        return f

    def friction_derivative(self, v: np.ndarray) -> np.ndarray:
        """Return d f / d v at ``v`` per joint, F + F_c / v_s sech^2(v / v_s) (N m s/rad)."""
        if self._linear_friction:
            return self.F.copy()
        vs = self.coulomb_velocity
        s2 = sech2(v / vs)
        d = self.F + self.coulomb / vs * s2
        if self.stribeck is not None:
            fe, vst = self.stribeck
            d = d + fe * gaussian(v / vst) * (s2 / vs - 2.0 * v / vst ** 2 * np.tanh(v / vs))
        if self.sigmoid is not None:
            p1, p2, p3 = self.sigmoid
            s = logistic(p2 * (v + p3))
            d = d + p1 * p2 * s * (1.0 - s)
        return d

    def friction_slope(self) -> np.ndarray:
        """
        Return the largest d f / d v per joint (N m s/rad): F + (F_c + F_e) / v_s + phi1 phi2 / 4.

        The tanh's slope is largest at v = 0, the sigmoid's at v = -phi3; their sum bounds f'
        everywhere (what the implicit friction steps need).
        """
        if self._linear_friction:
            return self.F.copy()
        slope = self.F + self.coulomb / self.coulomb_velocity
        if self.stribeck is not None:
            slope = slope + self.stribeck[0] / self.coulomb_velocity   # its slope is largest at 0
        if self.sigmoid is not None:
            slope = slope + 0.25 * self.sigmoid[0] * self.sigmoid[1]
        return slope

    def configurations(self, count: int = 64, seed: int = 0) -> np.ndarray:
        """
        Return ``count`` configurations spread over the joint range (rad), q = 0 first.

        Joints without finite limits are sampled over [-pi, pi]. Used by the worst-case checks
        of :mod:`manip_observer.core.safety`.

        :param count: how many configurations
        :param seed: the random seed of the spread
        """
        low = np.where(np.isfinite(self.lower_limit), self.lower_limit, -np.pi)
        high = np.where(np.isfinite(self.upper_limit), self.upper_limit, np.pi)
        rng = np.random.default_rng(seed)
        qs = low + (high - low) * rng.random((count, self.nv))
        qs[0] = np.clip(np.zeros(self.nv), low, high)
        return qs

    def psi(self, q: np.ndarray, v: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """
        Return psi = H^-1(q) [tau - C(q, v) v - f(v) - g(q)] (rad/s^2), eq. (3).

        One articulated-body (``pin.aba``) call; it is also the forward dynamics of eq. (2).
        f is :meth:`friction`; the net-weight term of g is subtracted here when there is one.
        In water (:attr:`water`): H and C carry the added mass, g the buoyancy, and the drag
        enters as the links' external forces, as the simulated arm integrates them.
        """
        tau_net = tau - self.friction(v)
        if self.net_weight is not None:
            tau_net = tau_net - self.net_weight_torque(q)
        qp, vp = self.to_pin(q), self.to_pin(v)
        if self.water is None:
            return self.from_pin(pin.aba(self.model, self.data, qp, vp, self.to_pin(tau_net)))
        tau_pin = self.to_pin(tau_net) + self.water.lift_torque(qp)
        return self.from_pin(pin.aba(self.model, self.data, qp, vp, tau_pin,
                                     self.water.drag_forces(qp, vp)))

    forward_dynamics = psi

    def inverse_dynamics(self, q: np.ndarray, v: np.ndarray, a: np.ndarray) -> np.ndarray:
        """
        Return tau = H a + C v + f(v) + g (N m), by ``pin.rnea`` (net weight included).

        In water, less the buoyancy's and the drag's torques (:meth:`psi`'s inverse).
        """
        qp, vp, ap = self.to_pin(q), self.to_pin(v), self.to_pin(a)
        if self.water is None:
            tau = pin.rnea(self.model, self.data, qp, vp, ap)
        else:
            tau = (pin.rnea(self.model, self.data, qp, vp, ap, self.water.drag_forces(qp, vp))
                   - self.water.lift_torque(qp))
        tau = self.from_pin(tau) + self.friction(v)
        if self.net_weight is not None:
            tau = tau + self.net_weight_torque(q)
        return tau


def logistic(x: np.ndarray) -> np.ndarray:
    """Return 1 / (1 + exp(-x)), without overflow for large |x|."""
    return 0.5 * (1.0 + np.tanh(0.5 * x))


#: beyond this |x| the exponentials below are taken as 0: e^-600 (about 3e-261) is far from
#: float64's smallest normal number (2.2e-308), so nothing overflows, underflows or warns
EXP_CUT = 600.0


def sech2(x: np.ndarray) -> np.ndarray:
    """
    Return sech^2 x = 4 e^(-2|x|) / (1 + e^(-2|x|))^2, without overflow for large |x|.

    1 / cosh(x)^2 overflows past |x| = 710 (a Coulomb friction's v / v_s reaches that at
    1 rad/s with v_s = 1 mrad/s); 1 - tanh(x)^2 loses the relative precision of small values.
    This form keeps both: e^(-2|x|) <= 1, and a few roundings of relative error everywhere.
    Past |x| = EXP_CUT / 2 the value (below 1e-260) is 0.

    :param x: dimensionless
    """
    a = 2.0 * np.abs(x)
    e = np.exp(-a, out=np.zeros(np.shape(a)), where=a < EXP_CUT)
    return 4.0 * e / (1.0 + e) ** 2


def gaussian(x: np.ndarray) -> np.ndarray:
    """
    Return exp(-x^2) (dimensionless), 0 past x^2 = EXP_CUT: no underflow, no overflow of x^2.

    :param x: dimensionless
    """
    a = np.minimum(np.abs(x), np.sqrt(EXP_CUT))   # keeps x^2 finite for any finite x
    return np.exp(-a * a, out=np.zeros(np.shape(a)), where=a * a < EXP_CUT)


def per_joint(values: Optional[Sequence[float]], joints: Sequence[str], name: str,
              default: Optional[float] = None) -> np.ndarray:
    """
    Expand a per-joint parameter: one value per joint, or one value for all joints.

    :param values: the given values; None or empty means ``default`` for every joint
    :param joints: the joint names (their count is what is expected)
    :param name: the parameter's name, for the message
    :param default: used when no value is given; None makes a value mandatory
    :raises ModelError: on a wrong count or a non-finite value
    """
    n = len(joints)
    if values is None or len(values) == 0:
        if default is None:
            raise ModelError(f'{name}: no value given for {n} joints')
        return np.full(n, float(default))
    arr = np.asarray(list(values), dtype=float).ravel()
    if arr.size == 1:
        arr = np.full(n, arr[0])
    if arr.size != n:
        raise ModelError(f'{name}: {arr.size} values for {n} joints ({", ".join(joints)}); '
                         'give one per joint or one for all')
    if not np.all(np.isfinite(arr)):
        raise ModelError(f'{name}: values must be finite')
    return arr
