"""Global registration with no initial guess, across unknown scale.

Pipeline: centre and normalise both clouds (RMS radius) to get a scale prior, then for a small set of
scale hypotheses around it compute FPFH on the source at the hypothesised radius (feature radii scaled
by the hypothesis, so matching features describe the same physical neighbourhood), match features,
and keep the largest set of pairwise-consistent correspondences: two correspondences agree when the
target distance equals scale x the source distance (a scale-invariant test once scale is bounded).
A greedy maximum clique on that consistency graph, then Umeyama Sim(3) and truncated-least-squares
re-estimation, gives each hypothesis a transform; the hypothesis with the best fitness wins.
Why this choice: monocular maps only differ from the reference by a similarity, and the extent
ratio is a usable prior up to the overlap fraction; scanning hypotheses in that band covers partial
overlap while the clique test rejects > 95 % outlier matches without random sampling.
"""

from __future__ import annotations

import logging
import time
from dataclasses import replace

import numpy as np
from scipy.spatial import cKDTree

from mapfuse.core import transforms as tf
from mapfuse.core.cloud import PointCloud, as_points
from mapfuse.core.errors import InputError, MapfuseError, RegistrationError
from mapfuse.geometry.neighbors import (
    NeighborIndex,
    local_covariances,
    normals_from_covariances,
    orient_normals,
)
from mapfuse.geometry.voxel import voxel_downsample
from mapfuse.registration.candidates import (  # noqa: F401 (greedy_cliques, robust_similarity: public since v1)
    Candidate,
    distinct_poses,
    full_graph_candidates,
    greedy_cliques,
    nearest_both_ways,
    overlap,
    pair_candidates,
    robust_similarity,
    top_k_both_ways,
)
from mapfuse.registration.config import GlobalConfig, both_viewpoints
from mapfuse.registration.features import feature_neighbours, fpfh, match_features
from mapfuse.registration.prepared import PreparedCloud
from mapfuse.registration.result import GlobalResult
from mapfuse.registration.stability import Stability, pose_stability
from mapfuse.registration.trust import GLOBAL_CHECKS, GlobalEvidence, first_failure
from mapfuse.registration.verify import (
    REFINE_NEIGHBOURS,
    overlap_constraint,
    overlapping,
    refine_narrowing,
    scale_change,
    verify,
)
from mapfuse.registration.visibility import as_viewpoint

log = logging.getLogger(__name__)


def _downsample_to(points: np.ndarray, voxel: float, max_points: int, seed: int) -> tuple[np.ndarray, float]:
    down = voxel_downsample(points, voxel)
    while len(down) > max_points:
        voxel *= 1.25
        down = voxel_downsample(points, voxel)
    return down, voxel


def rms_radius(points: np.ndarray) -> float:
    """Root-mean-square distance of the points from their centroid."""
    return float(np.sqrt(np.mean(np.sum((points - points.mean(axis=0)) ** 2, axis=1))))


def default_voxel(points: np.ndarray) -> float:
    """The global stage's starting voxel: the cloud's RMS radius / 30."""
    return rms_radius(points) / 30.0


def _oriented_normals(points: np.ndarray, radius: float, viewpoint: np.ndarray) -> np.ndarray:
    normals, _ = normals_from_covariances(local_covariances(points, radius=radius))
    return orient_normals(points, normals, viewpoint)


def _decisive(pool, cfg: GlobalConfig) -> bool:
    """A candidate that no other scale hypothesis is likely to beat: wide overlap and a large consensus."""
    return any(len(c.inliers) >= cfg.decisive_consensus and np.sqrt(c.fitness * c.coverage) >= cfg.decisive_overlap
               for c in pool)


def _overlap_centre(T, src_d, index_t, eps) -> np.ndarray:
    moved, near = overlapping(T, src_d, index_t, eps)
    return moved[near].mean(axis=0) if near.any() else moved.mean(axis=0)


def low_overlap_evidence(T, src_d, tgt_prep, index_t, eps, vt, cfg: GlobalConfig) -> tuple[np.ndarray, Stability]:
    """A low-overlap answer (centred frames) refined rigidly in narrowing windows at the global voxel
    (verify.refine_narrowing; one wide window drags a small overlap off), and how stable that refinement is
    under re-initialisation (stability.py). An answer that cannot be refined is infinitely unstable."""
    windows = cfg.low_overlap_refine_windows[0]

    def refine(start):
        return refine_narrowing(src_d, tgt_prep, start, eps, windows).T_target_source

    try:
        home = refine(T)
    except MapfuseError:
        return T, Stability(float("inf"), float("inf"))
    centre = _overlap_centre(home, src_d, index_t, eps)
    return home, pose_stability(home, refine, centre, cfg.stability_angle_deg, cfg.stability_shift_voxels * vt, vt)


