"""
Identification of the arm's model from logged positions and efforts (no ROS).

The model is linear in its parameters, tau = W(q, q', q'') theta, with per link the 10 inertial
parameters of Pinocchio's joint-torque regressor (``pin.computeJointTorqueRegressor``: m, m c,
the inertia about the joint origin) and per joint the rotor inertia (armature), viscous
friction F, smooth Coulomb friction F_c tanh(q'/v_s) (v_s fixed, not fitted) and a constant
offset; optionally (an arm in water) a per-link net weight: four columns equal to the gravity
part of the regressor for m and m c, so that buoyancy moves the gravity moments and not the
inertia.

Steps (:func:`identify`):

1. Non-causal smoothing (:func:`smooth`): a zero-phase Butterworth low-pass (4th order,
   applied forward and backward by ``scipy.signal.filtfilt``, so 8th order in effect, -6 dB at
   the cut-off) of the positions and of the effort alike; velocity and acceleration are central
   differences of the smoothed positions. The first and last ``1/cutoff`` s are dropped (filter
   edge effects).
2. The base parameters (:func:`base_parameters`): a QR decomposition with column pivoting of
   the regressor evaluated at random states (the structural rank, independent of the data)
   gives the independent columns and the combinations theta_b = theta_1 + K theta_2 that the
   data can determine.
3. The excitation: the condition number of the data's base regressor with unit-norm columns;
   above :data:`POOR_EXCITATION` it is poor and a warning is given.
4. A physically consistent fit (:func:`fit`): each link's 10 parameters through Pinocchio's
   log-Cholesky parametrisation (``pin.LogCholeskyParameters``: any real vector is a body with
   positive mass, positive-definite inertia and the triangle inequality), rotor inertia,
   viscous and Coulomb friction bounded at >= 0, by ``scipy.optimize.least_squares``; each
   joint's torque rows weighted by 1/std of that joint's effort; regularised toward the prior
   (the URDF's values) by ``regularisation`` x (each parameter's change in the normalised
   torque it produces)^2, so that what the data do not determine stays at the URDF's value.
   Unless given, the weight is chosen from :data:`REGULARISATION_CANDIDATES` by blocked
   cross-validation: the fitted time cut into :data:`VALIDATION_FOLDS` contiguous blocks, each
   scored by a fit on the others, the score the mean over blocks and joints of (residual RMS /
   the prior's residual RMS)^2, so that no joint is traded
   away; the weight of the least score is taken (at a tie the larger), then the fit is
   repeated on the whole fitted time. A short or poorly exciting recording thus ends up near
   the prior rather than fitted to its noise. (Taking the largest weight within 2 % of the
   best instead keeps up to a fifth of a link-mass error: the held-out residual is mostly the
   noise of the smoothed acceleration, about 1 N m on the PUMA's shoulder, and a 2 % margin
   of it hides what the closed loop's tracking shows: 0.40 deg against 0.09 deg at the least
   score on the identified study's mass x0.8 plant.) Each fit is solved by continuation from
   the largest candidate weight down to its own (see :func:`fit`).
5. The held-out check: the last ``holdout`` of the time is not fitted (nor used to choose the
   weight); the per-joint RMS of (filtered effort - W theta) there, for the prior and the
   identified model.
"""

from dataclasses import dataclass, field
from typing import Dict, List, Optional, Sequence

import numpy as np
import pinocchio as pin
from scipy import linalg, optimize, signal

from . import friction
from ..core.blas import on_one_blas_thread
from ..core.model import ArmModel, ModelError
from ..core.model_file import physical_problem


#: unit-column condition number of the base regressor above which the excitation is poor. A
#: sum-of-sines excitation over most of the PUMA's range gives about 20-60 (test_identification),
#: a 0.02 rad one above 1e4; 1000 is the usual order of the limit in the literature (Gautier's
#: "condition number of a few hundred" for a well-excited robot) with margin.
POOR_EXCITATION = 1000.0


#: Hz, default cut-off of the zero-phase smoothing: about 5x the highest frequency of a typical
#: excitation (<= 1 Hz), well below the 75 Hz Nyquist frequency of the 150 Hz potentiometers
DEFAULT_CUTOFF = 5.0


#: rad/s, default v_s of the smooth Coulomb friction tanh(v / v_s)
DEFAULT_COULOMB_VELOCITY = 0.05


#: the weights of the pull toward the prior (see :func:`fit`) that :func:`identify` chooses
#: from by validation when none is given
REGULARISATION_CANDIDATES = (1e-4, 1e-2, 1.0, 100.0)


#: contiguous blocks of the fitted time for choosing the weight: each scored by a fit on the
#: others (one block of the last quarter alone chooses between scores 1e-4 apart)
VALIDATION_FOLDS = 4


#: relative tolerance of the least-squares fit (cost, step and gradient): the cost is a mean
#: of squared normalised residuals of order 1e-2, far above it
FIT_TOLERANCE = 1e-9


#: the relative cost change that stops a solve: none in effect (1e-9 stops solves in the flat
#: valleys of small weights at 7x the optimum's cost); the step and gradient tolerances end it
COST_TOLERANCE = 1e-15


#: a solve that used its whole budget is continued once for as many evaluations (the final
#: fit only); a relative cost change below this over them ends it as converged: it moves along
#: directions the data leave free (7-joint Panda: 3e-7 to 7e-6 over 3000 more evaluations,
#: the held-out residual unchanged to 1e-4 N m)
STALL_TOLERANCE = 1e-4


