"""Multi-robot / multi-session fusion: N sessions' maps and trajectories moved into one common frame.

SESSIONS.yaml::

    sessions:
      - name: robot_a
        map: a/map.ply               # the session's map, in its own frame (paths relative to the file)
        trajectory: a/traj.tum       # optional, in the same frame
        rough: a/rough.txt           # optional rough T_common_session (GNSS, a hand placement)
        anchor: true                 # optional: this session fixes the common (geo) frame; default the first
        scale: unknown               # optional (default known): a monocular VO map of unknown scale

1. Pairs: sessions whose rough-placed maps overlap (boxes), the nearest ``max_neighbours`` of each; a
   session without a rough pose is paired with every other one and found by global registration.
2. Each pair is registered as one Dask task (``register_coarse_to_fine``: SE(3), or Sim(3) when either
   session's scale is unknown); untrusted pairs are dropped and reported.
3. One pose graph over the sessions' anchor poses T_common_session (gtsam Pose3): a prior fixes the
   anchor, every trusted pair is a between factor with its registration covariance (floored: ICP
   covariances are optimistic) under a Cauchy kernel, so one wrong pair cannot pull the others; pairs
   whose residual stays beyond the chi-square gate are rejected and the graph is solved again without them.
   With a session of unknown scale the graph is over Similarity3 (gtsam) instead: Sim(3) pairs carry
   their registration's log-scale variance, SE(3) pairs and every session of known scale hold the scale
   (a tight prior on the log-scale alone), so only the unknown scales are estimated.
4. Every placed session's map and trajectory is moved into the common frame, and one fused map with a
   ``label`` per point naming the session (sessions.json maps labels to names).
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from mapfuse.core import transforms as tf
from mapfuse.core.cloud import PointCloud
from mapfuse.core.errors import InputError, RegistrationError
from mapfuse.registration.result import jsonable

log = logging.getLogger(__name__)

SESSION_KEYS = ("name", "map", "trajectory", "rough", "anchor", "scale")
SCALES = ("known", "unknown")


@dataclass
class SessionSpec:
    name: str
    map: str
    trajectory: str | None = None
    rough: str | None = None
    anchor: bool = False
    scale: str = "known"  # "unknown": the map's scale is estimated (Sim(3)), e.g. monocular VO

    @property
    def free_scale(self) -> bool:
        return self.scale == "unknown"


@dataclass
class FuseConfig:
    max_neighbours: int = 4  # pairs per session from rough positions (nearest first)
    overlap_margin: float = 0.0  # rough boxes grown by this (map units) before the overlap test
    min_sigma_rotation_deg: float = 0.05  # covariance floor: ICP covariances ignore systematic error
    min_sigma_translation: float = 0.001  # map units
    cauchy_scale: float = 1.0  # robust kernel width, in standard deviations
    reject_chi2: float = 16.81  # 6-DoF chi-square at 99 %: a pair beyond it after solving is rejected
    anchor_sigma: float = 1e-6  # the anchor's prior (rad / map units): fixed in practice
    global_config: dict = field(default_factory=dict)
    fine_config: dict = field(default_factory=dict)
    min_fitness: float = 0.2
    min_sigma_log_scale: float = 1e-3  # Sim(3) pairs: floor of the log-scale deviation (ICP: optimistic)
    known_scale_sigma: float = 1e-6  # log-scale deviation of SE(3) pairs and known-scale sessions: held in practice
    reject_chi2_sim3: float = 18.48  # 7-DoF chi-square at 99 % (Similarity3 graph)

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class PairResult:
    target: str
    source: str
    T_target_source: np.ndarray
    covariance: np.ndarray  # 6x6, left perturbation in the target frame, rotation first
    trusted: bool
    fitness: float
    reason: str
    time_s: float
    status: str = "pending"  # used | rejected | untrusted
    with_scale: bool = False  # a Sim(3) registration: covariance 7x7 (log-scale last)

    def to_dict(self) -> dict:
        return jsonable(asdict(self))


@dataclass
class FusionResult:
    names: list[str]
    anchor: str
    T_common_session: dict[str, np.ndarray]  # placed sessions only
    unplaced: list[str]
    pairs: list[PairResult]
    config: FuseConfig
    time_s: float

    def to_dict(self) -> dict:
        return jsonable({"sessions": self.names, "anchor": self.anchor, "T_common_session": self.T_common_session,
                         "unplaced": self.unplaced, "pairs": [p.to_dict() for p in self.pairs],
                         "config": self.config.to_dict(), "time_s": self.time_s})


def load_sessions(path: str | Path) -> list[SessionSpec]:
    from mapfuse.distributed.specs import load_entries

    entries = load_entries(path, "sessions", SESSION_KEYS, ("map", "trajectory", "rough"), ("name", "map"),
                           min_entries=2)
    out = []
    for where, e in entries:
        scale = e.get("scale", "known")
        if scale not in SCALES:
            raise InputError(f"{where}: scale must be one of {', '.join(SCALES)}, got {scale!r}")
        out.append(SessionSpec(**dict(e, anchor=bool(e.get("anchor", False)), scale=scale)))
    if sum(s.anchor for s in out) > 1:
        raise InputError(f"{path}: more than one session is marked anchor")
    return out


def _rough(s: SessionSpec) -> np.ndarray | None:
    from mapfuse.io import read_transform

    return read_transform(s.rough) if s.rough else None


def candidate_pairs(sessions: list[SessionSpec], clouds: dict[str, PointCloud], cfg: FuseConfig) -> list[tuple]:
    """(target, source) pairs worth registering: rough boxes that overlap, nearest first; no rough -> all."""
    rough = {s.name: _rough(s) for s in sessions}
    boxes, centres = {}, {}
    for s in sessions:
        if rough[s.name] is not None:
            p = tf.apply(rough[s.name], clouds[s.name].points)
            boxes[s.name] = (p.min(axis=0) - cfg.overlap_margin, p.max(axis=0) + cfg.overlap_margin)
            centres[s.name] = p.mean(axis=0)
    chosen = set()
    for s in sessions:
        others = [o for o in sessions if o.name != s.name]
        if s.name not in boxes:
            chosen.update(tuple(sorted((s.name, o.name))) for o in others)
            continue
        near = []
        for o in others:
            if o.name not in boxes:
                continue  # paired from o's side
            (alo, ahi), (blo, bhi) = boxes[s.name], boxes[o.name]
            if np.all(alo <= bhi) and np.all(blo <= ahi):
                near.append((float(np.linalg.norm(centres[s.name] - centres[o.name])), o.name))
        chosen.update(tuple(sorted((s.name, n))) for _, n in sorted(near)[: cfg.max_neighbours])
    order = {s.name: i for i, s in enumerate(sessions)}
    return sorted(chosen, key=lambda p: (order[p[0]], order[p[1]]))


def register_pair(target: SessionSpec, source: SessionSpec, cfg: FuseConfig) -> PairResult:
    """One pair (a Dask task): T_target_source from the rough poses' guess (if any) and global registration."""
    from dataclasses import replace

    from mapfuse.io import read_cloud
    from mapfuse.core.typed_config import config_from_dict
    from mapfuse.registration.config import FineConfig, GlobalConfig
    from mapfuse.registration.pipeline import register_coarse_to_fine

    t0 = time.perf_counter()
    tgt, src = read_cloud(target.map), read_cloud(source.map)
    rt, rs = _rough(target), _rough(source)
    init = tf.invert(rt) @ rs if rt is not None and rs is not None else None
    with_scale = target.free_scale or source.free_scale
    dof = 7 if with_scale else 6
    gcfg = config_from_dict(GlobalConfig, cfg.global_config)
    fcfg = replace(config_from_dict(FineConfig, cfg.fine_config), method="gicp", with_scale=with_scale)
    try:
        reg = register_coarse_to_fine(src, tgt, init=init, with_scale=with_scale, global_config=gcfg,
                                      fine_config=fcfg, min_fitness=cfg.min_fitness)
    except RegistrationError as exc:
        return PairResult(target.name, source.name, np.eye(4), np.eye(dof), False, 0.0, str(exc),
                          time.perf_counter() - t0, "untrusted", with_scale)
    # about the origin: the left perturbation Exp(d) T that _right_covariance turns into gtsam's right one
    full = np.asarray(reg.fine_result.covariance_at(np.zeros(3)), float)
    cov = np.eye(dof)
    cov[: min(dof, len(full)), : min(dof, len(full))] = full[:dof, :dof]  # a missing log-scale: floored below
    return PairResult(target.name, source.name, reg.T_target_source, cov, bool(reg.trustworthy),
                      float(reg.fine_result.fitness), reg.reason, time.perf_counter() - t0,
                      "pending" if reg.trustworthy else "untrusted", with_scale)


