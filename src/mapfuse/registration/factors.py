"""One factor per fine-registration method: correspondences, ``linearize(T) -> (H, b, e)``, ``error(T)``
and the update ``retract(T, dx)`` (small_gicp's factor interface).

``linearize`` finds each source point's nearest target point within the maximum distance, weights the
pairs with the robust kernel and returns the Gauss-Newton system H dx = -b and the weighted cost e;
``error`` evaluates the cost at another T with the *same* correspondences, weights and (GICP)
information matrices, so that ``b`` is exactly half the gradient of ``error`` at the linearisation point.
Everything runs in the frame of the prepared clouds (both centred): the caller maps T in and out.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mapfuse.core import transforms as tf
from mapfuse.core.alignment import umeyama
from mapfuse.registration import compiled as ck
from mapfuse.registration.prepared import PreparedCloud

_EMPTY2 = np.zeros((0, 3))
_EMPTY3 = np.zeros((0, 3, 3))
_NO_DR = np.zeros((3, 3, 3))


def rotation_of(w: np.ndarray) -> np.ndarray:
    """Rodrigues' rotation matrix of a rotation vector: I + A [w]x + B [w]x^2 with A = sin t / t and
    B = (1 - cos t) / t^2 (series below 1e-4 rad); scipy's Rotation took ~20x longer per step."""
    w0, w1, w2 = float(w[0]), float(w[1]), float(w[2])
    t2 = w0 * w0 + w1 * w1 + w2 * w2
    if t2 < 1e-8:
        A, B = 1.0 - t2 / 6.0, 0.5 - t2 / 24.0
    else:
        t = np.sqrt(t2)
        A, B = np.sin(t) / t, (1.0 - np.cos(t)) / t2
    K = np.array([[0.0, -w2, w1], [w2, 0.0, -w0], [-w1, w0, 0.0]])
    return np.eye(3) + A * K + B * (K @ K)


def euler_zyx_of(R: np.ndarray) -> np.ndarray:
    """(ax, ay, az) with R = Rz Ry Rx in closed form (atan2 of R's entries: scipy's Rotation conversion
    took 116 us, twice per FGICP step); near gimbal lock, where the split of ax / az is arbitrary, scipy's."""
    cy = np.hypot(R[2, 1], R[2, 2])
    if cy < 1e-9:
        return tf.matrix_to_euler_zyx(R)
    return np.array([np.arctan2(R[2, 1], R[2, 2]), np.arctan2(-R[2, 0], cy), np.arctan2(R[1, 0], R[0, 0])])


def euler_jacobians(R: np.ndarray) -> np.ndarray:
    """(3, 3, 3): dR / d(ax, ay, az) of R = Rz Ry Rx (FGICP's parameterisation x = [t, Euler zyx])."""
    Rx, Ry, Rz, dRx, dRy, dRz = tf.axis_rotations(*euler_zyx_of(R))
    return np.ascontiguousarray(np.stack([Rz @ Ry @ dRx, Rz @ dRy @ Rx, dRz @ Ry @ Rx]))


def euler_retract(T: np.ndarray, dx: np.ndarray) -> np.ndarray:
    """T moved by the step dx = [dt, d(ax, ay, az)] of FGICP's parameterisation."""
    x = np.concatenate([T[:3, 3], euler_zyx_of(T[:3, :3])]) + dx
    return tf.make_transform(tf.euler_zyx_to_matrix(*x[3:]), x[:3])


@dataclass(frozen=True)
class FactorSettings:
    """What every factor needs beyond the clouds (distances in the target's units)."""

    max_distance: float
    with_scale: bool = False
    kernel: str = "none"
    kernel_scale: float = 1.0
    gicp_min_eigen_ratio: float = 1e-3
    fgicp_epsilon: float = 1e-3
    gicp_covariance: str = "plane"
    num_threads: int = 2  # 0: every core