#: the inertial parameters' names, Pinocchio's order (inertia about the joint origin)
INERTIAL_NAMES = ('m', 'mcx', 'mcy', 'mcz', 'Ixx', 'Ixy', 'Iyy', 'Ixz', 'Iyz', 'Izz')
JOINT_TERMS = ('armature', 'viscous', 'coulomb', 'offset')
NET_WEIGHT_NAMES = ('nw_m', 'nw_mcx', 'nw_mcy', 'nw_mcz')


class IdentificationError(ValueError):
    """Data that cannot be identified from (too short, no motion); the message is one line."""


@dataclass
class Smoothed:
    """Positions, velocities, accelerations and effort after the zero-phase smoothing."""

    t: np.ndarray       # s, (N,)
    q: np.ndarray       # rad, (N, n)
    v: np.ndarray       # rad/s
    a: np.ndarray       # rad/s^2
    tau: np.ndarray     # N m
    cutoff: float       # Hz
    rate: float         # Hz, the (uniform) sample rate


def smooth(t: np.ndarray, q: np.ndarray, tau: np.ndarray, cutoff: float = DEFAULT_CUTOFF,
           order: int = 4) -> Smoothed:
    """
    Smooth logged positions and effort without phase lag; differentiate the positions.

    Samples are first put on a uniform grid at the median interval (linear interpolation;
    the identity for uniformly stamped samples).

    :param t: s, sample times, increasing
    :param q: rad, (N, n) measured positions
    :param tau: N m, (N, n) effort applied at those times
    :param cutoff: Hz, the low-pass's cut-off (below half the sample rate)
    :param order: the Butterworth's order (applied twice: forward and backward)
    :raises IdentificationError: on too few samples or a cut-off at or above Nyquist
    """
    t = np.asarray(t, dtype=float)
    q = np.asarray(q, dtype=float)
    tau = np.asarray(tau, dtype=float)
    if t.size < 50:
        raise IdentificationError(f'{t.size} samples: too few to identify from (need >= 50)')
    dt = float(np.median(np.diff(t)))
    if not dt > 0.0:
        raise IdentificationError('sample times do not increase')
    rate = 1.0 / dt
    if not 0.0 < cutoff < 0.5 * rate:
        raise IdentificationError(f'cutoff {cutoff:g} Hz: must be in (0, {0.5 * rate:g}) Hz '
                                  f'(half the {rate:g} Hz sample rate)')
    grid = t[0] + dt * np.arange(int(np.floor((t[-1] - t[0]) / dt + 1e-9)) + 1)
    if not np.allclose(grid[:t.size], t[:grid.size], rtol=0.0, atol=1e-3 * dt) \
            or grid.size != t.size:
        q = np.column_stack([np.interp(grid, t, q[:, j]) for j in range(q.shape[1])])
        tau = np.column_stack([np.interp(grid, t, tau[:, j]) for j in range(tau.shape[1])])
    b, a = signal.butter(order, cutoff / (0.5 * rate))
    qf = signal.filtfilt(b, a, q, axis=0)
    tf = signal.filtfilt(b, a, tau, axis=0)
    v = np.gradient(qf, dt, axis=0)
    acc = np.gradient(v, dt, axis=0)
    edge = int(np.ceil(rate / cutoff))
    keep = slice(edge, grid.size - edge)
    if grid.size - 2 * edge < 50:
        raise IdentificationError(f'{grid.size} samples: too few once the filter edges '
                                  f'({edge} samples each) are dropped')
    return Smoothed(grid[keep], qf[keep], v[keep], acc[keep], tf[keep], cutoff, rate)