def _floored(cov: np.ndarray, cfg: FuseConfig) -> np.ndarray:
    """Symmetrise and floor the covariance's eigenvalues per block (rotation, translation(, log-scale))."""
    c = 0.5 * (cov + cov.T)
    if not np.all(np.isfinite(c)):
        c = np.eye(len(cov))
    floors = np.r_[np.full(3, np.radians(cfg.min_sigma_rotation_deg) ** 2), np.full(3, cfg.min_sigma_translation ** 2)]
    if len(c) == 7:
        floors = np.r_[floors, cfg.min_sigma_log_scale ** 2]
    w, V = np.linalg.eigh(c + np.diag(floors))
    return (V * np.maximum(w, floors.min())) @ V.T


def _right_covariance(T: np.ndarray, cov_left: np.ndarray) -> np.ndarray:
    """gtsam perturbs poses on the right (T Exp(xi)); the registration's covariance is on the left (Exp(d) T)."""
    import gtsam

    A = gtsam.Pose3(tf.invert(T)).AdjointMap()
    return A @ cov_left @ A.T


def to_similarity3(T: np.ndarray):
    """gtsam's Similarity3 (matrix [R t; 0 1/s], x -> s (R x + t)) of a 4x4 [sR t'; 0 1] (x -> s R x + t')."""
    import gtsam

    s, R, t = tf.sim3_decompose(T)
    return gtsam.Similarity3(gtsam.Rot3(R), t / s, s)


