"""
The simulated arm: eq. (1) integrated by RK4 under a zero-order-hold effort, in air or water.

Every RK4 step is kept inside RK4's stable region: the plant's largest damping rate
h = lambda_max(H^-1(q) df/dq') over a spread of configurations (friction, and in water the drag)
sets the longest step, ``MAX_STIFF_STEP`` / h, and a requested advance longer than that is taken
as n equal RK4 sub-steps (:func:`stiffness`, :meth:`Plant.substeps`).
"""

import math
from typing import Callable, NamedTuple, Optional

import numpy as np
import pinocchio as pin

from .hydro import Hydrodynamics, hydrodynamics, HydroParams
from .model import ArmModel, ModelError


#: the longest RK4 step, as h dt (h the largest damping rate, 1/s): RK4's stability interval on
#: the negative real axis ends at -2.785; at 1.5 its amplification of the stiffest mode is
#: 0.27 (exact: 0.22), positive and well inside, so a configuration between the sampled ones or
#: the quadratic drag above its velocity bound may be up to 1.85 times stiffer and stay stable
MAX_STIFF_STEP = 1.5


#: the most RK4 sub-steps per physics period: 16 RK4 steps (64 ``pin.aba`` calls, about 1 ms
#: of Python on a 7-joint arm) per 1/1500 s period is what the live sim arm can keep up with on
#: one core; a stiffer plant needs a higher physics_rate, not a slower-than-real-time arm
MAX_SUBSTEPS = 16


#: configurations over the joint range at which the plant's stiffness is taken
STIFFNESS_CONFIGURATIONS = 64


class PlantStiffness(NamedTuple):
    """The plant's largest damping rate and where it is reached."""

    rate: float       # 1/s, lambda_max of H^-1 df/dq' over the configurations
    joint: str        # the joint with the largest diagonal of H^-1 df/dq' there
    q: np.ndarray     # rad, the configuration


class StiffPlantError(ModelError):
    """A physics step that RK4 cannot take stably within :data:`MAX_SUBSTEPS`; one line."""


def _drag_damping(water: Hydrodynamics, q: np.ndarray) -> np.ndarray:
    """
    Return the drag's damping d(-tau_drag)/dq' bound at q (N m s/rad, joint order).

    Per drag point, J_p^T (d_l + 2 d_q s) J_p, J_p the point's linear Jacobian and s a bound of
    the point's speed: |J_p| times the URDF velocity limits (the quadratic term's slope is
    2 d_q |v_p| along v_p, less across it). A joint without a velocity limit leaves the
    quadratic term's share of its speed out.
    """
    arm = water.arm
    model = arm.model
    data = model.createData()   # its own: the water's data is the plant's drag's
    qp = arm.to_pin(q)
    pin.computeJointJacobians(model, data, qp)
    vlim = arm.to_pin(np.where(np.isfinite(arm.velocity_limit) & (arm.velocity_limit > 0.0),
                               arm.velocity_limit, 0.0))
    damping = np.zeros((model.nv, model.nv))
    for jid, dl, dq, to_point, _ in water._drag:
        jac = np.reshape(pin.getJointJacobian(model, data, jid, pin.LOCAL), (6, model.nv))
        jp = to_point @ jac   # 3 x nv, m/s per rad/s
        speed = float(np.linalg.norm(jp, axis=0) @ vlim)                    # m/s
        damping += (dl + 2.0 * dq * speed) * (jp.T @ jp)
    return arm.matrix_from_pin(damping)