class Regressor:
    """The columns of tau = W(q, q', q'') theta for one arm, in ``arm.joint_names`` order."""

    def __init__(self, arm: ArmModel, coulomb_velocity: Sequence[float],
                 net_weight: bool = False, offset: bool = True):
        """
        Lay out the parameters.

        :param arm: the model (its reduced Pinocchio model gives the links)
        :param coulomb_velocity: rad/s per joint, v_s of tanh(v / v_s)
        :param net_weight: add the per-link net-weight columns
        :param offset: fit the per-joint offsets; without, their columns are zeros and the
            pull toward the prior holds them at its values
        """
        self.arm = arm
        self.offset = offset
        self.n = n = arm.nv
        self.vs = np.broadcast_to(np.asarray(coulomb_velocity, dtype=float), (n,)).copy()
        self.net_weight = net_weight
        self.names: List[str] = []
        for name in arm.joint_names:
            self.names += [f'{name}.{p}' for p in INERTIAL_NAMES]
        for term in JOINT_TERMS:
            self.names += [f'{name}.{term}' for name in arm.joint_names]
        if net_weight:
            for name in arm.joint_names:
                self.names += [f'{name}.{p}' for p in NET_WEIGHT_NAMES]
        self.p = len(self.names)
        # columns of the Pinocchio regressor (10 per joint, Pinocchio order) in our link order
        self._link_cols = np.concatenate([10 * arm.pin_index[k] + np.arange(10) for k in range(n)])
        self._nw_cols = np.concatenate([10 * arm.pin_index[k] + np.arange(4) for k in range(n)])

    def matrix(self, q: np.ndarray, v: np.ndarray, a: np.ndarray) -> np.ndarray:
        """
        Return W stacked sample by sample: row ``s * n + j`` is joint j of sample s.

        :param q: rad, (N, n)
        :param v: rad/s, (N, n)
        :param a: rad/s^2, (N, n)
        """
        arm, n = self.arm, self.n
        model, data = arm.model, arm.model.createData()
        rows = np.asarray(arm.pin_index)  # Pinocchio row of each joint
        N = q.shape[0]
        W = np.zeros((N * n, self.p))
        zero = np.zeros(n)
        eye = np.eye(n)
        for s in range(N):
            qp, vp, ap = arm.to_pin(q[s]), arm.to_pin(v[s]), arm.to_pin(a[s])
            y = pin.computeJointTorqueRegressor(model, data, qp, vp, ap)
            block = W[s * n:(s + 1) * n]
            block[:, :10 * n] = np.asarray(y)[rows][:, self._link_cols]
            c = 10 * n
            block[:, c:c + n] = eye * a[s]
            block[:, c + n:c + 2 * n] = eye * v[s]
            block[:, c + 2 * n:c + 3 * n] = eye * np.tanh(v[s] / self.vs)
            if self.offset:
                block[:, c + 3 * n:c + 4 * n] = eye
            if self.net_weight:
                yg = pin.computeJointTorqueRegressor(model, data, qp, zero, zero)
                block[:, c + 4 * n:] = np.asarray(yg)[rows][:, self._nw_cols]
        return W

    def theta(self, arm: ArmModel) -> np.ndarray:
        """Return the parameter vector of ``arm`` (its link inertias, friction, net weight)."""
        th = np.zeros(self.p)
        n = self.n
        for k, name in enumerate(arm.joint_names):
            inert = arm.model.inertias[arm.model.getJointId(name)]
            th[10 * k:10 * k + 10] = inert.toDynamicParameters()
        c = 10 * n
        th[c:c + n] = arm.rotor_inertia
        th[c + n:c + 2 * n] = arm.F
        th[c + 2 * n:c + 3 * n] = arm.coulomb
        th[c + 3 * n:c + 4 * n] = arm.offset
        if self.net_weight and arm.net_weight is not None:
            th[c + 4 * n:] = arm.net_weight.ravel()
        return th

    def to_arm(self, theta: np.ndarray, prior: ArmModel) -> ArmModel:
        """
        Return a new ArmModel over a copy of ``prior``'s Pinocchio model with ``theta`` in it.

        :param theta: a physically consistent parameter vector
        :param prior: the model it was identified for
        """
        n = self.n
        model = pin.Model(prior.model)
        for k, name in enumerate(prior.joint_names):
            model.inertias[model.getJointId(name)] = \
                pin.Inertia.FromDynamicParameters(np.asarray(theta[10 * k:10 * k + 10]))
        arm = ArmModel(model, prior.joint_names, prior.source)
        arm.effort_limit = prior.effort_limit.copy()
        c = 10 * n

        def nonneg(x):
            # the bounded fit stays a hair inside its bound (least_squares' interior): 0
            return np.where(x > 1e-8, x, 0.0)
        arm.set_rotor_inertia(nonneg(theta[c:c + n]))
        arm.set_friction(nonneg(theta[c + n:c + 2 * n]), nonneg(theta[c + 2 * n:c + 3 * n]),
                         self.vs, theta[c + 3 * n:c + 4 * n])
        if self.net_weight:
            arm.set_net_weight(theta[c + 4 * n:].reshape(n, 4))
        return arm


@dataclass
class BaseParameters:
    """The identifiable combinations theta_b = theta[independent] + K theta[dependent]."""

    independent: np.ndarray     # column indices, pivot order
    dependent: np.ndarray       # column indices
    K: np.ndarray               # (len(independent), len(dependent))
    names: List[str] = field(default_factory=list)   # each combination, written out

    def values(self, theta: np.ndarray) -> np.ndarray:
        """Return the base parameters of a full parameter vector."""
        return theta[self.independent] + self.K @ theta[self.dependent]


def base_parameters(reg: Regressor, samples: int = 40, seed: int = 0,
                    tol: float = 1e-8) -> BaseParameters:
    """
    Return the structural base parameters of a regressor, by QR with column pivoting.

    The regressor is evaluated at random states (positions over the joint range, velocities
    and accelerations standard normal), its columns scaled to unit norm; the rank is the number
    of |R_ii| above ``tol`` |R_00|.

    :param reg: the regressor
    :param samples: random states
    :param seed: their seed
    :param tol: the relative rank threshold
    """
    arm = reg.arm
    rng = np.random.default_rng(seed)
    q = arm.configurations(samples, seed=seed)
    v = rng.standard_normal(q.shape)
    a = rng.standard_normal(q.shape)
    W = reg.matrix(q, v, a)
    norms = np.linalg.norm(W, axis=0)
    live = norms > 1e-12 * max(float(norms.max()), 1e-300)
    scale = np.where(live, norms, 1.0)
    _, R, piv = linalg.qr(W / scale, mode='economic', pivoting=True)
    diag = np.abs(np.diag(R))
    rank = int(np.sum(diag > tol * diag[0]))
    ind, dep = piv[:rank], piv[rank:]
    K = linalg.solve_triangular(R[:rank, :rank], R[:rank, rank:])
    K = K / scale[ind][:, None] * scale[dep][None, :]
    K[np.abs(K) < 1e-10] = 0.0
    names = []
    for i, col in enumerate(ind):
        terms = [reg.names[col]]
        for j, dcol in enumerate(dep):
            if K[i, j] != 0.0:
                terms.append(f'{K[i, j]:+.6g} {reg.names[dcol]}')
        names.append(' '.join(terms))
    return BaseParameters(ind, dep, K, names)