def from_similarity3(S) -> np.ndarray:
    s = float(S.scale())
    T = np.eye(4)
    T[:3, :3] = s * S.rotation().matrix()
    T[:3, 3] = s * np.asarray(S.translation(), float)
    return T


def _right_covariance_sim3(T: np.ndarray, cov_left: np.ndarray) -> np.ndarray:
    """As _right_covariance for Similarity3: to first order gtsam's left perturbation Exp([w, u, lambda]) S
    moves x by (lambda + hat(w)) x + u, the registration's [rotation, translation, log-scale] about the origin."""
    A = to_similarity3(tf.invert(T)).AdjointMap()
    return A @ cov_left @ A.T


class _Graph:
    """The factors of one solve over Pose3 (every scale known) or Similarity3 (some scale unknown)."""

    def __init__(self, sim3: bool, cfg: FuseConfig) -> None:
        import gtsam

        self.gtsam, self.sim3, self.cfg = gtsam, sim3, cfg
        self.dof = 7 if sim3 else 6
        self.gate = cfg.reject_chi2_sim3 if sim3 else cfg.reject_chi2

    def value(self, T: np.ndarray):
        return to_similarity3(T) if self.sim3 else self.gtsam.Pose3(T)

    def prior(self, key: int, T: np.ndarray, model):
        g = self.gtsam
        return (g.PriorFactorSimilarity3 if self.sim3 else g.PriorFactorPose3)(key, self.value(T), model)

    def scale_prior(self, key: int, T: np.ndarray, scale: float):
        """A session of known scale: its log-scale held at the anchor's, rotation and translation free."""
        g = self.gtsam
        s, R, t = tf.sim3_decompose(T)
        sigmas = np.r_[np.full(6, 1e6), self.cfg.known_scale_sigma]
        return g.PriorFactorSimilarity3(key, to_similarity3(tf.make_transform(R, t, scale)),
                                        g.noiseModel.Diagonal.Sigmas(sigmas))

    def between(self, p: PairResult, key: dict, robust: bool):
        g = self.gtsam
        cov = _floored(p.covariance, self.cfg)
        if self.sim3:
            if len(cov) == 6:  # an SE(3) pair between sessions of known scale: their scales agree
                cov = np.block([[cov, np.zeros((6, 1))], [np.zeros((1, 6)), np.full((1, 1), self.cfg.known_scale_sigma ** 2)]])
            cov = _right_covariance_sim3(p.T_target_source, cov)
        else:
            cov = _right_covariance(p.T_target_source, cov)
        model = g.noiseModel.Gaussian.Covariance(cov)
        if robust:
            model = g.noiseModel.Robust.Create(g.noiseModel.mEstimator.Cauchy.Create(self.cfg.cauchy_scale), model)
        factor = g.BetweenFactorSimilarity3 if self.sim3 else g.BetweenFactorPose3
        return factor(key[p.target], key[p.source], self.value(p.T_target_source), model)

    def pose(self, result, key: int) -> np.ndarray:
        return from_similarity3(result.atSimilarity3(key)) if self.sim3 else result.atPose3(key).matrix()