def stiffness(arm: ArmModel, water: Optional[Hydrodynamics] = None,
              extra_slope: Optional[np.ndarray] = None,
              count: int = STIFFNESS_CONFIGURATIONS) -> PlantStiffness:
    """
    Return the plant's largest damping rate, lambda_max(H^-1(q) df/dq') over configurations.

    df/dq' is the friction's largest slope (:meth:`ArmModel.friction_slope`: viscous, the
    Coulomb tanh's slope at rest, Stribeck, sigmoid) plus, in water, the drag's
    (:func:`_drag_damping`, added mass in H). H^-1 D with D symmetric positive semi-definite has
    real eigenvalues >= 0 (those of L^-1 D L^-T, H = L L^T). Left out: the velocity terms of
    C(q, q') q' and the position stiffness of g(q), small next to a stiff joint's damping.

    :param arm: the plant's model (in water: ``water.arm``, which carries the added mass)
    :param water: the water's forces, or None in air
    :param extra_slope: N m s/rad per joint, the largest slope of a plant's extra friction
        torque (its ``slope()``), or None
    :param count: configurations (:meth:`ArmModel.configurations`, q = 0 among them)
    """
    slope = arm.friction_slope()
    if extra_slope is not None:
        slope = slope + np.asarray(extra_slope, dtype=float)
    slope = np.diag(slope)
    best = PlantStiffness(0.0, arm.joint_names[0], np.zeros(arm.nv))
    for q in arm.configurations(count):
        d = slope if water is None or not water._drag else slope + _drag_damping(water, q)
        hinv_d = np.linalg.solve(arm.inertia(q), d)
        rate = float(np.max(np.abs(np.linalg.eigvals(hinv_d))))
        if rate > best.rate:
            j = int(np.argmax(np.abs(np.diag(hinv_d))))
            best = PlantStiffness(rate, arm.joint_names[j], q.copy())
    return best


def _stiffness_of(arm: ArmModel, water: Optional[Hydrodynamics],
                  extra_slope: Optional[np.ndarray]) -> PlantStiffness:
    """
    Return :func:`stiffness`, kept on a dry ``arm`` for the next plant of the same terms.

    A study builds one plant per run from the same model: the 64 configurations are taken once.
    The key holds what ``stiffness`` reads besides the links (friction slope, rotor inertia);
    the links' inertias of a built model do not change (a changed plant is a new model).
    """
    if water is not None:
        return stiffness(arm.fork(), water, extra_slope)
    key = (arm.friction_slope().tobytes(), np.asarray(arm.model.armature).tobytes(),
           None if extra_slope is None else np.asarray(extra_slope, dtype=float).tobytes())
    cache = arm.__dict__.setdefault('_plant_stiffness', {})
    if key not in cache:
        # on a fork: the configurations' crba calls leave the arm's own data untouched
        cache[key] = stiffness(arm.fork(), None, extra_slope)
    return cache[key]