def condition_number(W: np.ndarray, base: BaseParameters,
                     without: Sequence[int] = ()) -> float:
    """
    Return the condition number of the base columns of W, each scaled to unit norm.

    :param without: columns left out (e.g. the offsets, to see what they cost)
    """
    left_out = set(without)
    Wb = W[:, [c for c in base.independent if c not in left_out]]
    norms = np.linalg.norm(Wb, axis=0)
    if not np.all(norms > 0.0):
        return float('inf')
    s = np.linalg.svd(Wb / norms, compute_uv=False)
    return float(s[0] / s[-1]) if s[-1] > 0.0 else float('inf')


#: of tr(J): the shift that makes a singular pseudo-inertia factorisable (:func:`_log_cholesky`)
LOG_CHOLESKY_SHIFT = 1e-12


def _log_cholesky(theta10: np.ndarray) -> np.ndarray:
    """
    Return log-Cholesky parameters x with FromLogCholeskyParameters(x) == theta10.

    Closed form (Rucker and Wensing 2022): the 4 x 4 pseudo-inertia J = U U^T with U upper
    triangular, U = e^alpha [[e^d1, s12, s13, t1], [0, e^d2, s23, t2], [0, 0, e^d3, t3],
    [0, 0, 0, 1]], and x = (alpha, d1, d2, d3, s12, s23, s13, t1, t2, t3), Pinocchio's order.
    U is the Cholesky factor of J with its rows and columns reversed. A J that is singular (a
    URDF's point mass, a link floored by :func:`physical_link`) is factorised as J + 1e-12
    tr(J) I: x is then 1e-12 relative off, a start for the fit, not its result. A J that is
    not positive semi-definite takes the nearest x by least squares.
    """
    theta10 = np.asarray(theta10, dtype=float)
    J = pin.PseudoInertia.FromDynamicParameters(theta10).toMatrix()
    for shift in (0.0, LOG_CHOLESKY_SHIFT * max(float(np.trace(J)), 1e-300)):
        try:
            U = np.linalg.cholesky((J + shift * np.eye(4))[::-1, ::-1])[::-1, ::-1]
        except np.linalg.LinAlgError:
            continue
        d = np.diag(U)
        if np.all(d > 0.0):
            U = U / d[3]
            return np.array([np.log(d[3]), *np.log(np.diag(U)[:3]), U[0, 1], U[1, 2],
                             U[0, 2], U[0, 3], U[1, 3], U[2, 3]])

    def res(x):
        return pin.LogCholeskyParameters(x).toDynamicParameters() - theta10

    def jac(x):
        return pin.LogCholeskyParameters(x).calculateJacobian()

    sol = optimize.least_squares(res, np.zeros(10), jac=jac, xtol=1e-15, ftol=1e-15,
                                 gtol=1e-15, max_nfev=2000)
    return sol.x


def physical_link(theta10: np.ndarray) -> np.ndarray:
    """
    Return the 10 parameters of a physical body near ``theta10``.

    A body that is not strictly physical (e.g. a point mass, or an inertia the URDF gave on
    one axis only) has no log-Cholesky parameters; its inertia about the centre of mass gets
    the smallest principal moments needed: each at least 1e-6 of the largest, 1e-9 kg m^2.

    :param theta10: m, m c, inertia about the joint origin
    """
    inert = pin.Inertia.FromDynamicParameters(np.asarray(theta10, dtype=float))
    mass = max(float(inert.mass), 1e-6)
    inertia = np.asarray(inert.inertia)
    w, V = np.linalg.eigh(0.5 * (inertia + inertia.T))
    floor = max(1e-6 * float(np.max(np.abs(w))), 1e-9)
    w = np.maximum(w, floor)
    # the triangle inequality: the largest moment at most the sum of the others
    w[2] = min(w[2], w[0] + w[1])
    return pin.Inertia(mass, np.asarray(inert.lever), V @ np.diag(w) @ V.T).toDynamicParameters()


def is_physical(theta10: np.ndarray) -> bool:
    """
    Return whether the 10 parameters are a strictly physical body.

    The pseudo-inertia [[tr(I)/2 1 - I, m c], [(m c)^T, m]] (I about the joint origin) is
    positive definite exactly when the mass is positive, the inertia positive definite and its
    principal moments obey the triangle inequality (Wensing, Kim and Slotine, 2017).
    """
    m, hx, hy, hz, ixx, ixy, iyy, ixz, iyz, izz = np.asarray(theta10, dtype=float)
    inertia = np.array([[ixx, ixy, ixz], [ixy, iyy, iyz], [ixz, iyz, izz]])
    pseudo = np.empty((4, 4))
    pseudo[:3, :3] = 0.5 * np.trace(inertia) * np.eye(3) - inertia
    pseudo[:3, 3] = pseudo[3, :3] = (hx, hy, hz)
    pseudo[3, 3] = m
    return bool(np.all(np.isfinite(pseudo)) and np.linalg.eigvalsh(pseudo)[0] > 0.0)


@dataclass
class Fit:
    """The result of :func:`fit`."""

    theta: np.ndarray
    cost: float
    success: bool
    message: str


