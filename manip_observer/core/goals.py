"""
Goals given at run time: joint trajectories through points, checked against the arm's limits.

A goal names some or all of the arm's joints (in any order) and gives points: positions, with
velocities and accelerations optional, each at a ``time_from_start`` that strictly increases
from 0. The trajectory starts at the desired state in force (q_d, q_d', q_d'') at the goal's
start time, so that the torque of eq. (6) does not step, and runs through the points on quintic
segments, one per interval (position, velocity and acceleration continuous: C^2). Where the
points carry no velocities, the knots' velocities and accelerations are those of the clamped
cubic spline through the points (the start's velocity at the start, rest at the end); where
they carry velocities only, each knot's acceleration is the mean of the two cubic Hermite
segments' meeting there. A last point that is not at rest is followed by a smooth stop.

Before a goal runs, its path is sampled between the points (not only at them) against the URDF
position and velocity limits and a share of the effort limits, the effort being the model's
inverse dynamics (H q_d'' + C q_d' + f(q_d') + g: gravity and friction included). A goal that
leaves them is refused whole, with the fastest duration (all its times stretched by one
factor) that would fit; the timing is never stretched silently.
"""

from dataclasses import dataclass
import math
from typing import Optional, Sequence, Tuple

import numpy as np

from .model import ArmModel
from .trajectory import stopping


#: samples per segment of a goal when its path is checked against the limits (at least)
CHECK_SAMPLES_PER_SEGMENT = 8
#: samples of a whole goal's path, shared by its segments beyond the minimum: the check (two
#: model evaluations a sample, about 30 us each) runs in the controller's callback and must
#: stay within a few ms, below the watchdog's input_timeout
CHECK_SAMPLES = 240
#: the longest stretch of a goal's times considered when looking for a feasible duration
MAX_STRETCH = 64.0


class GoalError(ValueError):
    """A goal that is refused whole; the message is one line, the reason."""


@dataclass
class JointGoal:
    """A checked goal: the arm's joints it moves and its points, in the arm's joint order."""

    joints: np.ndarray                     # indices into the arm's joints, ascending
    times: np.ndarray                      # s from the start, strictly increasing, > 0
    positions: np.ndarray                  # rad, (points, joints)
    velocities: Optional[np.ndarray]       # rad/s, (points, joints), or None: the spline's
    accelerations: Optional[np.ndarray]    # rad/s^2, (points, joints), or None

    def stretched(self, factor: float) -> 'JointGoal':
        """
        Return the goal with every time multiplied by ``factor``.

        Velocities are divided by it, accelerations by its square.

        :param factor: > 0
        """
        return JointGoal(
            self.joints, self.times * factor, self.positions,
            None if self.velocities is None else self.velocities / factor,
            None if self.accelerations is None else self.accelerations / factor**2)

    @property
    def duration(self) -> float:
        """Return the last point's time from the start (s)."""
        return float(self.times[-1])


def _field(name: str, values: Sequence[float], size: int, index: int,
           optional: bool) -> Optional[np.ndarray]:
    arr = np.asarray(list(values), dtype=float)
    if optional and arr.size == 0:
        return None
    if arr.size != size:
        raise GoalError(f'point {index}: {arr.size} {name} for {size} joints')
    if not np.all(np.isfinite(arr)):
        raise GoalError(f'point {index}: a non-finite value in {name}')
    return arr


