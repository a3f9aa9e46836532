"""
Manipulator dynamics of eq. (1) from a URDF, through Pinocchio.

    H(q) q'' + C(q, q') q' + F q' + g(q) = tau                                    (1)

H includes the rotor inertia (``model.armature``); F is the URDF's viscous joint damping, which
no Pinocchio algorithm applies, so it is added here. Every vector is in the order of
``ArmModel.joint_names`` (the ``joints`` parameter when it is given, URDF order otherwise).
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
                         rotor_inertia: Optional[Sequence[float]] = None) -> 'ArmModel':
        """Build the model from URDF text (see :meth:`from_urdf`)."""
        try:
            full = pin.buildModelFromXML(xml)
        except Exception as exc:  # noqa: B902
            raise ModelError(f'URDF text: not a usable URDF ({exc})') from None
        return cls.from_pinocchio(full, joints, rotor_inertia, source='<urdf string>')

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
        return other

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
    def _to_pin(self, x: np.ndarray) -> np.ndarray:
        return x if self._identity else x[self._inv]

    def _from_pin(self, x: np.ndarray) -> np.ndarray:
        return x if self._identity else x[self._perm]

    def _mat_from_pin(self, m: np.ndarray) -> np.ndarray:
        return m if self._identity else m[np.ix_(self._perm, self._perm)]

    # -- dynamics ------------------------------------------------------------------------------
    def inertia(self, q: np.ndarray) -> np.ndarray:
        """Return H(q) (kg m^2), rotor inertia included, symmetric."""
        # Pinocchio's Python bindings return new arrays (copies of data's): no copy here
        return self._mat_from_pin(pin.crba(self.model, self.data, self._to_pin(q)))

    def coriolis(self, q: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Return C(q, v) (N m s/rad), Christoffel symbols of the first kind (Property 3 holds)."""
        return self._mat_from_pin(
            pin.computeCoriolisMatrix(self.model, self.data, self._to_pin(q), self._to_pin(v)))

    def gravity(self, q: np.ndarray) -> np.ndarray:
        """Return g(q) (N m)."""
        return self._from_pin(
            pin.computeGeneralizedGravity(self.model, self.data, self._to_pin(q)))

    def friction(self, v: np.ndarray) -> np.ndarray:
        """Return F v (N m), the viscous joint friction."""
        return self.F * v

    def friction_slope(self) -> np.ndarray:
        """Return d f / d v per joint at v = 0 (N m s/rad): the friction's damping rate."""
        return self.F.copy()

    def configurations(self, count: int = 64, seed: int = 0) -> np.ndarray:
        """
        Return ``count`` configurations spread over the joint range (rad), q = 0 first.

        Joints without finite limits are sampled over [-pi, pi]. Used by the worst-case checks
        of :mod:`manip_observer.safety`.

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
        Return psi = H^-1(q) [tau - C(q, v) v - F v - g(q)] (rad/s^2), eq. (3).

        One articulated-body (``pin.aba``) call; it is also the forward dynamics of eq. (2).
        """
        tau_net = tau - self.F * v
        return self._from_pin(pin.aba(self.model, self.data, self._to_pin(q), self._to_pin(v),
                                      self._to_pin(tau_net)))

    forward_dynamics = psi

    def inverse_dynamics(self, q: np.ndarray, v: np.ndarray, a: np.ndarray) -> np.ndarray:
        """Return tau = H a + C v + F v + g (N m), by ``pin.rnea``."""
        tau = pin.rnea(self.model, self.data, self._to_pin(q), self._to_pin(v), self._to_pin(a))
        return self._from_pin(tau) + self.F * v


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