def reference_scale(reg: Regressor, prior: np.ndarray, samples: int = 40,
                    seed: int = 0) -> np.ndarray:
    """
    Return each parameter's normalised torque per unit on a reference motion (data-free).

    The reference motion is the random states of :func:`base_parameters` (positions over the
    joint range, velocities and accelerations standard normal, rad/s and rad/s^2); each
    joint's torque is normalised by the std of the prior's torque there.

    :param reg: the regressor
    :param prior: the prior's parameters
    :param samples: random states
    :param seed: their seed
    """
    arm = reg.arm
    rng = np.random.default_rng(seed)
    q = arm.configurations(samples, seed=seed)
    W = reg.matrix(q, rng.standard_normal(q.shape), rng.standard_normal(q.shape))
    tau = (W @ prior).reshape(samples, reg.n)
    sigma = np.maximum(np.std(tau, axis=0), 1e-9)
    Wn = W * np.tile(1.0 / sigma, samples)[:, None]
    return np.sqrt(np.mean(Wn ** 2, axis=0))


def fit(W: np.ndarray, tau: np.ndarray, reg: Regressor, prior: np.ndarray,
        regularisation: float = REGULARISATION_CANDIDATES[0],
        reference: Optional[np.ndarray] = None, max_nfev: int = 300) -> Fit:
    """
    Fit a physically consistent theta to tau = W theta, pulled toward ``prior``.

    :func:`fit_path` down to ``regularisation``: its fit at that weight (same parameters).
    """
    path = [w for w in sorted(REGULARISATION_CANDIDATES, reverse=True) if w > regularisation]
    return fit_path(W, tau, reg, prior, path + [regularisation], reference,
                    max_nfev, settle=True)[regularisation]


