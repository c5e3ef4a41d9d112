"""Global registration, step 2: refine the leading candidates and pick the one the data fits best.

Coarse consensus cannot separate look-alike poses; a short point-to-plane ICP per candidate, scored at
a tight threshold (and against free space when sensors are known), can. A clearly different pose that
scores almost as well makes the answer ambiguous. All refinements share one prepared target.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mapfuse.core import transforms as tf
from mapfuse.core.errors import MapfuseError
from mapfuse.geometry.neighbors import NeighborIndex
from mapfuse.registration.candidates import Candidate, distinct_poses, overlap
from mapfuse.registration.fine import register
from mapfuse.registration.pool import resolve_threads, run_jobs
from mapfuse.registration.prepared import PreparedCloud
from mapfuse.registration.trust import probed_scale_change
from mapfuse.registration.visibility import alignment_violation, observed

REFINE_NEIGHBOURS = 10  # normals of the short verification refinements (coarse clouds)


@dataclass
class Verdict:
    """A refined candidate with its score."""

    plausible: bool  # does not contradict what a sensor saw as empty space
    score: float
    key: float  # the candidate's coarse ranking, the tie-breaker
    T: np.ndarray  # refined
    candidate: Candidate
    violation: float | None
    windows: tuple | None = None  # the narrowing refinement's windows that made T (None: the default one)

    def rank(self) -> tuple:
        return (self.plausible, self.score, self.key)


@dataclass
class Verified:
    """The chosen pose with the evidence the trust checks read."""

    T: np.ndarray
    candidate: Candidate
    fitness: float
    coverage: float
    rmse: float
    ambiguity: float  # best distinct plausible rival's score / the winner's
    free_space_violation: float | None
    score: float | None  # None: no candidate could be refined
    windows: tuple | None = None  # the winner's narrowing refinement windows (None: the default refinement)
    # the best distinct plausible rival's scale / the winner's (None: no rival): near-equal scores at clearly
    # different scales leave the scale undecided
    rival_scale_ratio: float | None = None


def refine_wide(src_d, tgt_d, T0, eps, with_scale):
    """Short point-to-plane ICP in a window of 2 eps, with the scale when asked for."""
    kw = {"voxel_size": 0.0, "max_correspondence_distance": 2 * eps, "max_iterations": 15,
          "k_neighbors": REFINE_NEIGHBOURS}
    r = register(src_d, tgt_d, "p2plane", init=T0, with_scale=with_scale, **kw)
    if with_scale and abs(r.scale / tf.sim3_decompose(T0)[0] - 1.0) > 0.15:
        # a scale that runs away during refinement lets the source shrink into whatever it overlaps
        # (near-flat terrain does this); score such a candidate rigidly at its own scale instead
        r = register(src_d, tgt_d, "p2plane", init=T0, with_scale=False, **kw)
    return r


def refine_narrowing(src_d, tgt_d, T0, eps, windows):
    """Rigid point-to-plane ICP in windows narrowing over ``windows`` (multiples of eps). A small overlap
    without sensor positions: in one wide window the points beside the overlap drag the pose off (scanner
    crops 21 m apart: a clique 1 deg from the truth refined to 8 deg at 2 eps, kept within 1 deg narrowing
    to eps / 2); a window narrow from the start cannot pull a start a few voxels off back in."""
    kw = {"voxel_size": 0.0, "max_iterations": 15, "k_neighbors": REFINE_NEIGHBOURS}
    r = None
    for w in windows:
        r = register(src_d, tgt_d, "p2plane", init=T0 if r is None else r.T_target_source, with_scale=False,
                     max_correspondence_distance=w * eps, **kw)
    return r


def refine_tight(src_d, tgt_d, T0, eps, with_scale):
    """Short point-to-plane ICP, wide and rigid first, then narrower windows that may adjust the scale.

    For low overlap (with viewpoints): points beyond a small overlap drag the pose off the truth in a
    wide window (top2 -> bun000: 2.9 deg off at 2 eps, 0.4 deg at eps / 2), and on a sliver of overlap
    the scale would absorb the misalignment if it moved before the rigid pose settled."""
    kw = {"voxel_size": 0.0, "max_iterations": 15, "k_neighbors": REFINE_NEIGHBOURS}
    r = register(src_d, tgt_d, "p2plane", init=T0, with_scale=False, max_correspondence_distance=2 * eps, **kw)
    T_rigid = r.T_target_source
    if with_scale:
        for f in (1.0, 0.5):
            r = register(src_d, tgt_d, "p2plane", init=r.T_target_source, with_scale=True,
                         max_correspondence_distance=f * eps, **kw)
        if abs(r.scale / tf.sim3_decompose(T0)[0] - 1.0) <= 0.15:
            return r
    return register(src_d, tgt_d, "p2plane", init=T_rigid, with_scale=False, max_correspondence_distance=0.5 * eps, **kw)


def _map_in_order(fn, jobs: list, num_threads: int, warm) -> list:
    """``[fn(j) for j in jobs]``, on two threads when ``num_threads`` allows: the screening refinements
    are independent and their compiled kernels release the GIL. Everything they read lazily (the target's
    tree, normals and spacing, each source's aids) is made first, so the threads only read."""
    if resolve_threads(num_threads) < 2 or len(jobs) < 2:
        return [fn(j) for j in jobs]
    tgt_fit, pool, source_aids = warm
    _ = (tgt_fit.tree, tgt_fit.normals, tgt_fit.spacing)
    for cand in pool:
        source_aids(cand.src_d)
    return run_jobs(fn, jobs, num_threads)


def verify(pool: list[Candidate], tgt_d, index_t, eps, cfg, viewpoints, oriented: bool = False,
           tgt_prep: PreparedCloud | None = None, schedules: tuple | None = None) -> Verified:
    """Refine the leading candidates with a short point-to-plane ICP and keep the one the data fits best
    at a tight threshold: coarse consensus alone cannot separate look-alike poses. When a clearly
    different pose fits almost as well, the answer is ambiguous and says so (``ambiguity`` near 1).
    With viewpoints, candidates that contradict what a sensor saw as empty space rank last and are no
    rivals: a pose that the observations rule out is not an alternative. With both viewpoints
    (``oriented``) the refinement closes its window and the score subtracts the contradictions, since
    the overlaps compared there can be small. ``schedules``: rigid narrowing refinements (refine_narrowing's
    windows), each candidate judged once per schedule, instead of the default refinement."""
    # one prepared target (tree, normals) for every refinement below instead of one per call
    tgt_fit = tgt_prep if tgt_prep is not None else PreparedCloud(tgt_d, k_neighbors=REFINE_NEIGHBOURS)
    # what stays the same across candidates is made once: the target's range image, and per source
    # cloud (one per scale hypothesis) its index and range image
    target_image = observed(tgt_d, viewpoints[1]) if viewpoints[1] is not None else None
    per_source: dict[int, tuple] = {}

    def source_aids(src_d):
        if id(src_d) not in per_source:
            per_source[id(src_d)] = (src_d, NeighborIndex(src_d),
                                     observed(src_d, viewpoints[0]) if viewpoints[0] is not None else None)
        return per_source[id(src_d)][1:]

    def judge(cand, T0, src_fit, windows=None):
        if windows is not None:
            r = refine_narrowing(src_fit, tgt_fit, T0, eps, windows)
        else:
            r = (refine_tight if oriented else refine_wide)(src_fit, tgt_fit, T0, eps, cfg.with_scale)
        index_s, source_image = source_aids(cand.src_d)
        fitness, coverage, _ = overlap(r.T_target_source, cand.src_d, tgt_d, index_t, eps / 3.0, index_s)
        viol = alignment_violation(r.T_target_source, cand.src_d, tgt_d, *viewpoints, tolerance=eps,
                                   source_image=source_image, target_image=target_image)
        plausible = viol is None or viol <= cfg.max_free_space_violation
        if oriented:
            # min, not the geometric mean: shrinking the source raises its fitness but never the coverage
            score = min(fitness, coverage) - cfg.free_space_weight * viol
        else:
            score = np.sqrt(fitness * coverage)
        return Verdict(plausible, float(score), cand.key, r.T_target_source, cand, viol, windows)

    def judged(job):
        cand, src_fit, windows, T0 = job
        try:
            return judge(cand, T0, src_fit, windows)
        except MapfuseError:  # a candidate that cannot be refined is simply not chosen
            return None

    jobs = []
    rng = np.random.default_rng(cfg.seed)
    for cand in pool:
        src_fit = cand.src_d
        if oriented and len(src_fit) > cfg.screen_points:
            # many candidates with viewpoints: screened on a subsample, the best few refined in full below
            src_fit = src_fit[rng.choice(len(src_fit), cfg.screen_points, replace=False)]
        jobs += [(cand, src_fit, windows, cand.T) for windows in schedules or (None,)]
    refined = [v for v in _map_in_order(judged, jobs, cfg.num_threads, warm=(tgt_fit, pool, source_aids)) if v is not None]
    if oriented:
        refined.sort(key=Verdict.rank, reverse=True)
        # refined in full: the best few distinct poses (candidates often converge to one pose while
        # screened), and none screened far below the leader: it can neither win nor make it ambiguous
        lead = refined[0].score if refined and refined[0].plausible and refined[0].score > 0 else None
        worth: list[Verdict] = []
        for x in refined:
            if len(worth) == cfg.verify_candidates or (
                    lead is not None and not (x.plausible and x.score >= cfg.full_refine_ratio * lead)):
                break
            if all(distinct_poses(x.T, w.T, eps) for w in worth):
                worth.append(x)
        full = [v for v in _map_in_order(judged, [(x.candidate, x.candidate.src_d, None, x.T) for x in worth],
                                         cfg.num_threads, warm=(tgt_fit, pool, source_aids)) if v is not None]
        refined = full + [x for x in refined if all(x is not w for w in worth)]
    if not refined:
        c = pool[0]
        return Verified(c.T, c, c.fitness, c.coverage, c.rmse, 0.0,
                        alignment_violation(c.T, c.src_d, tgt_d, *viewpoints, tolerance=eps), None)
    refined.sort(key=Verdict.rank, reverse=True)
    top = refined[0]
    rivals = [x for x in refined[1:] if x.plausible and distinct_poses(x.T, top.T, eps)]
    ambiguity = float(max(rivals[0].score, 0.0) / top.score) if rivals and top.score > 0 else 0.0
    rival_scale_ratio = (float(tf.sim3_decompose(rivals[0].T)[0] / tf.sim3_decompose(top.T)[0]) if rivals else None)
    fitness, coverage, rmse = overlap(top.T, top.candidate.src_d, tgt_d, index_t, eps, source_aids(top.candidate.src_d)[0])
    return Verified(top.T, top.candidate, fitness, coverage, rmse, ambiguity, top.violation, top.score, top.windows,
                    rival_scale_ratio)


def overlap_constraint(T: np.ndarray, src_d: np.ndarray, index_t: NeighborIndex, target_normals: np.ndarray,
                       eps: float) -> float:
    """How well the overlapping points pin the pose down: the smallest / largest eigenvalue of the
    point-to-plane information matrix of the source points within ``eps`` of the target (rotation rows
    scaled by the overlap's RMS radius, so the number has no unit). ~0: the overlap is one plane or two
    (a floor and a wall), along which a wrong pose slides with every point still on a surface."""
    moved = tf.apply(T, src_d)
    j, d2 = index_t.nearest(moved)
    near = d2 <= eps * eps
    if near.sum() < 6:
        return 0.0
    p, n = moved[near], target_normals[j[near]]
    c = p - p.mean(axis=0)
    rho = max(float(np.sqrt(np.mean(np.sum(c * c, axis=1)))), 1e-12)
    J = np.hstack([np.cross(c, n) / rho, n])
    ev = np.linalg.eigvalsh(J.T @ J / len(J))
    return float(max(ev[0], 0.0) / max(ev[-1], 1e-300))


def overlapping(T: np.ndarray, src_d: np.ndarray, index_t: NeighborIndex, eps: float) -> tuple[np.ndarray, np.ndarray]:
    """(the source moved by T, which of its points lie within ``eps`` of the target)."""
    moved = tf.apply(T, src_d)
    _, d2 = index_t.nearest(moved)
    return moved, d2 <= eps * eps


def scale_change(T: np.ndarray, src_d: np.ndarray, tgt_prep: PreparedCloud, index_t: NeighborIndex, eps: float,
                 probe: float) -> float:
    """How far refinements with a free scale, started ``probe`` above and below the answer's scale (about the
    overlap's centre, which stays put), end from the answer's scale (relative; inf: one could not be refined).
    A true similarity pins its scale down; on a sliver of overlap a neighbouring scale hypothesis' answer sits
    on a cost that is nearly flat along the scale, and the refinement drifts (BENCHMARKS.md, sim3trust)."""
    near = overlapping(T, src_d, index_t, eps)[1]
    centre = src_d[near].mean(axis=0) if near.any() else src_d.mean(axis=0)
    kw = {"voxel_size": 0.0, "max_iterations": 15, "k_neighbors": REFINE_NEIGHBOURS, "with_scale": True,
          "max_correspondence_distance": eps}
    try:
        return float(probed_scale_change(T, centre, probe,
                                         lambda start: register(src_d, tgt_prep, "p2plane", init=start, **kw)))
    except MapfuseError:
        return float("inf")