def polish_low_overlap(T, src_c, tgt_c, eps, vt, cfg: GlobalConfig) -> np.ndarray:
    """A trusted low-overlap answer refined at ``vt / low_overlap_polish_factor`` in narrowing windows: at the
    global voxel the cost's minimum can lie a few degrees off when little overlaps (scanner crops 21 m apart:
    a clique 0.7 deg from the truth settles 4.1 deg off, stable; at half the voxel 0.6 deg). Kept only if it
    stays within ``polish_max_move`` of the answer the evidence vouched for."""
    fine = vt / cfg.low_overlap_polish_factor
    src_f, _ = _downsample_to(src_c, fine, cfg.polish_max_points, cfg.seed)
    tgt_f, _ = _downsample_to(tgt_c, fine, cfg.polish_max_points, cfg.seed)
    try:
        polished = refine_narrowing(src_f, PreparedCloud(tgt_f, k_neighbors=REFINE_NEIGHBOURS,
                                                         num_threads=cfg.num_threads),
                                    T, eps, cfg.low_overlap_polish_windows).T_target_source
    except MapfuseError:
        return T
    e = tf.transform_errors(polished, T)
    if e["rotation_error_deg"] > cfg.polish_max_move_deg or e["translation_error"] > cfg.polish_max_move_voxels * vt:
        return T
    return polished


def _every_nth(points: np.ndarray, at_most: int) -> np.ndarray:
    """A deterministic subsample of about ``at_most`` points (voxel output is spatially ordered)."""
    return points[::max(1, int(np.ceil(len(points) / at_most)))]


def _balanced_overlap(c: Candidate) -> float:
    """min(fitness, coverage): a source shrunken by a wrong scale raises its fitness, never its coverage."""
    return min(c.fitness, c.coverage)


def _to_verify(pool: list[Candidate], oriented: bool, eps: float, cfg: GlobalConfig) -> list[Candidate]:
    """The candidates worth a refinement: the best few *different* poses (pool sorted by key), so that a
    look-alike rival, if any, gets compared.

    With viewpoints every scale hypothesis gets its own share, so that well-fitting wrong scales (a shrunken
    source fits anywhere) cannot crowd out the hypothesis that holds the truth; the true pose there often
    comes from a candidate far down its hypothesis' ranking (23-96 deg off, found by the refinement). With an
    unknown scale only the ``verify_full_hypotheses`` hypotheses whose best candidate overlaps most evenly
    (``_balanced_overlap``) get the whole share, the others ``verify_per_other_hypothesis`` each."""
    if not oriented:
        groups, shares = [pool], [cfg.verify_candidates]
    else:
        by_hyp = {}
        for c in pool:
            by_hyp.setdefault(c.hypothesis, []).append(c)
        groups = list(by_hyp.values())
        shares = [cfg.verify_per_hypothesis] * len(groups)
        if cfg.with_scale:
            order = sorted(range(len(groups)), key=lambda g: max(map(_balanced_overlap, groups[g])), reverse=True)
            for g in order[cfg.verify_full_hypotheses:]:
                shares[g] = min(cfg.verify_per_other_hypothesis, cfg.verify_per_hypothesis)
    chosen: list[Candidate] = []
    for group, share in zip(groups, shares):
        taken: list[Candidate] = []
        for cand in group:
            if all(distinct_poses(cand.T, c.T, eps) for c in taken):
                taken.append(cand)
            if len(taken) == share:
                break
        chosen += taken
    return chosen


