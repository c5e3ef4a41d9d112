"""Pose graphs: g2o / TORO read and write, and optimisation with gtsam (Levenberg-Marquardt, iSAM2).

A 2D graph holds (x, y, yaw) poses and 3x3 information in g2o order (x, y, yaw); a 3D graph holds
4x4 poses and 6x6 information in g2o order (x, y, z, rx, ry, rz); gtsam's Pose3 tangent is
(rotation, translation), so 3D information is permuted when factors are built.
Loop edges can carry a robust kernel (Cauchy / Huber) so that a wrong loop cannot drag the graph.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mapfuse.core import transforms as tf
from mapfuse.core.errors import FileFormatError, InputError
from mapfuse.io.atomic import atomic_path

log = logging.getLogger(__name__)

ROBUST_KERNELS = ("none", "cauchy", "huber")


@dataclass
class Edge:
    i: int
    j: int
    measurement: np.ndarray  # 2D: (3,) pose j in frame i; 3D: 4x4 T_i_j
    information: np.ndarray  # 3x3 or 6x6, g2o order
    kind: str = "odometry"  # odometry | loop
    robust: str = "none"  # none | cauchy | huber
    robust_scale: float = 1.0


@dataclass
class PoseGraph:
    dim: int  # 2 or 3
    poses: dict[int, np.ndarray] = field(default_factory=dict)  # id -> (3,) or 4x4
    edges: list[Edge] = field(default_factory=list)

    def check(self) -> None:
        if not self.poses:
            raise InputError("the pose graph has no vertices")
        for k, e in enumerate(self.edges):
            for v in (e.i, e.j):
                if v not in self.poses:
                    raise InputError(f"edge {k} ({e.i} -> {e.j}) references vertex {v}, which is not defined")
            if e.robust not in ROBUST_KERNELS:
                raise InputError(f"edge {k}: unknown robust kernel {e.robust!r}; known: {', '.join(ROBUST_KERNELS)}")


# ---------------------------------------------------------------- reading
_TAGS_2D = {"VERTEX_SE2", "VERTEX2", "EDGE_SE2", "EDGE2"}
_TAGS_3D = {"VERTEX_SE3:QUAT", "VERTEX3", "EDGE_SE3:QUAT", "EDGE3"}


_TRIU = {n: np.triu_indices(n) for n in (3, 6)}
_TRIL = {n: np.tril_indices(n, -1) for n in (3, 6)}


def _upper(vals, n: int) -> np.ndarray:
    m = np.zeros((n, n))
    m[_TRIU[n]] = vals
    m[_TRIL[n]] = m.T[_TRIL[n]]
    return m


def rpy_matrix(roll, pitch, yaw) -> np.ndarray:
    """Rz(yaw) Ry(pitch) Rx(roll), TORO's and gtsam's Ypr convention."""
    cr, sr, cp, sp, cy, sy = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch), np.cos(yaw), np.sin(yaw)
    return np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                     [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                     [-sp, cp * sr, cp * cr]])


def _quat_pose(v) -> np.ndarray:
    return tf.make_transform(tf.quat_to_matrix(np.asarray(v[3:7]), "xyzw"), np.asarray(v[:3]))


def read_posegraph(path: str | Path) -> PoseGraph:
    """Read g2o (VERTEX_SE2/EDGE_SE2, VERTEX_SE3:QUAT/EDGE_SE3:QUAT) or TORO (VERTEX2/EDGE2, VERTEX3/EDGE3).

    TORO's EDGE2 lists its information as xx xy yy tt xt yt; g2o's EDGE_SE2 as the upper triangle.
    A file without vertices (sphere2500) gets its initial poses by chaining the consecutive edges.
    """
    from mapfuse.io.paths import require_file

    path = require_file(path, "pose-graph file")
    poses: dict[int, np.ndarray] = {}
    edges: list[Edge] = []
    dim = None
    edge_lines = []
    for lineno, line in enumerate(path.read_text(errors="replace").splitlines(), 1):
        tok = line.split()
        if not tok or tok[0].startswith("#"):
            continue
        tag = tok[0]
        if tag not in _TAGS_2D | _TAGS_3D:
            continue  # FIX, PARAMS_*, landmarks: not poses
        d = 2 if tag in _TAGS_2D else 3
        if dim is None:
            dim = d
        elif d != dim:
            raise FileFormatError(f"{path}:{lineno}: {tag} in a {dim}D graph")
        try:
            ids = [int(t) for t in tok[1:3 if tag.startswith("EDGE") else 2]]
            vals = np.array(tok[1 + len(ids):], dtype=float)
        except ValueError:
            raise FileFormatError(f"{path}:{lineno}: {tag} with non-numeric fields") from None
        need = {"VERTEX_SE2": 3, "VERTEX2": 3, "EDGE_SE2": 9, "EDGE2": 9, "VERTEX_SE3:QUAT": 7, "VERTEX3": 6,
                "EDGE_SE3:QUAT": 28, "EDGE3": 27}[tag]
        if len(vals) < need:
            raise FileFormatError(f"{path}:{lineno}: {tag} needs {need} numbers after the ids, got {len(vals)}")
        if not np.all(np.isfinite(vals[:need])):
            k = int(np.argmax(~np.isfinite(vals[:need])))
            raise FileFormatError(f"{path}:{lineno}: {tag} value {k + 1} after the ids is {tok[1 + len(ids) + k]!r}, not a "
                                  "finite number")
        if tag in ("VERTEX_SE2", "VERTEX2"):
            poses[ids[0]] = vals[:3].copy()
        elif tag == "VERTEX_SE3:QUAT":
            poses[ids[0]] = _quat_pose(vals)
        elif tag == "VERTEX3":
            poses[ids[0]] = tf.make_transform(rpy_matrix(*vals[3:6]), vals[:3])
        else:
            if tag == "EDGE_SE2":
                meas, info = vals[:3].copy(), _upper(vals[3:9], 3)
            elif tag == "EDGE2":
                xx, xy, yy, tt, xt, yt = vals[3:9]
                meas, info = vals[:3].copy(), np.array([[xx, xy, xt], [xy, yy, yt], [xt, yt, tt]])
            elif tag == "EDGE_SE3:QUAT":
                meas, info = _quat_pose(vals), _upper(vals[7:28], 6)
            else:
                meas, info = tf.make_transform(rpy_matrix(*vals[3:6]), vals[:3]), _upper(vals[6:27], 6)
            if np.any(np.diag(info) <= 0) or np.linalg.eigvalsh(info)[0] <= 0:
                raise FileFormatError(f"{path}:{lineno}: information matrix is not positive definite")
            edges.append(Edge(ids[0], ids[1], meas, info))
            edge_lines.append(lineno)
    if dim is None:
        raise FileFormatError(f"{path}: no g2o / TORO pose vertices or edges")
    if not edges:
        raise FileFormatError(f"{path}: no edges")
    g = PoseGraph(dim, poses, edges)
    if not poses:
        _chain_initial_poses(g)
    for e, lineno in zip(edges, edge_lines):
        for v in (e.i, e.j):
            if v not in g.poses:
                raise FileFormatError(f"{path}:{lineno}: edge {e.i} -> {e.j} references vertex {v}, which is not defined")
    return g


def _chain_initial_poses(g: PoseGraph) -> None:
    """Initial poses by composing edges outward from the smallest id (breadth-first over the edges)."""
    from collections import defaultdict, deque

    adj = defaultdict(list)
    for e in g.edges:
        adj[e.i].append((e, True))
        adj[e.j].append((e, False))
    start = min(adj)
    g.poses[start] = np.zeros(3) if g.dim == 2 else np.eye(4)
    queue = deque([start])
    while queue:
        v = queue.popleft()
        for e, fwd in adj[v]:
            w = e.j if fwd else e.i
            if w in g.poses:
                continue
            M = _as_matrix(g.dim, e.measurement)
            P = _as_matrix(g.dim, g.poses[v]) @ (M if fwd else tf.invert(M))
            g.poses[w] = _from_matrix(g.dim, P)
            queue.append(w)


def _as_matrix(dim: int, p: np.ndarray) -> np.ndarray:
    if dim == 3:
        return p
    T = np.eye(4)
    T[:2, :2] = [[np.cos(p[2]), -np.sin(p[2])], [np.sin(p[2]), np.cos(p[2])]]
    T[:2, 3] = p[:2]
    return T


def _from_matrix(dim: int, T: np.ndarray) -> np.ndarray:
    return T if dim == 3 else np.array([T[0, 3], T[1, 3], np.arctan2(T[1, 0], T[0, 0])])


# ---------------------------------------------------------------- writing
def _fmt(v) -> str:
    return " ".join(repr(float(x)) for x in np.ravel(v))


def write_g2o(path: str | Path, graph: PoseGraph) -> None:
    """Write g2o (EDGE_SE2 / EDGE_SE3:QUAT, upper-triangle information), atomically."""
    graph.check()
    lines = []
    iu = None
    for k in sorted(graph.poses):
        p = graph.poses[k]
        if graph.dim == 2:
            lines.append(f"VERTEX_SE2 {k} {_fmt(p)}")
        else:
            q = tf.matrix_to_quat(p[:3, :3], "xyzw")
            lines.append(f"VERTEX_SE3:QUAT {k} {_fmt(p[:3, 3])} {_fmt(q)}")
    for e in graph.edges:
        n = 3 if graph.dim == 2 else 6
        iu = np.triu_indices(n)
        if graph.dim == 2:
            lines.append(f"EDGE_SE2 {e.i} {e.j} {_fmt(e.measurement)} {_fmt(e.information[iu])}")
        else:
            q = tf.matrix_to_quat(e.measurement[:3, :3], "xyzw")
            lines.append(f"EDGE_SE3:QUAT {e.i} {e.j} {_fmt(e.measurement[:3, 3])} {_fmt(q)} {_fmt(e.information[iu])}")
    with atomic_path(path) as tmp:
        tmp.write_text("\n".join(lines) + "\n")


# ---------------------------------------------------------------- gtsam
_PERM6 = np.r_[3, 4, 5, 0, 1, 2]  # g2o (t, r) -> gtsam (r, t)


def _noise(gtsam, e: Edge, dim: int):
    info = e.information if dim == 2 else e.information[np.ix_(_PERM6, _PERM6)]
    model = gtsam.noiseModel.Gaussian.Information(info)
    if e.robust == "cauchy":
        return gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Cauchy.Create(e.robust_scale), model)
    if e.robust == "huber":
        return gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(e.robust_scale), model)
    return model


def _gtsam_pose(gtsam, dim: int, p: np.ndarray):
    return gtsam.Pose2(*p) if dim == 2 else gtsam.Pose3(p)


def _prior_noise(gtsam, dim: int):
    # the anchor gtsam's own g2o examples use
    if dim == 2:
        return gtsam.noiseModel.Diagonal.Variances(np.array([1e-6, 1e-6, 1e-8]))
    return gtsam.noiseModel.Diagonal.Variances(np.array([1e-6, 1e-6, 1e-6, 1e-4, 1e-4, 1e-4]))


def to_gtsam(graph: PoseGraph, anchor: int | None = None):
    """(NonlinearFactorGraph, Values) with a prior fixing the ``anchor`` vertex (default: the smallest id)."""
    import gtsam

    graph.check()
    fg = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    for k, p in graph.poses.items():
        values.insert(k, _gtsam_pose(gtsam, graph.dim, p))
    a = min(graph.poses) if anchor is None else anchor
    if graph.dim == 2:
        fg.add(gtsam.PriorFactorPose2(a, gtsam.Pose2(*graph.poses[a]), _prior_noise(gtsam, 2)))
    else:
        fg.add(gtsam.PriorFactorPose3(a, gtsam.Pose3(graph.poses[a]), _prior_noise(gtsam, 3)))
    for e in graph.edges:
        m = _gtsam_pose(gtsam, graph.dim, e.measurement)
        cls = gtsam.BetweenFactorPose2 if graph.dim == 2 else gtsam.BetweenFactorPose3
        fg.add(cls(e.i, e.j, m, _noise(gtsam, e, graph.dim)))
    return fg, values


def _read_values(graph: PoseGraph, values) -> dict[int, np.ndarray]:
    out = {}
    for k in graph.poses:
        if graph.dim == 2:
            p = values.atPose2(k)
            out[k] = np.array([p.x(), p.y(), p.theta()])
        else:
            out[k] = values.atPose3(k).matrix()
    return out


@dataclass
class OptimizationResult:
    graph: PoseGraph  # same edges, optimised poses
    initial_cost: float
    final_cost: float
    iterations: int
    method: str

    def summary(self) -> dict:
        return {"method": self.method, "vertices": len(self.graph.poses), "edges": len(self.graph.edges),
                "loops": sum(e.kind == "loop" for e in self.graph.edges), "initial_cost": self.initial_cost,
                "final_cost": self.final_cost, "iterations": self.iterations}


def optimize(graph: PoseGraph, method: str = "lm", max_iterations: int = 100, relative_error_tol: float = 1e-8,
             absolute_error_tol: float = 1e-8, isam2_batch: int = 1) -> OptimizationResult:
    """Optimise with gtsam: ``lm`` (batch Levenberg-Marquardt) or ``isam2`` (vertices fed in id order,
    ``isam2_batch`` vertices with their complete factors per update).

    The cost is gtsam's graph error (half the sum of squared whitened residuals, robust-weighted).
    """
    import gtsam

    fg, values = to_gtsam(graph)
    initial_cost = float(fg.error(values))
    if method == "lm":
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(max_iterations)
        params.setRelativeErrorTol(relative_error_tol)
        params.setAbsoluteErrorTol(absolute_error_tol)
        opt = gtsam.LevenbergMarquardtOptimizer(fg, values, params)
        result = opt.optimize()
        iterations = int(opt.iterations())
    elif method == "isam2":
        result, iterations = _isam2_batches(graph, fg, values, isam2_batch)
    else:
        raise InputError(f"unknown optimiser {method!r}; known: lm, isam2")
    final_cost = float(fg.error(result))
    if not np.isfinite(final_cost):
        raise InputError("pose-graph optimisation diverged (non-finite cost)")
    out = PoseGraph(graph.dim, _read_values(graph, result), graph.edges)
    return OptimizationResult(out, initial_cost, final_cost, iterations, method)


def _isam2_batches(graph: PoseGraph, fg, values, batch: int = 1, final_updates: int = 10):
    """Feed iSAM2 ``batch`` vertices at a time with the factors that become complete, as an online mapper
    would (batch 1: one update per vertex). Each update relinearises and re-eliminates the affected part of
    the Bayes tree, so on a dense file (w10000: 64k edges) batching cuts the run time by about the batch."""
    import gtsam

    if batch < 1:
        raise InputError(f"iSAM2 batch must be at least 1 vertex, got {batch}")
    params = gtsam.ISAM2Params()
    # gtsam's default relinearises every 10th update, tuned for one update per vertex; batches are fewer
    params.relinearizeSkip = 1 if batch > 1 else 10
    isam = gtsam.ISAM2(params)
    keys = sorted(graph.poses)
    rank = {k: r for r, k in enumerate(keys)}
    # factor 0 is the prior on keys[0]; the edges follow in order
    last_of = [0] + [max(rank[e.i], rank[e.j]) for e in graph.edges]
    by_vertex: dict[int, list[int]] = {}
    for f, r in enumerate(last_of):
        by_vertex.setdefault(r, []).append(f)
    # a new vertex starts at the current estimate of its predecessor composed with their edge (the file's
    # own initial values drift, and a batch of them far off slows iSAM2's convergence); else the file's value
    chain = {}
    for e in graph.edges:
        if e.i in rank and e.j in rank and rank[e.j] == rank[e.i] + 1 and e.j not in chain:
            chain[e.j] = (e.i, _gtsam_pose(gtsam, graph.dim, e.measurement))
    at = (lambda v, k: v.atPose2(k)) if graph.dim == 2 else (lambda v, k: v.atPose3(k))
    updates = 0
    new_f, new_v = gtsam.NonlinearFactorGraph(), gtsam.Values()
    current = gtsam.Values()
    for r, k in enumerate(keys):
        for f in by_vertex.get(r, []):
            new_f.add(fg.at(f))
        if k in chain and (new_v.exists(chain[k][0]) or current.exists(chain[k][0])):
            prev, m = chain[k]
            start = (at(new_v, prev) if new_v.exists(prev) else at(current, prev)).compose(m)
        else:
            start = at(values, k)
        new_v.insert(k, start)
        if (r + 1) % batch == 0 or r == len(keys) - 1:
            isam.update(new_f, new_v)
            updates += 1
            new_f, new_v = gtsam.NonlinearFactorGraph(), gtsam.Values()
            current = isam.calculateEstimate()
    # a few updates without new factors finish the relinearisation of what the last batches moved
    cost = fg.error(current)
    for _ in range(final_updates):
        isam.update()
        updates += 1
        current = isam.calculateEstimate()
        new_cost = fg.error(current)
        if cost - new_cost <= 1e-6 * max(cost, 1e-12):
            break
        cost = new_cost
    return current, updates