def parse_goal(arm_joints: Sequence[str], names: Sequence[str],
               points: Sequence[Tuple[Sequence[float], Sequence[float], Sequence[float], float]],
               allow_partial: bool = False) -> JointGoal:
    """
    Check a goal's joint names and points; return it in the arm's joint order.

    :param arm_joints: the arm's joints, in the order of its vectors
    :param names: the goal's joint names, in the order of its points' values
    :param points: per point (positions, velocities, accelerations, time_from_start in s);
        velocities and accelerations may be empty (on every point alike)
    :param allow_partial: accept a goal for a subset of the joints
    :raises GoalError: on an unknown or repeated joint, a partial goal (unless allowed), a length
        that disagrees with the names, a non-finite value, or times that do not strictly
        increase from 0
    """
    index = {name: j for j, name in enumerate(arm_joints)}
    seen = set()
    for name in names:
        if name not in index:
            raise GoalError(f'unknown joint {name!r} (the arm has {", ".join(arm_joints)})')
        if name in seen:
            raise GoalError(f'joint {name!r} given twice')
        seen.add(name)
    if not names:
        raise GoalError('no joint names')
    missing = [name for name in arm_joints if name not in seen]
    if missing and not allow_partial:
        raise GoalError(f'joint {", ".join(missing)} missing (allow_partial_joints_goal is '
                        'false)')
    order = np.argsort([index[name] for name in names])
    m = len(names)
    pos, vel, acc, times = [], [], [], []
    for i, (p, v, a, t) in enumerate(points):
        pos.append(_field('positions', p, m, i, optional=False))
        vel.append(_field('velocities', v, m, i, optional=True))
        acc.append(_field('accelerations', a, m, i, optional=True))
        if not math.isfinite(t):
            raise GoalError(f'point {i}: time_from_start is not finite')
        if t <= (times[-1] if times else 0.0):
            raise GoalError(f'point {i}: time_from_start {t:.6g} s does not increase (from '
                            f'{times[-1] if times else 0.0:.6g} s)')
        times.append(float(t))
    for what, values in (('velocities', vel), ('accelerations', acc)):
        given = [x is not None for x in values]
        if any(given) and not all(given):
            raise GoalError(f'{what} on some points only')
    if acc and acc[0] is not None and vel[0] is None:
        raise GoalError('accelerations without velocities')
    return JointGoal(
        joints=np.array(sorted(index[name] for name in names), dtype=int),
        times=np.array(times),
        positions=np.array(pos)[:, order],
        velocities=None if not vel or vel[0] is None else np.array(vel)[:, order],
        accelerations=None if not acc or acc[0] is None else np.array(acc)[:, order])