def _climb(evaluate, n: int, start: int, beyond: int, clear_ratio: float, decisive) -> None:
    """Evaluate hypotheses 0..n-1 (in log-scale order) from ``start`` outward, always next to the best one so
    far, until its ``beyond`` neighbours on each side are evaluated and it is a clear peak: ``clear_ratio``
    times every other hypothesis' score (or the range ends, or ``decisive()``).

    The score, the best candidate's min(fitness, coverage), peaks at the true scale: a source shrunk by a
    wrong scale loses coverage, one enlarged loses fitness (top2 -> bun000: 0.33-0.47 at the true hypothesis,
    falling on both sides). Far from it the scores are a noisy floor (0.10-0.17, LiDAR): a peak that is not
    clear of the others is searched past (BENCHMARKS.md)."""
    score: dict[int, float] = {}

    def visit(k):
        value = evaluate(k)
        score[k] = -1.0 if value is None else value

    visit(start)
    while not decisive():
        peak = max(sorted(score), key=lambda k: score[k])
        todo = [k for k in range(peak - beyond, peak + beyond + 1) if 0 <= k < n and k not in score]
        if not todo:
            others = [v for k, v in score.items() if k != peak]
            if not others or score[peak] >= clear_ratio * max(others):
                return
            todo = [k for k in range(n) if k not in score]
            if not todo:
                return
        # the nearest to the peak first: the peak may move before the farther ones are needed
        visit(min(todo, key=lambda k: (abs(k - peak), k)))


def register_global(source: PointCloud | np.ndarray, target: PointCloud | np.ndarray,
                    config: GlobalConfig | None = None, **overrides) -> GlobalResult:
    """Estimate T_target_source (a similarity when ``with_scale``) with no initial guess.

    A rigid pair without sensor positions that the greedy clique search cannot trust is searched again
    over the full compatibility graph (``escalate_to_full``): slower, but it finds the few true matches of a
    small overlap among many more wrong ones. Its answer replaces the first only if it is trusted."""
    cfg = replace(config or GlobalConfig(), **overrides)
    t0 = time.perf_counter()
    first = _register_once(source, target, cfg)
    if (first.trustworthy or not cfg.escalate_to_full or cfg.clique_search != "greedy" or cfg.with_scale
            or both_viewpoints(cfg)):
        return first
    full = _register_once(source, target, replace(cfg, clique_search="full"))
    chosen = full if full.trustworthy else first
    if not full.trustworthy:
        chosen = replace(first, reason=f"{first.reason} (the full-graph search: {full.reason})")
    return replace(chosen, time_s=time.perf_counter() - t0)