class Plant:
    """
    State (q, q') of the arm, advanced one fixed physics step at a time.

    The effort is held constant over each step (zero-order hold); the acceleration is
    ``ArmModel.forward_dynamics`` (one ``pin.aba`` call, friction f(q') included).

    In water (``hydro`` with a term that acts) the plant integrates a copy of the arm whose
    links carry their added mass, and the water's buoyancy and drag
    (:class:`~manip_observer.core.hydro.Hydrodynamics`) enter every ``pin.aba`` call: buoyancy as a
    joint torque at every RK4 stage, drag as external forces evaluated once per step at the
    step's start and held over it like the effort.

    Each RK4 step is at most ``MAX_STIFF_STEP`` / h long (h = :attr:`stiffness`'s rate): a
    longer advance is taken as equal sub-steps (:meth:`substeps`). A plant that would need more
    than ``MAX_SUBSTEPS`` per physics period is refused.
    """

    def __init__(self, model: ArmModel, q0: np.ndarray, v0: Optional[np.ndarray] = None,
                 physics_rate: float = 1500.0, hydro: Optional[HydroParams] = None,
                 extra_torque: Optional[Callable[[np.ndarray, np.ndarray], np.ndarray]] = None,
                 stability_rule: bool = True):
        """
        Create the plant.

        :param model: the arm (in air)
        :param q0: initial positions (rad)
        :param v0: initial velocities (rad/s), default 0
        :param physics_rate: integration rate (Hz)
        :param hydro: the water around the arm; None, or no term acting: in air
        :param extra_torque: ``f(q, v) -> N m`` (joint order) added to the effort at every RK4
            stage, a torque of the plant that the model lacks (e.g. Coulomb friction,
            :class:`~manip_observer.offline.mismatch.CoulombFriction`); None: none. Not in water.
            Its damping counts in :attr:`stiffness` when it has a ``slope()`` (N m s/rad per
            joint, its largest d(-torque)/dv)
        :param stability_rule: sub-step by the stiffness rule; False: one RK4 step per
            advance whatever its length (tests of the rule)
        :raises ModelError: on unusable hydrodynamic parameters
        :raises StiffPlantError: when one physics period needs more than ``MAX_SUBSTEPS``
        """
        if not physics_rate > 0.0:
            raise ValueError(f'physics_rate: must be > 0 Hz, got {physics_rate}')
        if extra_torque is not None and hydro is not None and hydro.enabled():
            raise ValueError('extra_torque: not supported in water (hydro) yet')
        self.water = hydrodynamics(model, hydro)
        if self.water is not None:
            model = self.water.arm
        self.model = model.fork()
        self.extra_torque = extra_torque
        self.dt = 1.0 / physics_rate  # s
        self.q = np.array(q0, dtype=float)
        self.v = np.zeros(model.nv) if v0 is None else np.array(v0, dtype=float)
        self.t = 0.0
        self.steps = 0
        self.stability_rule = stability_rule
        slope = getattr(extra_torque, 'slope', None)
        self.stiffness = _stiffness_of(model, self.water, None if slope is None else slope())
        #: s, the longest stable RK4 step (inf: no damping)
        self.max_step = (MAX_STIFF_STEP / self.stiffness.rate if self.stiffness.rate > 0.0
                         else math.inf)
        # the most physics periods one RK4 step may span (a test of ints per advance)
        self._single = (math.inf if not stability_rule or math.isinf(self.max_step) else
                        max(0, math.floor(self.max_step / self.dt + 1e-9)))
        n = self.substeps(1)
        if n > MAX_SUBSTEPS:
            raise StiffPlantError(
                f'physics_rate: {physics_rate:g} Hz needs {n} RK4 sub-steps per period (more '
                f'than {MAX_SUBSTEPS}) for the damping rate {self.stiffness.rate:.4g} 1/s of '
                f'joint {self.stiffness.joint}; raise physics_rate to at least '
                f'{self.stiffness.rate / (MAX_STIFF_STEP * MAX_SUBSTEPS):.5g} Hz or lower '
                'its damping')

    def substeps(self, steps: int) -> int:
        """
        Return the RK4 sub-steps that an advance of ``steps`` physics periods is taken in.

        The fewest equal sub-steps each at most :attr:`max_step` long; 1 without the rule.

        :param steps: physics periods, >= 1
        """
        if not self.stability_rule:
            return 1
        # the 1e-9: a step that is max_step long to rounding is one sub-step, not two
        return max(1, math.ceil(steps * self.dt / self.max_step - 1e-9))

    def describe_step(self, steps: int = 1) -> str:
        """
        Return the RK4 step of an advance of ``steps`` periods, for start-up lines.

        E.g. ``RK4 step 0.667 ms x1 (max h dt = 0.0704, h = 106 1/s on joint elbow)``.
        """
        n = self.substeps(steps)
        h = steps * self.dt / n   # s
        return (f'RK4 step {h * 1e3:.3g} ms x{n} (max h dt = {self.stiffness.rate * h:.3g}, '
                f'h = {self.stiffness.rate:.4g} 1/s on joint {self.stiffness.joint})')

    def _f(self, q: np.ndarray, v: np.ndarray, tau: np.ndarray):
        if self.extra_torque is not None:
            tau = tau + self.extra_torque(q, v)
        return v, self.model.forward_dynamics(q, v, tau)

    def step(self, tau: np.ndarray) -> None:
        """Advance one physics step under the effort ``tau`` (N m), held over the step."""
        self.advance(tau, 1)

    def advance(self, tau: np.ndarray, steps: int) -> None:
        """
        Advance ``steps`` physics periods under the effort ``tau`` (N m), held over them.

        The step is ``steps`` / ``physics_rate`` long; ``advance(tau, 1)`` is :meth:`step`.
        RK4's error per unit time grows as the step's fourth power: ``steps`` > 1 only where
        the effort is held anyway and the state is not needed in between (the offline
        experiment's ``max_physics_step``). A step longer than :attr:`max_step` is taken as
        :meth:`substeps` equal RK4 steps. In water it is ``steps`` steps of one period (each
        in its sub-steps): the drag is held over one such step, a first-order approximation
        that a longer step would make coarser.

        :param tau: the effort (N m), held over the step
        :param steps: physics periods, >= 1
        """
        if self.water is not None:
            n = self.substeps(1)
            h = self.dt / n if n > 1 else self.dt   # s (dt exactly without sub-steps)
            for _ in range(steps * n):
                self._step_in_water(tau, h)
            self.steps += steps
            self.t = self.steps * self.dt
            return
        if steps <= self._single:
            self._rk4(tau, steps * self.dt)   # s (1 * dt is dt exactly: step() is unchanged)
        else:
            n = self.substeps(steps)
            h = steps * self.dt / n   # s
            for _ in range(n):
                self._rk4(tau, h)
        self.steps += steps
        self.t = self.steps * self.dt

    def _rk4(self, tau: np.ndarray, h: float) -> None:
        """Take one RK4 step of ``h`` seconds under the effort ``tau`` (N m), held over it."""
        q, v = self.q, self.v
        if self.model.in_pin_order and self.model.linear_dynamics and self.extra_torque is None:
            # the same arithmetic as forward_dynamics without its order conversions (the
            # offline experiment spends most of its time here)
            model, data, F = self.model.model, self.model.data, self.model.F
            aba = pin.aba
            k1q, k1v = v, aba(model, data, q, v, tau - F * v)
            k2q = v + 0.5 * h * k1v
            k2v = aba(model, data, q + 0.5 * h * k1q, k2q, tau - F * k2q)
            k3q = v + 0.5 * h * k2v
            k3v = aba(model, data, q + 0.5 * h * k2q, k3q, tau - F * k3q)
            k4q = v + h * k3v
            k4v = aba(model, data, q + h * k3q, k4q, tau - F * k4q)
        else:
            k1q, k1v = self._f(q, v, tau)
            k2q, k2v = self._f(q + 0.5 * h * k1q, v + 0.5 * h * k1v, tau)
            k3q, k3v = self._f(q + 0.5 * h * k2q, v + 0.5 * h * k2v, tau)
            k4q, k4v = self._f(q + h * k3q, v + h * k3v, tau)
        self.q = q + h / 6.0 * (k1q + 2 * k2q + 2 * k3q + k4q)
        self.v = v + h / 6.0 * (k1v + 2 * k2v + 2 * k3v + k4v)

    def _step_in_water(self, tau: np.ndarray, h: float) -> None:
        arm = self.model
        model, data, F, aba = arm.model, arm.data, arm.F, pin.aba
        q, v = arm.to_pin(self.q), arm.to_pin(self.v)
        tau, F = arm.to_pin(tau), arm.to_pin(F)
        if arm.linear_friction:
            def fr(vp):
                return F * vp
        else:
            def fr(vp):  # the full friction model (Coulomb, offset), in Pinocchio's order
                return arm.to_pin(arm.friction(arm.from_pin(vp)))
        # buoyancy at every stage (one generalized-gravity call, it keeps RK4's order and the
        # energy); the drag once per step, held over it like the effort
        lift = self.water.lift_torque
        fext = self.water.drag_forces(q, v)
        k1q, k1v = v, aba(model, data, q, v, tau - fr(v) + lift(q), fext)
        k2q = v + 0.5 * h * k1v
        q2 = q + 0.5 * h * k1q
        k2v = aba(model, data, q2, k2q, tau - fr(k2q) + lift(q2), fext)
        k3q = v + 0.5 * h * k2v
        q3 = q + 0.5 * h * k2q
        k3v = aba(model, data, q3, k3q, tau - fr(k3q) + lift(q3), fext)
        k4q = v + h * k3v
        q4 = q + h * k3q
        k4v = aba(model, data, q4, k4q, tau - fr(k4q) + lift(q4), fext)
        self.q = arm.from_pin(q + h / 6.0 * (k1q + 2 * k2q + 2 * k3q + k4q))
        self.v = arm.from_pin(v + h / 6.0 * (k1v + 2 * k2v + 2 * k3v + k4v))

    def acceleration(self, tau: np.ndarray) -> np.ndarray:
        """Return q'' (rad/s^2) at the current state under ``tau`` (the water's forces too)."""
        if self.water is None:
            if self.extra_torque is not None:
                tau = tau + self.extra_torque(self.q, self.v)
            return self.model.forward_dynamics(self.q, self.v, tau)
        arm = self.model
        qp, vp = arm.to_pin(self.q), arm.to_pin(self.v)
        fext = self.water.drag_forces(qp, vp)
        tau_net = arm.to_pin(tau - arm.friction(self.v)) + self.water.lift_torque(qp)
        return arm.from_pin(np.array(pin.aba(arm.model, arm.data, qp, vp, tau_net, fext)))

    def holding_torque(self) -> np.ndarray:
        """
        Return the effort (N m) that holds the arm at rest where it is: g(q), less buoyancy.

        In air this is the model's g(q); in water, g(q) minus the buoyancy's torque.
        """
        if self.water is None:
            return self.model.gravity(self.q)
        return self.water.gravity(self.q)