def spline_knots(times: np.ndarray, q: np.ndarray, v_start: np.ndarray,
                 v_end: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """
    Return the velocities and accelerations at the knots of the clamped cubic spline.

    :param times: s, the knots' times (k + 1), strictly increasing
    :param q: rad, the knots' positions (k + 1, joints)
    :param v_start: rad/s per joint at the first knot
    :param v_end: rad/s per joint at the last knot
    :returns: (velocities, accelerations), each (k + 1, joints); the accelerations at the
        inner knots are the spline's (continuous there), at the ends those of the end segments
    """
    h = np.diff(times)
    k = h.size
    n = q.shape[1]
    v = np.zeros((k + 1, n))
    v[0], v[-1] = v_start, v_end
    if k > 1:
        # C^2 at the inner knots: h_i v_{i-1} + 2 (h_{i-1} + h_i) v_i + h_{i-1} v_{i+1}
        #   = 3 (h_i (q_i - q_{i-1}) / h_{i-1} + h_{i-1} (q_{i+1} - q_i) / h_i)
        a_mat = np.zeros((k - 1, k - 1))
        rhs = np.zeros((k - 1, n))
        for r, i in enumerate(range(1, k)):
            a_mat[r, r] = 2.0 * (h[i - 1] + h[i])
            rhs[r] = 3.0 * (h[i] * (q[i] - q[i - 1]) / h[i - 1]
                            + h[i - 1] * (q[i + 1] - q[i]) / h[i])
            if r > 0:
                a_mat[r, r - 1] = h[i]
            else:
                rhs[r] -= h[i] * v[0]
            if r < k - 2:
                a_mat[r, r + 1] = h[i - 1]
            else:
                rhs[r] -= h[i - 1] * v[-1]
        v[1:-1] = np.linalg.solve(a_mat, rhs)
    return v, hermite_accelerations(times, q, v)


def hermite_accelerations(times: np.ndarray, q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """
    Return each knot's acceleration: the mean of the cubic Hermite segments' meeting there.

    :param times: s, (k + 1)
    :param q: rad, (k + 1, joints)
    :param v: rad/s, (k + 1, joints)
    """
    h = np.diff(times)[:, None]
    dq = np.diff(q, axis=0)
    start = (6.0 * dq / h - 4.0 * v[:-1] - 2.0 * v[1:]) / h   # each segment's at its start
    end = (-6.0 * dq / h + 2.0 * v[:-1] + 4.0 * v[1:]) / h     # and at its end
    a = np.zeros_like(q)
    a[0], a[-1] = start[0], end[-1]
    a[1:-1] = 0.5 * (start[1:] + end[:-1])
    return a


class QuinticSegment:
    """One quintic from (q0, v0, a0) at t0 to (q1, v1, a1) at t0 + T (the Hermite quintic)."""

    def __init__(self, t0: float, duration: float, start: Tuple[np.ndarray, ...],
                 end: Tuple[np.ndarray, ...]):
        """
        Create the segment.

        :param t0: s, its start
        :param duration: s, T > 0
        :param start: (q, v, a) at t0 (rad, rad/s, rad/s^2 per joint)
        :param end: (q, v, a) at t0 + T
        """
        T = float(duration)
        q0, v0, a0 = (np.asarray(x, dtype=float) for x in start)
        q1, v1, a1 = (np.asarray(x, dtype=float) for x in end)
        self.t0, self.t_end = float(t0), float(t0) + T
        h = q1 - q0 - v0 * T - a0 * T**2 / 2.0   # what the cubic to quintic terms must add
        dv = v1 - v0 - a0 * T
        da = a1 - a0
        c3 = (20.0 * h - 8.0 * dv * T + da * T**2) / (2.0 * T**3)
        c4 = (-30.0 * h + 14.0 * dv * T - 2.0 * da * T**2) / (2.0 * T**4)
        c5 = (12.0 * h - 6.0 * dv * T + da * T**2) / (2.0 * T**5)
        self._c = (q0, v0, a0 / 2.0, c3, c4, c5)

    def sample(self, t):
        """
        Return q_d (rad), q_d' (rad/s) and q_d'' (rad/s^2) at time ``t`` (s) of the segment.

        :param t: time (s), within [t0, t0 + T] (outside: the polynomial continued); an array
            of k times gives arrays of shape (k, joints)
        """
        tau = np.asarray(t, dtype=float) - self.t0
        if tau.ndim:
            tau = tau[:, None]
        c0, c1, c2, c3, c4, c5 = self._c
        q = c0 + tau * (c1 + tau * (c2 + tau * (c3 + tau * (c4 + tau * c5))))
        v = c1 + tau * (2 * c2 + tau * (3 * c3 + tau * (4 * c4 + tau * 5 * c5)))
        a = 2 * c2 + tau * (6 * c3 + tau * (12 * c4 + tau * 20 * c5))
        return q, v, a


class PointsTrajectory:
    """
    q_d(t) through knots on quintic segments (C^2), at rest at the last one.

    Before the first knot its position is held at rest; from the last knot on, the last's.
    Its interface is :class:`~manip_observer.core.trajectory.QuinticTrajectory`'s (``t0``,
    ``t_end``, ``q_goal``, :meth:`sample`).
    """

    def __init__(self, times: np.ndarray, q: np.ndarray, v: np.ndarray, a: np.ndarray):
        """
        Create the trajectory.

        :param times: s, the knots' times (absolute), strictly increasing, at least two
        :param q: rad, (knots, joints)
        :param v: rad/s, (knots, joints); the last row must be 0 (see :func:`plan`)
        :param a: rad/s^2, (knots, joints); the last row must be 0
        """
        self.times = np.asarray(times, dtype=float)
        self.segments = [QuinticSegment(self.times[i], self.times[i + 1] - self.times[i],
                                        (q[i], v[i], a[i]), (q[i + 1], v[i + 1], a[i + 1]))
                         for i in range(self.times.size - 1)]
        self.q_start = np.asarray(q[0], dtype=float)
        self.q_goal = np.asarray(q[-1], dtype=float)

    @property
    def t0(self) -> float:
        """Return the start time (s)."""
        return float(self.times[0])

    @property
    def t_end(self) -> float:
        """Return the time of the last knot (s)."""
        return float(self.times[-1])

    def sample(self, t: float) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
        """
        Return q_d (rad), q_d' (rad/s) and q_d'' (rad/s^2) at time ``t`` (s).

        :param t: time (s)
        """
        if t < self.t0:
            return self.q_start.copy(), np.zeros(self.q_start.size), np.zeros(self.q_start.size)
        if t >= self.t_end:
            return self.q_goal.copy(), np.zeros(self.q_goal.size), np.zeros(self.q_goal.size)
        i = min(int(np.searchsorted(self.times, t, side='right')) - 1, len(self.segments) - 1)
        return self.segments[i].sample(t)

    def sample_many(self, ts: np.ndarray) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
        """
        Return q_d, q_d', q_d'' at the times ``ts`` (s) within [t0, t_end], each (k, joints).

        :param ts: s, ascending
        """
        ts = np.asarray(ts, dtype=float)
        n = self.q_goal.size
        out = [np.zeros((ts.size, n)) for _ in range(3)]
        index = np.clip(np.searchsorted(self.times, ts, side='right') - 1, 0,
                        len(self.segments) - 1)
        for i in np.unique(index):
            mask = index == i
            for arr, part in zip(out, self.segments[i].sample(ts[mask])):
                arr[mask] = part
        return out[0], out[1], out[2]

    def check_times(self) -> np.ndarray:
        """Return the times the path is checked at: every segment sampled, ends included (s)."""
        count = max(CHECK_SAMPLES_PER_SEGMENT, CHECK_SAMPLES // len(self.segments))
        parts = [np.linspace(s.t0, s.t_end, count + 1)[:-1] for s in self.segments]
        return np.concatenate(parts + [np.array([self.t_end])])


class PartialTrajectory:
    """A goal's trajectory on some joints; the others continue the trajectory they were on."""

    def __init__(self, own: PointsTrajectory, joints: np.ndarray, other):
        """
        Create the combination.

        :param own: the goal's trajectory on its joints (full-size vectors; only ``joints``
            of it are used)
        :param joints: the goal's joints, indices into the arm's
        :param other: the trajectory the other joints continue (``sample``, ``t_end``)
        """
        self.own, self.joints, self.other = own, np.asarray(joints, dtype=int), other
        # where the others end (a trajectory that goes on, the excitation: where they are then)
        end = getattr(other, 'q_goal', None)
        q_goal = np.array(other.sample(own.t_end)[0] if end is None else end, dtype=float)
        q_goal[self.joints] = own.q_goal[self.joints]
        self.q_goal = q_goal

    @property
    def t0(self) -> float:
        """Return the goal's start time (s)."""
        return self.own.t0

    @property
    def t_end(self) -> float:
        """Return the later of the goal's end and the other joints' trajectory's (s)."""
        return max(self.own.t_end, self.other.t_end)

    def sample(self, t: float) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
        """
        Return q_d (rad), q_d' (rad/s) and q_d'' (rad/s^2) at time ``t`` (s).

        :param t: time (s)
        """
        q, v, a = (np.array(x, dtype=float) for x in self.other.sample(t))
        qo, vo, ao = self.own.sample(t)
        j = self.joints
        q[j], v[j], a[j] = qo[j], vo[j], ao[j]
        return q, v, a

    def sample_many(self, ts: np.ndarray) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Return q_d, q_d', q_d'' at the times ``ts`` (s), each (k, joints)."""
        rows = [self.other.sample(t) for t in ts]
        q, v, a = (np.array([r[i] for r in rows], dtype=float) for i in range(3))
        qo, vo, ao = self.own.sample_many(ts)
        j = self.joints
        q[:, j], v[:, j], a[:, j] = qo[:, j], vo[:, j], ao[:, j]
        return q, v, a

    def check_times(self) -> np.ndarray:
        """Return the goal's check times (s); see :meth:`PointsTrajectory.check_times`."""
        return self.own.check_times()


def plan(goal: JointGoal, t0: float, state: Tuple[np.ndarray, np.ndarray, np.ndarray],
         a_max: np.ndarray, previous=None, min_stop: float = 0.25):
    """
    Return the trajectory of a goal from the desired state at its start.

    :param goal: the checked goal
    :param t0: s, its start time
    :param state: (q_d, q_d', q_d'') at t0, full-size (rad, rad/s, rad/s^2)
    :param a_max: rad/s^2 per joint, the deceleration of the stop after a last point that is
        not at rest
    :param previous: the trajectory the joints outside the goal continue (needed for a
        partial goal)
    :param min_stop: s, the shortest such stop
    """
    q0, v0, a0 = (np.asarray(x, dtype=float) for x in state)
    n = q0.size
    j = goal.joints
    k = goal.times.size
    times = np.concatenate([[t0], t0 + goal.times])
    q = np.tile(q0, (k + 1, 1))
    q[1:, j] = goal.positions
    if goal.velocities is None:
        v_end = np.zeros(n)
        v, a = spline_knots(times, q, v0, v_end)
        a[-1] = 0.0
    else:
        v = np.zeros((k + 1, n))
        v[0] = v0
        v[1:, j] = goal.velocities
        if goal.accelerations is None:
            a = hermite_accelerations(times, q, v)
        else:
            a = np.zeros((k + 1, n))
            a[1:, j] = goal.accelerations
    a[0] = a0
    if np.any(v[-1] != 0.0) or np.any(a[-1] != 0.0):
        # a last point in motion: a smooth stop follows it (held still there would step q_d')
        stop = stopping(q[-1], v[-1], a[-1], times[-1], a_max, min_stop)
        times = np.append(times, stop.t_end)
        q = np.vstack([q, stop.q_goal])
        v = np.vstack([v, np.zeros(n)])
        a = np.vstack([a, np.zeros(n)])
    own = PointsTrajectory(times, q, v, a)
    if j.size == n:
        return own
    if previous is None:
        raise GoalError('a partial goal needs the trajectory the other joints are on')
    return PartialTrajectory(own, j, previous)


@dataclass
class Limits:
    """What a goal's path must keep to."""

    lower: np.ndarray         # rad per joint (-inf: none)
    upper: np.ndarray         # rad per joint (inf: none)
    velocity: np.ndarray      # rad/s per joint (inf: none)
    effort: np.ndarray        # N m per joint, the share of the URDF limit (inf: none)

    @classmethod
    def of(cls, arm: ArmModel, effort_share: float) -> 'Limits':
        """
        Return the URDF limits, the effort limits times ``effort_share``.

        :param arm: the model
        :param effort_share: in (0, 1]
        """
        def set_or_inf(x):
            x = np.asarray(x, dtype=float)
            return np.where(np.isfinite(x) & (x > 0), x, np.inf)
        return cls(np.where(np.isfinite(arm.lower_limit), arm.lower_limit, -np.inf),
                   np.where(np.isfinite(arm.upper_limit), arm.upper_limit, np.inf),
                   set_or_inf(arm.velocity_limit), effort_share * set_or_inf(arm.effort_limit))


class PathEffort:
    """
    A path's samples and its inverse dynamics split by how they scale with a time stretch.

    Stretching every time of a goal by k (from rest) leaves its positions and divides its
    velocities by k and accelerations by k^2, so the effort at a sample is
    tau(k) = (H q_d'' + C q_d' q_d') / k^2 + f(q_d' / k) + g: one model evaluation per
    sample gives the effort at every stretch.
    """

    def __init__(self, arm: ArmModel, traj):
        """
        Sample ``traj`` and evaluate the model there.

        :param arm: the model
        :param traj: a :class:`PointsTrajectory` or :class:`PartialTrajectory`
        """
        self.arm = arm
        self.t0 = traj.t0
        self.ts = traj.check_times()
        self.q, self.v, self.a = traj.sample_many(self.ts)
        self.g = np.array([arm.gravity(q) for q in self.q])   # N m, the net weight included
        full = np.array([arm.inverse_dynamics(q, v, a)
                         for q, v, a in zip(self.q, self.v, self.a)])
        self.inertial = full - arm.friction(self.v) - self.g   # N m, H q_d'' + C q_d' q_d'

    def effort(self, stretch: float = 1.0) -> np.ndarray:
        """Return the inverse dynamics at every sample (N m) with the times stretched."""
        return self.inertial / stretch**2 + self.arm.friction(self.v / stretch) + self.g


def violation(arm: ArmModel, traj, limits: Limits,
              path: Optional[PathEffort] = None) -> Tuple[str, str]:
    """
    Sample a trajectory's path between its knots; return what leaves the limits first.

    :param arm: the model (its inverse dynamics)
    :param traj: a :class:`PointsTrajectory` or :class:`PartialTrajectory`
    :param limits: the limits
    :param path: its samples, when already evaluated
    :returns: (kind, description): kind '' when within every limit, else 'position',
        'velocity' or 'effort'
    """
    p = path or PathEffort(arm, traj)
    ts, q, v = p.ts - p.t0, p.q, p.v
    names = arm.joint_names
    out = (q < limits.lower - 1e-9) | (q > limits.upper + 1e-9)
    if out.any():
        i, j = np.argwhere(out)[0]
        return 'position', (f'joint {names[j]} at {q[i, j]:.4g} rad at {ts[i]:.3f} s, outside '
                            f'its limits [{limits.lower[j]:.4g}, {limits.upper[j]:.4g}]')
    fast = np.abs(v) > limits.velocity * (1.0 + 1e-9)
    if fast.any():
        i, j = np.argwhere(fast)[0]
        return 'velocity', (f'joint {names[j]} at {v[i, j]:.4g} rad/s at {ts[i]:.3f} s, '
                            f'beyond its velocity limit {limits.velocity[j]:.4g}')
    tau = p.effort()
    big = np.abs(tau) > limits.effort
    if big.any():
        i, j = np.argwhere(big)[0]
        return 'effort', (f'joint {names[j]} needs {tau[i, j]:.4g} N m at {ts[i]:.3f} s, '
                          f'beyond {limits.effort[j]:.4g} N m')
    return '', ''


def _least_stretch(path: PathEffort, limits: Limits) -> float:
    """Return the smallest stretch (>= 1) within the velocity and effort limits, or inf."""
    with np.errstate(divide='ignore', invalid='ignore'):
        k_v = float(np.max(np.abs(path.v) / limits.velocity, initial=1.0))
    fits = lambda k: bool(np.all(np.abs(path.effort(k)) <= limits.effort))  # noqa: E731
    if fits(k_v):
        return k_v
    if not fits(MAX_STRETCH):
        return math.inf
    lo, hi = k_v, MAX_STRETCH
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if fits(mid) else (mid, hi)
    return hi


def check_goal(arm: ArmModel, goal: JointGoal, t0: float,
               state: Tuple[np.ndarray, np.ndarray, np.ndarray], limits: Limits,
               a_max: np.ndarray, previous=None):
    """
    Return a goal's trajectory when its path keeps to the limits; refuse it otherwise.

    :param arm: the model
    :param goal: the checked goal
    :param t0: s, its start time
    :param state: (q_d, q_d', q_d'') at t0
    :param limits: what the path must keep to
    :param a_max: rad/s^2 per joint, see :func:`plan`
    :param previous: the trajectory the joints outside a partial goal continue
    :raises GoalError: naming the first limit left and the fastest duration that fits (when
        a slower timing would fit)
    """
    traj = plan(goal, t0, state, a_max, previous)
    path = PathEffort(arm, traj)
    kind, what = violation(arm, traj, limits, path)
    if not kind:
        return traj
    if kind == 'position':
        # the points' positions do not depend on the timing: no duration fixes it
        raise GoalError(f'the path leaves the position limits ({what})')
    stretch = _least_stretch(path, limits)
    # exact from rest; from a moving start the stretched path differs a little: checked, and
    # stretched further until it fits
    for _ in range(8):
        if not math.isfinite(stretch):
            raise GoalError(f'the path exceeds the {kind} limits ({what}), at any duration')
        stretch *= 1.0 + 1e-6
        longer = plan(goal.stretched(stretch), t0, state, a_max, previous)
        if not violation(arm, longer, limits)[0]:
            raise GoalError(f'the path exceeds the {kind} limits ({what}); the fastest feasible '
                            f'duration is {goal.duration * stretch:.3f} s (not '
                            f'{goal.duration:.3f} s)')
        stretch *= 1.05
    raise GoalError(f'the path exceeds the {kind} limits ({what})')


def rest_goal(arm_joints: Sequence[str], q: Sequence[float], duration: float) -> JointGoal:
    """
    Return a goal of one point: every joint to ``q`` at rest after ``duration``.

    :param arm_joints: the arm's joints
    :param q: rad per joint
    :param duration: s, > 0
    """
    return parse_goal(arm_joints, list(arm_joints), [(list(q), [], [], float(duration))])