def solve_pose_graph(names: list[str], anchor: str, pairs: list[PairResult], initial: dict[str, np.ndarray],
                     anchor_pose: np.ndarray, cfg: FuseConfig, free_scale: set[str] | None = None
                     ) -> tuple[dict[str, np.ndarray], list[str]]:
    """T_common_session for every session connected to the anchor by trusted pairs; marks each pair used or
    rejected. Returns the poses and the sessions left unplaced. Sessions in ``free_scale`` have an unknown
    scale: the graph is then over Similarity3 and their T_common_session are similarities."""
    import gtsam

    free = set(free_scale or ()) - {anchor}
    G = _Graph(bool(free), cfg)
    anchor_scale = tf.sim3_decompose(anchor_pose)[0]
    key = {n: i for i, n in enumerate(names)}
    live = [p for p in pairs if p.trusted]
    for _ in range(len(live) + 1):
        placed = _connected(anchor, [p for p in live if p.status != "rejected"])
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        graph.add(G.prior(key[anchor], anchor_pose, gtsam.noiseModel.Isotropic.Sigma(G.dof, cfg.anchor_sigma)))
        if G.sim3:
            for n in placed - free - {anchor}:
                graph.add(G.scale_prior(key[n], initial[n], anchor_scale))
        edges = []
        for p in live:
            if p.status == "rejected" or p.target not in placed:
                continue
            graph.add(G.between(p, key, robust=True))
            edges.append((p, G.between(p, key, robust=False)))
        for n in placed:
            values.insert(key[n], G.value(initial[n]))
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(100)
        result = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
        chi2 = [(2.0 * f.error(result), p) for p, f in edges]
        worst = max(chi2, key=lambda x: x[0], default=(0.0, None))
        if worst[0] <= G.gate:
            for c, p in chi2:
                p.status = "used"
                p.reason = f"{p.reason}; chi2 {c:.3g}".lstrip("; ")
            poses = {n: G.pose(result, key[n]) for n in placed}
            return poses, [n for n in names if n not in placed]
        worst[1].status = "rejected"  # the pair the graph disagrees with most goes; solve again without it
        worst[1].reason = f"rejected by the pose graph (chi2 {worst[0]:.3g} > {G.gate})"
        log.info("pair %s<-%s rejected (chi2 %.3g)", worst[1].target, worst[1].source, worst[0])
    raise RegistrationError("pose graph: no consistent set of pairs")


def _connected(anchor: str, pairs: list[PairResult]) -> set[str]:
    seen, frontier = {anchor}, [anchor]
    while frontier:
        n = frontier.pop()
        for p in pairs:
            for a, b in ((p.target, p.source), (p.source, p.target)):
                if a == n and b not in seen:
                    seen.add(b)
                    frontier.append(b)
    return seen


def _spanning_initial(anchor: str, anchor_pose: np.ndarray, pairs: list[PairResult], rough: dict) -> dict:
    """Initial poses: the rough ones where given, else chained along trusted pairs from the anchor."""
    init = {n: r for n, r in rough.items() if r is not None}
    init[anchor] = anchor_pose
    changed = True
    while changed:
        changed = False
        for p in pairs:
            if not p.trusted:
                continue
            if p.target in init and p.source not in init:
                init[p.source] = init[p.target] @ p.T_target_source
                changed = True
            elif p.source in init and p.target not in init:
                init[p.target] = init[p.source] @ tf.invert(p.T_target_source)
                changed = True
    return init