@on_one_blas_thread
def fit_path(W: np.ndarray, tau: np.ndarray, reg: Regressor, prior: np.ndarray,
             weights: Sequence[float], reference: Optional[np.ndarray] = None,
             max_nfev: int = 300, settle: bool = False) -> Dict[float, Fit]:
    """
    Fit a physically consistent theta to tau = W theta at each weight of the pull to ``prior``.

    The cost is mean_j,s ((W theta - tau) / sigma_j)^2 + regularisation sum_k (r_k (theta_k -
    prior_k))^2 with sigma_j the std of joint j's effort and r_k the RMS of column k over the
    weighted rows (a parameter's change measured by the normalised torque it produces; a column
    that is zero everywhere gets 1e-3 of the largest r). With ``reference``
    (:func:`reference_scale`) r_k is at least the reference's: a parameter that these data
    hardly excite is still held near the prior as firmly as a typical motion would hold it.
    Solved by continuation: from the prior at the first weight, each next weight's solve
    starting from the one before (weights from large to small).

    :param W: (N n, p), rows sample by sample
    :param tau: (N, n) effort
    :param reg: the regressor (its layout)
    :param prior: (p,) the prior's parameters (the URDF's)
    :param weights: the weights of the pull toward the prior, each > 0, in the order solved
    :param reference: per parameter, the data-free floor of r_k
    :param max_nfev: the solver's evaluation budget (per weight)
    :param settle: a solve that used its budget is continued once (:data:`STALL_TOLERANCE`)
    :returns: weight -> :class:`Fit`
    """
    n = reg.n
    sigma = np.maximum(np.std(tau, axis=0), 1e-6 * max(float(np.max(np.abs(tau))), 1e-9))
    w = np.tile(1.0 / sigma, tau.shape[0])
    A = W * w[:, None] / np.sqrt(W.shape[0])
    b = tau.ravel() * w / np.sqrt(W.shape[0])
    # the data term compressed to p rows: |A theta - b|^2 = |R theta - Q^T b|^2 + const
    Q, R = np.linalg.qr(A)
    qb = Q.T @ b
    rk = np.sqrt(np.sum(A ** 2, axis=0))
    if reference is not None:
        rk = np.maximum(rk, reference)
    rk = np.maximum(rk, 1e-3 * float(rk.max()))
    nl = 10 * n
    links0 = np.concatenate([_log_cholesky(physical_link(prior[10 * k:10 * k + 10]))
                             for k in range(n)])
    rest0 = prior[nl:].copy()
    lower = np.full(prior.size - nl, -np.inf)
    lower[:3 * n] = 0.0    # armature, viscous, coulomb >= 0
    rest0[:3 * n] = np.maximum(rest0[:3 * n], 0.0)
    x0 = np.concatenate([links0, rest0])
    lb = np.concatenate([np.full(nl, -np.inf), lower])

    def theta_of(x):
        th = np.empty(prior.size)
        for k in range(n):
            th[10 * k:10 * k + 10] = \
                pin.LogCholeskyParameters(x[10 * k:10 * k + 10]).toDynamicParameters()
        th[nl:] = x[nl:]
        return th

    def dtheta(x):
        J = np.eye(prior.size)
        for k in range(n):
            J[10 * k:10 * k + 10, 10 * k:10 * k + 10] = \
                pin.LogCholeskyParameters(x[10 * k:10 * k + 10]).calculateJacobian()
        return J

    lam = rk   # the residual and the Jacobian read it when called: set per weight below

    def residual(x):
        # a trial step may overflow exp() in the log-Cholesky map: least_squares rejects it
        with np.errstate(over='ignore', invalid='ignore'):
            th = theta_of(x)
            return np.concatenate([R @ th - qb, lam * (th - prior)])

    def jacobian(x):
        with np.errstate(over='ignore', invalid='ignore'):
            J = dtheta(x)
            return np.vstack([R @ J, lam[:, None] * J])

    # continuation: each weight's solve starts from the one before. From the prior straight
    # to a small weight the solver can stop far from the optimum (rotor_x0.5 of the identified
    # study at 1e-4: residual 6.4 N m against 0.77 at 1e-2, the URDF's 11)
    x = np.maximum(x0, lb)
    theta_prev = None   # the last weight's optimum when it came from the linear solve
    out: Dict[float, Fit] = {}
    for weight in weights:
        lam = np.sqrt(weight) * rk
        # the cost is quadratic in theta: its unconstrained optimum is one linear solve, and
        # when it is physical (every link, rotor inertia and friction >= 0) it is the
        # constrained optimum too, exactly. The log-Cholesky solve is for the other case: it
        # stops on its tolerances in the flat directions a small weight leaves (its optima at
        # 1e-4 can be up to 6x apart in closed-loop tracking between two solve paths)
        theta = np.linalg.lstsq(np.vstack([R, np.diag(lam)]),
                                np.concatenate([qb, lam * prior]), rcond=None)[0]
        if np.all(theta[nl:nl + 3 * n] >= 0.0) and \
                all(is_physical(theta[10 * k:10 * k + 10]) for k in range(n)):
            cost = 0.5 * float(np.sum((R @ theta - qb) ** 2)
                               + np.sum((lam * (theta - prior)) ** 2))
            out[weight] = Fit(theta, cost, True, 'the unconstrained optimum is physical')
            theta_prev = theta
            continue
        if theta_prev is not None:
            # continue from the last linear optimum (physical, so it has log-Cholesky values)
            x = np.concatenate([np.concatenate([_log_cholesky(theta_prev[10 * k:10 * k + 10])
                                                for k in range(n)]),
                                np.maximum(theta_prev[nl:], lb[nl:])])
            theta_prev = None
        starts = [x]
        # the linear optimum made physical link by link: the continuation's start can sit
        # in a flat valley the solver stops in (Panda, every link x1.3: held-out residual
        # 11.6 N m on the shoulder from there, the true parameters' 0.57)
        starts.append(np.concatenate(
            [np.concatenate([_log_cholesky(physical_link(theta[10 * k:10 * k + 10]))
                             for k in range(n)]), np.maximum(theta[nl:], lb[nl:])]))
        # the links at the prior's, the joint terms at the linear optimum's: where the linear
        # optimum's links are far from physical (PUMA rotor_x0.5 of the hold-compensated
        # study: 2.5 N m held-out on the shoulder from the other two, the truth's 0.76)
        starts.append(np.concatenate([links0, np.maximum(theta[nl:], lb[nl:])]))

        def solve(start):
            with np.errstate(all='ignore'):
                # the trust-region's own trial steps may overflow or divide by zero; it
                # rejects them (their warnings would only clutter stderr)
                return optimize.least_squares(residual, start, jac=jacobian,
                                              bounds=(lb, np.full(x0.size, np.inf)),
                                              method='trf', x_scale='jac',
                                              xtol=FIT_TOLERANCE, ftol=COST_TOLERANCE,
                                              gtol=FIT_TOLERANCE, max_nfev=max_nfev)

        sol = None
        for start in starts:
            trial = solve(start)
            if settle and trial.status == 0:
                # a start still descending when its budget ran out is given a second budget
                # before the starts are compared: one that stopped early in a local valley
                # must not win over one on its way to a lower floor (PUMA rotor_x0.5: a stop
                # at 140x the cost of the floor the third start reaches in 533 evaluations)
                more = solve(trial.x)
                if more.cost <= trial.cost:
                    trial = more
            if sol is None or trial.cost < sol.cost:
                sol = trial
        success, message = bool(sol.success), str(sol.message)
        if settle and not sol.success and sol.status == 0:
            more = solve(sol.x)
            change = (sol.cost - more.cost) / max(sol.cost, 1e-300)
            if more.cost <= sol.cost:
                sol = more
            if more.success or change < STALL_TOLERANCE:
                success = True
                message = (f'converged: the cost changed by {change:.1e} relative over '
                           f'{more.nfev} more evaluations')
        x = sol.x
        theta = theta_of(x)
        for k in range(n):
            # a direction the data leave free can run to a principal moment of 1e-16: held
            # at physical_link's floor, so that the model passes the physical check
            if not is_physical(theta[10 * k:10 * k + 10]):
                theta[10 * k:10 * k + 10] = physical_link(theta[10 * k:10 * k + 10])
        out[weight] = Fit(theta, float(sol.cost), success, message)
    return out