class Factor:
    """Base: left-perturbation Gauss-Newton on ``dx = [rotation, translation(, log-scale)]``."""

    name = ""
    method_id = -1

    def __init__(self, source: PreparedCloud, target: PreparedCloud, settings: FactorSettings):
        self.source, self.target, self.settings = source, target, settings
        self.dof = 7 if settings.with_scale else 6
        self.num_threads = settings.num_threads
        self.idx = np.zeros(len(source), np.int64)
        self.d2 = np.full(len(source), np.inf)
        self.valid = np.zeros(len(source), bool)
        self.weights = np.ones(len(source))
        self.infos = np.zeros((len(source), 3, 3)) if self.method_id in (ck.GICP, ck.FGICP) else _EMPTY3

    # ---- the method's data, overridden where a method needs normals or covariances
    def _arrays(self):
        return _EMPTY2, _EMPTY2, _EMPTY3, _EMPTY3

    def _dR(self, T):
        return _NO_DR

    def correspond(self, T: np.ndarray) -> int:
        """Nearest target point of every moved source point; returns how many lie within the distance."""
        q = tf.apply(T, self.source.points)
        self.idx, self.d2 = self.target.tree.nearest(q)
        self.valid = self.d2 <= self.settings.max_distance ** 2
        return int(self.valid.sum())

    def _run(self, T, method, reuse: bool, want_h: bool):
        s = self.settings
        sn, tn, sc, tc = self._arrays()
        return ck.linearize(self.num_threads, method, np.ascontiguousarray(T, dtype=np.float64), self.source.points, self.idx,
                                   self.valid, self.target.points, sn, tn, sc, tc, self._dR(T),
                                   ck.KERNEL_IDS[s.kernel], float(s.kernel_scale), self.weights, reuse,
                                   self.infos, reuse, self.dof, want_h)

    def _search_run(self, T, method):
        """Correspondences at T and the system in one compiled pass (beyond the distance: d2 = inf)."""
        s = self.settings
        sn, tn, sc, tc = self._arrays()
        n = len(self.source)
        hints = np.where(self.valid, self.idx, -1) if len(self.idx) == n else np.full(n, -1, np.int64)
        # fresh arrays: a caller may hold the previous search's
        self.idx, self.d2, self.valid = np.empty(n, np.int64), np.empty(n), np.empty(n, bool)
        return ck.search_linearize(self.num_threads, float(s.max_distance) ** 2, self.target.tree, hints, self.d2,
                                   method,
                                   np.ascontiguousarray(T, dtype=np.float64), self.source.points, self.idx,
                                   self.valid, self.target.points, sn, tn, sc, tc, self._dR(T),
                                   ck.KERNEL_IDS[s.kernel], float(s.kernel_scale), self.weights, False, self.infos,
                                   False, self.dof, True)

    def linearize(self, T: np.ndarray, search: bool = True) -> tuple[np.ndarray, np.ndarray, float]:
        """(H, b, e) at T; ``search=False`` keeps the current correspondences."""
        if search:
            H, b, e, self.rows = self._search_run(T, self.method_id)
        else:
            H, b, e, self.rows = self._run(T, self.method_id, False, True)
        return H, b, float(e)

    def error(self, T: np.ndarray) -> float:
        """Cost at T with the last linearisation's correspondences, weights and information matrices."""
        return float(self._run(T, self.method_id, True, False)[2])

    def retract(self, T: np.ndarray, dx: np.ndarray) -> np.ndarray:
        s = np.exp(dx[6]) if len(dx) > 6 else 1.0
        return tf.make_transform(rotation_of(dx[:3]), dx[3:6], scale=s) @ T

    def step(self, T: np.ndarray) -> np.ndarray:
        """One Gauss-Newton step from T (correspondences searched at T)."""
        H, b, _ = self.linearize(T)
        return self.retract(T, -solve(H, b))

    def information(self, T: np.ndarray, search: bool = True) -> tuple[np.ndarray, float, int]:
        """(H, cost, residual rows) of the left perturbation at T, for the covariance (``search=False``:
        with the correspondences of the last search, e.g. ``correspond(T)``'s)."""
        H, _, e = self.linearize(T, search)
        return H, e, int(self.rows)