def fuse_sessions(sessions: list[SessionSpec], cfg: FuseConfig | None = None, client=None) -> FusionResult:
    """Register the overlapping pairs in parallel on ``client`` (in-process without one) and solve the graph."""
    from mapfuse.io import read_cloud

    cfg = cfg or FuseConfig()
    t0 = time.perf_counter()
    names = [s.name for s in sessions]
    anchor_spec = next((s for s in sessions if s.anchor), sessions[0])
    clouds = {s.name: read_cloud(s.map) for s in sessions}
    by_name = {s.name: s for s in sessions}
    pairs_todo = candidate_pairs(sessions, clouds, cfg)
    if not pairs_todo:
        raise InputError("no two sessions overlap at their rough positions: nothing to fuse")
    if client is None:
        pairs = [register_pair(by_name[a], by_name[b], cfg) for a, b in pairs_todo]
    else:
        futs = [client.submit(register_pair, by_name[a], by_name[b], cfg, pure=False) for a, b in pairs_todo]
        pairs = client.gather(futs)
    rough = {s.name: _rough(s) for s in sessions}
    anchor_pose = rough[anchor_spec.name] if rough[anchor_spec.name] is not None else np.eye(4)
    initial = _spanning_initial(anchor_spec.name, anchor_pose, pairs, rough)
    poses, unplaced = solve_pose_graph(names, anchor_spec.name, pairs, initial, anchor_pose, cfg,
                                       {s.name for s in sessions if s.free_scale})
    if unplaced:
        log.warning("sessions not connected to the anchor by trusted pairs: %s", ", ".join(unplaced))
    return FusionResult(names, anchor_spec.name, poses, unplaced, pairs, cfg, time.perf_counter() - t0)


def session_files(sessions: list[SessionSpec]) -> list[str]:
    """The files the sessions are read from (maps, trajectories, rough fixes): an output may not touch them."""
    return [f for s in sessions for f in (s.map, s.trajectory, s.rough) if f]


def write_fusion(result: FusionResult, sessions: list[SessionSpec], outdir: str | Path, overwrite: bool = False,
                 inputs=()) -> Path:
    """OUT/<session>/{map.ply, trajectory.tum, T_common_session.txt}, OUT/fused_map.ply (label = session),
    sessions.json, pairs.csv, fusion.json: a mapfuse output set (io.outputs), never over an input or a folder
    mapfuse did not write, and over an earlier run only with ``overwrite``."""
    from mapfuse.distributed.outputs import table_csv
    from mapfuse.io import read_cloud, read_trajectory, write_cloud, write_trajectory
    from mapfuse.io.outputs import OutputSet
    from mapfuse.io.transforms import write_transform

    outdir = Path(outdir)
    with OutputSet(outdir, inputs=[*session_files(sessions), *inputs], overwrite=overwrite).check() as tmp:
        labels, fused = {}, []
        for i, s in enumerate(sessions):
            T = result.T_common_session.get(s.name)
            if T is None:
                continue
            labels[i] = s.name
            d = tmp / s.name
            d.mkdir()
            cloud = read_cloud(s.map).transformed(T)
            write_cloud(d / "map.ply", cloud)
            write_transform(d / "T_common_session.txt", T)
            if s.trajectory:
                write_trajectory(d / "trajectory.tum", read_trajectory(s.trajectory).transformed(T), "tum")
            fused.append(PointCloud(cloud.points, colors=cloud.colors, labels=np.full(len(cloud), i)))
        write_cloud(tmp / "fused_map.ply", PointCloud.concatenate(fused))
        (tmp / "sessions.json").write_text(json.dumps({"labels": labels, "anchor": result.anchor,
                                                       "unplaced": result.unplaced}, indent=2))
        rows = [{k: v for k, v in p.to_dict().items() if k not in ("covariance",)} for p in result.pairs]
        (tmp / "pairs.csv").write_text(table_csv(rows, ("target", "source", "status", "trusted", "fitness",
                                                                "time_s", "reason")))
        (tmp / "fusion.json").write_text(json.dumps(result.to_dict(), indent=2))
    return outdir


__all__ = ["SessionSpec", "FuseConfig", "PairResult", "FusionResult", "load_sessions", "candidate_pairs",
           "register_pair", "solve_pose_graph", "fuse_sessions", "write_fusion", "session_files", "to_similarity3", "from_similarity3"]