def residual_rms(W: np.ndarray, tau: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """Return the per-joint RMS of tau - W theta (N m)."""
    e = tau - (W @ theta).reshape(tau.shape)
    return np.sqrt(np.mean(e ** 2, axis=0))


#: rad/s^2: a joint whose held-out (smoothed) acceleration RMS is below this is not judged
#: (R² and the inertial share are None): it barely moves. Above the noise floor: the paper's
#: potentiometer noise (0.0818 deg) smoothed at 5 Hz alone gives a joint held still 0.17
MIN_ACCELERATION_RMS = 0.5
#: the inertial share under which identify_model warns
INERTIAL_SHARE_WARNING = 0.5


def _share(e: np.ndarray, d: np.ndarray) -> Optional[float]:
    """Return 1 - sum(e^2) / sum((d - mean d)^2), None when d barely varies."""
    spread = float(np.sum((d - np.mean(d)) ** 2))
    if not spread > 1e-12 * max(d.size, 1):
        return None
    return 1.0 - float(np.sum(e ** 2)) / spread


@dataclass
class Fitness:
    """Per joint on the held-out part: how much of the effort the model explains."""

    r_squared: List[Optional[float]]        # 1 - sum (tau - tau_hat)^2 / sum (tau - mean)^2
    inertial_share: List[Optional[float]]   # the same of tau - g - f by H a + C v
    acceleration_rms: np.ndarray            # rad/s^2 per joint, the held-out RMS


def fitness(reg: Regressor, theta: np.ndarray, q: np.ndarray, v: np.ndarray, a: np.ndarray,
            tau: np.ndarray, friction_fits: Sequence = ()) -> Fitness:
    """
    Return R² and the inertial terms' share of the effort, per joint, on these samples.

    tau_hat = g(q) + f(q') + tau_inertial with g the gravity (and net weight), f the friction
    with the offset (the chosen friction models' where ``friction_fits`` has them) and
    tau_inertial = H(q) q'' + C(q, q') q' (rotor inertia included), all from ``theta``.
    A joint whose acceleration RMS is below :data:`MIN_ACCELERATION_RMS` is not judged (None).

    :param reg: the regressor ``theta`` is laid out for
    :param theta: the parameters
    :param q: rad, (N, n) smoothed positions
    :param v: rad/s, (N, n)
    :param a: rad/s^2, (N, n)
    :param tau: N m, (N, n) the smoothed effort
    :param friction_fits: per joint, :class:`~manip_observer.ident.friction.JointFriction`
    """
    n, N = reg.n, tau.shape[0]
    full = (reg.matrix(q, v, a) @ theta).reshape(N, n)
    static = (reg.matrix(q, np.zeros_like(v), np.zeros_like(a)) @ theta).reshape(N, n)
    c = 10 * n
    offset = theta[c + 3 * n:c + 4 * n] if reg.offset else np.zeros(n)
    fric = (v * theta[c + n:c + 2 * n] + np.tanh(v / reg.vs) * theta[c + 2 * n:c + 3 * n]
            + offset)
    gravity = static - offset
    inertial = full - static - (fric - offset)
    for k, f in enumerate(friction_fits):
        if f.chosen != 'fit':
            fric[:, k] = friction.evaluate(f.chosen, f.params[f.chosen], v[:, k])
    acc = np.sqrt(np.mean(a ** 2, axis=0))
    r2: List[Optional[float]] = []
    share: List[Optional[float]] = []
    for k in range(n):
        if not acc[k] >= MIN_ACCELERATION_RMS:
            r2.append(None)
            share.append(None)
            continue
        d = tau[:, k] - gravity[:, k] - fric[:, k]
        r2.append(_share(d - inertial[:, k], tau[:, k]))
        share.append(_share(d - inertial[:, k], d))
    return Fitness(r2, share, acc)


@dataclass
class Identification:
    """What :func:`identify` found."""

    arm: ArmModel                   # the identified model
    regressor: Regressor
    base: BaseParameters
    theta: np.ndarray               # identified parameters
    prior: np.ndarray               # the URDF's
    base_values: np.ndarray         # identified base parameters
    base_prior: np.ndarray          # the URDF's base parameters
    condition_number: float
    poor_excitation: bool
    residual_rms: np.ndarray        # N m per joint on the held-out part, identified
    residual_rms_prior: np.ndarray  # N m per joint on the held-out part, the URDF's
    train_samples: int
    holdout_samples: int
    smoothed: Smoothed
    fit: Fit
    regularisation: float = 0.0     # the weight used
    validation: dict = field(default_factory=dict)  # weight -> validation score (chosen: auto)
    condition_number_without_offset: float = 0.0    # the same with the offsets' columns left out
    #: per joint, the friction models' fits and the choice (empty: the fit's own friction)
    friction_fits: list = field(default_factory=list)
    #: per joint on the held-out part, R² and the inertial share (None: not judged)
    fitness: Optional[Fitness] = None


def choose_regularisation(W: np.ndarray, tau: np.ndarray, reg: Regressor, prior: np.ndarray,
                          reference: Optional[np.ndarray]) -> tuple:
    """
    Return the weight of the pull toward the prior chosen by validation, and the scores.

    :param W: the fitted part's regressor (rows sample by sample)
    :param tau: the fitted part's effort, (N, n)
    :param reg: the regressor
    :param prior: the prior's parameters
    :param reference: see :func:`fit`
    """
    n = reg.n
    N = tau.shape[0]
    weights = sorted(REGULARISATION_CANDIDATES, reverse=True)
    scores = dict.fromkeys(weights, 0.0)
    edges = np.linspace(0, N, VALIDATION_FOLDS + 1).round().astype(int)
    for a, b in zip(edges[:-1], edges[1:]):
        # fold: the samples [a, b) scored, the others fitted
        keep = np.r_[0:a, b:N]
        rows = (keep[:, None] * n + np.arange(n)).ravel()
        W_b, tau_b = W[a * n:b * n], tau[a:b]
        base = residual_rms(W_b, tau_b, prior)
        base = np.maximum(base, 1e-9 * max(float(np.max(base)), 1e-12))
        for lam, f in fit_path(W[rows], tau[keep], reg, prior, weights, reference).items():
            scores[lam] += float(np.mean((residual_rms(W_b, tau_b, f.theta) / base) ** 2)) \
                / VALIDATION_FOLDS
    best = min(scores.values())
    chosen = max(lam for lam, score in scores.items() if score <= best)  # a tie: the larger
    return chosen, scores


@on_one_blas_thread
def identify(prior: ArmModel, t: np.ndarray, q: np.ndarray, tau: np.ndarray, *,
             holdout: float = 0.3, cutoff: float = DEFAULT_CUTOFF,
             coulomb_velocity: Optional[Sequence[float]] = None, net_weight: bool = False,
             regularisation: Optional[float] = None, offset: bool = True,
             friction_models: Sequence[str] = ()) -> Identification:
    """
    Identify the model of ``prior``'s arm from positions and efforts (see the module text).

    :param prior: the URDF's model (its values are the prior and the 'before' residual)
    :param t: s, (N,) sample times
    :param q: rad, (N, n) measured positions, ``prior.joint_names`` order
    :param tau: N m, (N, n) effort applied at those times
    :param holdout: the last part of the time kept out of the fit, in [0, 0.9]
    :param cutoff: Hz, the smoothing's cut-off
    :param coulomb_velocity: rad/s, v_s per joint or one for all
    :param net_weight: fit a per-link net weight (an arm in water)
    :param regularisation: the pull toward the prior; None: chosen by validation
    :param offset: fit a constant offset per joint (False: held at the prior's, e.g. when the
        effort is the command the arm applies exactly: over a narrow range of motion an
        offset trades against the gravity moments)
    :param friction_models: per joint, the friction model chosen among these by held-out
        residual after the rigid-body fit (:mod:`manip_observer.ident.friction`); empty: the
        fit's viscous + Coulomb with ``coulomb_velocity``
    :raises IdentificationError: on too little data or a bad setting
    """
    if not 0.0 <= holdout <= 0.9:
        raise IdentificationError(f'holdout {holdout:g}: must be in [0, 0.9]')
    if regularisation is not None and not regularisation > 0.0:
        raise IdentificationError(f'regularisation {regularisation:g}: must be > 0 (it holds '
                                  'what the data do not determine; 1e-6 is a weak pull)')
    vs = DEFAULT_COULOMB_VELOCITY if coulomb_velocity is None else coulomb_velocity
    vs = np.broadcast_to(np.asarray(vs, dtype=float), (prior.nv,))
    if not np.all(vs > 0.0):
        raise IdentificationError('coulomb_velocity: must be > 0 rad/s')
    sm = smooth(t, q, tau, cutoff)
    reg = Regressor(prior, vs, net_weight, offset)
    W = reg.matrix(sm.q, sm.v, sm.a)
    N = sm.t.size
    split = N - int(round(holdout * N))
    if split < 50:
        raise IdentificationError(f'{split} samples left to fit once {holdout:g} is held out')
    n = prior.nv
    W_fit, tau_fit = W[:split * n], sm.tau[:split]
    base = base_parameters(reg)
    cond = condition_number(W_fit, base)
    offsets = range(10 * n + 3 * n, 10 * n + 4 * n)
    cond_no_offset = condition_number(W_fit, base, offsets) if offset else cond
    theta0 = reg.theta(prior)
    reference = reference_scale(reg, theta0)
    scores: dict = {}
    if regularisation is None:
        regularisation, scores = choose_regularisation(W_fit, tau_fit, reg, theta0, reference)
    result = fit(W_fit, tau_fit, reg, theta0, regularisation, reference)
    arm = reg.to_arm(result.theta, prior)
    if split < N:
        W_hold, tau_hold = W[split * n:], sm.tau[split:]
    else:
        W_hold, tau_hold = W_fit, tau_fit
    rms = residual_rms(W_hold, tau_hold, result.theta)
    rms0 = residual_rms(W_hold, tau_hold, theta0)
    fits: list = []
    if friction_models:
        unknown = [m for m in friction_models if m not in friction.FRICTION_MODELS]
        if unknown:
            raise IdentificationError(f'friction models: unknown {", ".join(unknown)} (known: '
                                      f'{", ".join(friction.FRICTION_MODELS)})')
        fits = friction.select(arm, sm.q, sm.v, sm.a, sm.tau, split, friction_models, offset)
        rms = np.array([f.heldout_rms[f.chosen] for f in fits])
    arm.torque_residual_rms = rms
    hold = slice(split, None) if split < N else slice(0, None)
    judged = fitness(reg, result.theta, sm.q[hold], sm.v[hold], sm.a[hold], sm.tau[hold], fits)
    return Identification(arm, reg, base, result.theta, theta0, base.values(result.theta),
                          base.values(theta0), cond, not cond <= POOR_EXCITATION, rms, rms0,
                          split, N - split, sm, result, regularisation, scores,
                          cond_no_offset, fits, judged)


def check_physical(arm: ArmModel) -> str:
    """Return '' when every link of ``arm`` is physically consistent, else what is wrong."""
    for name in arm.joint_names:
        inert = arm.model.inertias[arm.model.getJointId(name)]
        problem = physical_problem(float(inert.mass), np.asarray(inert.inertia))
        if problem:
            return f'link of {name}: {problem}'
    return ''


__all__ = ['identify', 'Identification', 'IdentificationError', 'Regressor', 'smooth',
           'base_parameters', 'condition_number', 'fit', 'residual_rms', 'check_physical',
           'POOR_EXCITATION', 'DEFAULT_CUTOFF', 'DEFAULT_COULOMB_VELOCITY', 'ModelError',
           'choose_regularisation', 'REGULARISATION_CANDIDATES', 'fitness', 'Fitness',
           'MIN_ACCELERATION_RMS', 'INERTIAL_SHARE_WARNING']