def _register_once(source, target, cfg: GlobalConfig) -> GlobalResult:
    t0 = time.perf_counter()
    src_all, tgt_all = as_points(source), as_points(target)
    for name, pts in (("source", src_all), ("target", tgt_all)):
        if len(pts) < 20:
            raise InputError(f"{name} cloud has {len(pts)} points; global registration needs at least 20")
    cs, ct = src_all.mean(axis=0), tgt_all.mean(axis=0)
    src_c, tgt_c = src_all - cs, tgt_all - ct
    # the clouds are centred here, so are the sensor positions
    viewpoints = tuple(None if v is None else as_viewpoint(v, name) - c for v, name, c in
                       ((cfg.source_viewpoint, "source", cs), (cfg.target_viewpoint, "target", ct)))
    rs, rt = rms_radius(src_c), rms_radius(tgt_c)
    if rs <= 0 or rt <= 0:
        raise InputError("a cloud has all its points at one location")
    prior = rt / rs if cfg.with_scale else 1.0

    vt = cfg.voxel_size or rt / 30.0  # default_voxel(tgt_c), its RMS radius already at hand
    tgt_d, vt = _downsample_to(tgt_c, vt, cfg.max_points, cfg.seed)
    if len(tgt_d) < 20:
        raise InputError(f"target has {len(tgt_d)} points after voxel {vt:g}; too few for features")
    # both sensors known: normals get their true sign, features keep it, and oriented pairs propose poses
    oriented = both_viewpoints(cfg)
    eps = cfg.inlier_factor * vt

    if cfg.with_scale:
        hyps = prior * cfg.scale_hypothesis_span ** np.linspace(-1, 1, cfg.scale_hypotheses)
        lo, hi = cfg.scale_range
        hyps = hyps[(hyps >= lo) & (hyps <= hi)]
        if len(hyps) == 0:
            raise InputError(f"the extent ratio {prior:.3g} lies outside scale_range {cfg.scale_range}")
        band = cfg.scale_hypothesis_span ** (1.0 / max(cfg.scale_hypotheses - 1, 1)) * 1.05
    else:
        hyps, band = np.array([1.0]), 1.0
    climbing = cfg.with_scale and cfg.scale_search == "climb" and len(hyps) > 1  # hyps in log-scale order
    if not oriented and not climbing:
        # nearest the extent-ratio prior first, so that a decisive hypothesis ends the scan early (the
        # oriented search keeps its order: its pair sampling draws from one random stream, and drawn per
        # hypothesis in prior order it trusted 2 wrong poses of 40 on top2 -> bun000, BENCHMARKS.md)
        hyps = hyps[np.argsort(np.abs(np.log(hyps / prior)), kind="stable")]

    def target_features():
        n = _oriented_normals(tgt_d, cfg.normal_radius_factor * vt, viewpoints[1]) if oriented else None
        return n, fpfh(tgt_d, cfg.feature_radius_factor * vt, cfg.normal_radius_factor * vt, normals=n, signed=oriented)

    def source_features(s_h):
        """(points, oriented normals, features) of the source at hypothesis ``s_h``; None: too sparse for it."""
        try:
            src_d, _ = _downsample_to(src_c, vt / s_h, cfg.max_points, cfg.seed)
            if len(src_d) < 20:
                return None
            n_s = _oriented_normals(src_d, cfg.normal_radius_factor * vt / s_h, viewpoints[0]) if oriented else None
            return src_d, n_s, fpfh(src_d, cfg.feature_radius_factor * vt / s_h, cfg.normal_radius_factor * vt / s_h,
                                    normals=n_s, signed=oriented)
        except InputError as exc:
            log.debug("scale hypothesis %.4g skipped: %s", s_h, exc)
            return None

    # one after the other: made side by side on two threads (run_pair) they took 1.2-1.4x the wall time on
    # this shared 2-core machine (load 3, BENCHMARKS.md); a source too sparse at one scale only skips it
    n_t, f_t = target_features()
    index_t = NeighborIndex(tgt_d)
    tree_t = cKDTree(f_t)  # built once, queried by every scale hypothesis

    # with viewpoints and an unknown scale ~150 candidates get a coarse overlap: measured on subsamples
    # (queried against the full clouds' indexes), it costs a quarter and ranks the same way
    coarse_subsample = oriented and cfg.with_scale
    coarse_t = _every_nth(tgt_d, cfg.coarse_points) if coarse_subsample else tgt_d
    pool: list[Candidate] = []
    report: list[dict] = []
    rng = np.random.default_rng(cfg.seed)

    def evaluate(k: int) -> float | None:
        """Candidates of hypothesis ``k`` into ``pool``; their best min(fitness, coverage) (None: none)."""
        s_h = hyps[k]
        features = source_features(s_h)
        if features is None:
            return None
        src_d, n_s, f_s = features
        if cfg.clique_search == "full":
            si, ti = top_k_both_ways(f_s, f_t, cfg.top_k_matches, tree_t, cfg.num_threads)
            found = full_graph_candidates(src_d[si], tgt_d[ti], s_h, band, eps, cfg)
        else:
            # one pair of feature queries for every matcher of this hypothesis
            nb = feature_neighbours(f_s, f_t, tree_t, cfg.num_threads, back_for_nearest_only=not oriented)
            si, ti = match_features(f_s, f_t, cfg.mutual_filter, cfg.ratio_test, cfg.max_correspondences,
                                    neighbours=nb)
            if len(si) < 100:  # filters too strict for this pair: fall back to plain nearest features
                si, ti = match_features(f_s, f_t, False, 1.0, cfg.max_correspondences, neighbours=nb)
            found = robust_similarity(src_d[si], tgt_d[ti], s_h, band, eps, cfg.with_scale, cfg.clique_seeds)
        if oriented:
            wi, wj = nearest_both_ways(f_s, f_t, tree_t, neighbours=nb if cfg.clique_search != "full" else None,
                                       num_threads=cfg.num_threads)
            # a climbing search visits hypotheses in the data's order: each draws from its own stream
            draws = np.random.default_rng([cfg.seed, k]) if climbing else rng
            found += pair_candidates(src_d[wi], n_s[wi], tgt_d[wj], n_t[wj], s_h, band, eps, vt, cfg, draws)
        index_s = NeighborIndex(src_d)  # every candidate of this hypothesis scores the same source
        coarse_s = _every_nth(src_d, cfg.coarse_points) if coarse_subsample else src_d
        best = None
        for T, inl in found:
            if not tf.is_valid_transform(T):  # a clique of near-duplicate points collapses the scale
                continue
            scale = tf.sim3_decompose(T)[0]
            rep = {"scale_hypothesis": float(s_h), "consensus": int(len(inl)), "scale": float(scale),
                   "matches": int(len(si))}
            report.append(rep)
            if cfg.with_scale and not (s_h / band ** 2 <= scale <= s_h * band ** 2):
                rep["rejected"] = "scale left its hypothesis band"
                continue
            fitness, coverage, rmse = overlap(T, coarse_s, coarse_t, index_t, eps, index_s)
            rep.update(fitness=fitness, coverage=coverage)
            cand = Candidate(T, inl, fitness, coverage, rmse, len(si), float(s_h), band, src_d,
                             float(np.sqrt(fitness * coverage * len(inl))))
            pool.append(cand)
            best = max(best or 0.0, _balanced_overlap(cand))
        return best

    if climbing:
        _climb(evaluate, len(hyps), int(np.argmin(np.abs(np.log(hyps / prior)))), cfg.scale_climb_beyond,
               cfg.scale_climb_clear_ratio, lambda: _decisive(pool, cfg))
    else:
        for k in range(len(hyps)):
            if pool and _decisive(pool, cfg):
                break
            evaluate(k)
    if not pool:
        raise RegistrationError("global registration found no consistent correspondences at any scale")
    pool.sort(key=lambda c: c.key, reverse=True)
    chosen = _to_verify(pool, oriented, eps, cfg)
    tgt_prep = PreparedCloud(tgt_d, k_neighbors=REFINE_NEIGHBOURS, num_threads=cfg.num_threads)
    # the full-graph search's (small-overlap) candidates get narrowing refinements: one wide window drags them off
    narrowing = cfg.clique_search == "full" and not oriented and not cfg.with_scale
    best = verify(chosen, tgt_d, index_t, eps, cfg, viewpoints, oriented, tgt_prep,
                  schedules=cfg.low_overlap_refine_windows if narrowing else None)
    stability = None
    if not oriented and not cfg.with_scale and (cfg.clique_search == "full" or
                                                np.sqrt(best.fitness * best.coverage) < cfg.min_overlap):
        # only where the low-overlap evidence decides: the common, wide-overlap path pays nothing
        home, stability = low_overlap_evidence(best.T, best.candidate.src_d, tgt_prep, index_t, eps, vt, cfg)
        fitness, coverage, rmse = overlap(home, best.candidate.src_d, tgt_d, index_t, eps)
        best = replace(best, T=home, fitness=fitness, coverage=coverage, rmse=rmse)
    constraint = overlap_constraint(best.T, best.candidate.src_d, index_t, tgt_prep.normals, eps)
    # with viewpoints and an unknown scale a sliver of overlap can hold a neighbouring hypothesis' scale
    rescaled = (scale_change(best.T, best.candidate.src_d, tgt_prep, index_t, eps, cfg.global_scale_probe)
                if oriented and cfg.with_scale else None)
    # back to the original frames: p_t = ct + T_c (p_s - cs)
    T = tf.translation_matrix(ct) @ best.T @ tf.translation_matrix(-cs)
    scale = tf.sim3_decompose(T)[0]
    evidence = GlobalEvidence(consensus=len(best.candidate.inliers), fitness=best.fitness, coverage=best.coverage,
                              free_space_violation=best.free_space_violation, score=best.score, scale=scale,
                              ambiguity=best.ambiguity, oriented=oriented, rmse_voxels=best.rmse / vt,
                              constraint=constraint, full_graph=cfg.clique_search == "full",
                              stability_deg=None if stability is None else stability.rotation_deg,
                              stability_voxels=None if stability is None else stability.translation_voxels,
                              rival_scale_ratio=best.rival_scale_ratio, scale_change=rescaled)
    failure = first_failure(GLOBAL_CHECKS, evidence, cfg)
    if failure is None and stability is not None:
        T_c = polish_low_overlap(best.T, src_c, tgt_c, eps, vt, cfg)
        T = tf.translation_matrix(ct) @ T_c @ tf.translation_matrix(-cs)
    return GlobalResult(
        T_target_source=T, scale=scale, consensus=evidence.consensus, num_correspondences=int(best.candidate.matches),
        fitness=best.fitness, coverage=best.coverage, inlier_rmse=best.rmse, trustworthy=failure is None,
        ambiguity=best.ambiguity, free_space_violation=best.free_space_violation,
        reason=failure or "consensus and overlap above thresholds", time_s=time.perf_counter() - t0,
        voxel_size_target=float(vt), scale_hypotheses=report,
        low_overlap=failure is None and not oriented and np.sqrt(best.fitness * best.coverage) < cfg.min_overlap,
    )