class PointToPointFactor(Factor):
    """|T p - y|^2. Its step is the closed-form weighted Umeyama fit, not a Gauss-Newton step."""

    name, method_id = "p2p", ck.P2P

    def step(self, T: np.ndarray) -> np.ndarray:
        self.linearize(T)  # correspondences and robust weights at T
        ok = self.valid & (self.weights > 0)
        return umeyama(self.source.points[ok], self.target.points[self.idx[ok]], self.settings.with_scale,
                       weights=self.weights[ok])


class PointToPlaneFactor(Factor):
    """(n_t . (T p - y))^2 with the target normal."""

    name, method_id = "p2plane", ck.P2PLANE

    def _arrays(self):
        return _EMPTY2, self.target.normals, _EMPTY3, _EMPTY3


class PlaneToPlaneFactor(Factor):
    """Symmetric ICP: the residual along the normalised sum of both normals (the source one rotated)."""

    name, method_id = "plane2plane", ck.PLANE2PLANE

    def _arrays(self):
        return self.source.normals, self.target.normals, _EMPTY3, _EMPTY3


class GICPFactor(Factor):
    """(T p - y)^T (C_t + s^2 R C_s R^T)^-1 (T p - y) with regularised PCA covariances: "plane" (Segal's
    GICP, small_gicp's and fast_gicp's default: I - (1 - e) n n^T, e = ``gicp_min_eigen_ratio``) or
    "normalised" (C / l_max, the smallest eigenvalue floored at e; fine.gicp_covariance_for chooses)."""

    name, method_id = "gicp", ck.GICP

    def _arrays(self):
        eps = self.settings.gicp_min_eigen_ratio
        if self.settings.gicp_covariance == "plane":
            return _EMPTY2, _EMPTY2, self.source.fgicp_covariances(eps), self.target.fgicp_covariances(eps)
        return _EMPTY2, _EMPTY2, self.source.gicp_covariances(eps), self.target.gicp_covariances(eps)


class FGICPFactor(Factor):
    """GICP cost with plane covariances I - (1 - e) n n^T, parameterised as x = [t, Euler zyx]
    (R = Rz Ry Rx): each step jumps to the minimum of the cost's quadratic model in x (rigid only)."""

    name, method_id = "fgicp", ck.FGICP

    def _arrays(self):
        eps = self.settings.fgicp_epsilon
        return _EMPTY2, _EMPTY2, self.source.fgicp_covariances(eps), self.target.fgicp_covariances(eps)

    def _dR(self, T):
        return euler_jacobians(T[:3, :3])

    def retract(self, T: np.ndarray, dx: np.ndarray) -> np.ndarray:
        return euler_retract(T, dx)

    def information(self, T: np.ndarray, search: bool = True) -> tuple[np.ndarray, float, int]:
        # the covariance is reported for the left perturbation, as for every other method
        if search:
            H, _, e, rows = self._search_run(T, ck.GICP)
        else:
            H, _, e, rows = self._run(T, ck.GICP, False, True)
        return H, float(e), int(rows)


FACTORS: dict[str, type[Factor]] = {f.name: f for f in (PointToPointFactor, PointToPlaneFactor, PlaneToPlaneFactor,
                                                          GICPFactor, FGICPFactor)}


def make_factor(method: str, source: PreparedCloud, target: PreparedCloud, settings: FactorSettings) -> Factor:
    return FACTORS[method](source, target, settings)


def solve(H: np.ndarray, b: np.ndarray) -> np.ndarray:
    try:
        return np.linalg.solve(H, b)
    except np.linalg.LinAlgError:
        return np.linalg.lstsq(H, b, rcond=None)[0]
