"""Fine registration: point-to-point, point-to-plane, plane-to-plane (symmetric), GICP and FGICP.

Two levels, as in small_gicp: :func:`register` takes raw clouds (or :class:`PreparedCloud` s) and does
everything; :func:`align` takes prepared clouds and only iterates. Each method is one factor
(factors.py) whose compiled ``linearize`` gives the Gauss-Newton system; the loop here takes steps,
stops on small increments and estimates the covariance. Point-to-point takes the closed-form Umeyama
step and, since that fixed-point iteration crawls on partial overlap, Anderson acceleration
(anderson.py). Everything runs on centred clouds so large projected coordinates keep precision.
"""

from __future__ import annotations

import logging
import time
from dataclasses import replace

import numpy as np

from mapfuse.core import transforms as tf
from mapfuse.core.choices import REGISTRATION_METHODS
from mapfuse.core.cloud import PointCloud, as_points
from mapfuse.core.errors import DegenerateGeometryError, InputError, RegistrationError
from mapfuse.geometry.compiled import point_bounds
from mapfuse.geometry.neighbors import mean_spacing
from mapfuse.geometry.voxel import AUTO_VOXEL_MAX_POINTS, auto_voxel, voxel_downsample  # noqa: F401 (public here since v1)
from mapfuse.registration.anderson import AndersonAccelerator
from mapfuse.registration.config import FineConfig
from mapfuse.registration.factors import FACTORS, Factor, FactorSettings, make_factor
from mapfuse.registration.pool import run_pair
from mapfuse.registration.prepared import PreparedCloud
from mapfuse.registration.result import RegistrationResult, covariance_about

log = logging.getLogger(__name__)

METHODS = REGISTRATION_METHODS
if set(METHODS) != set(FACTORS):  # one list of names for the CLI and the factors behind them
    raise ImportError(f"registration methods {METHODS} differ from the factors {tuple(FACTORS)}")
# the plane covariances (FGICP's, GICP's "plane") are small_gicp's; k = 10 is its neighbourhood for them:
# over random voxel-grid phases their errors are small_gicp's on every bench pair, at k = 15-20 the LiDAR
# rotation error triples; GICP's "normalised" covariances and the normal-based methods keep 20
# (BENCHMARKS.md, issue 10, fourth round)
PLANE_COVARIANCE_NEIGHBOURS = 10
DEFAULT_NEIGHBOURS_OTHER = 20
# the derived stops (rad, voxels): 0.057 deg / a hundredth of a voxel move the Gauss-Newton methods'
# poses <= 0.02 deg from the tighter stop's, below what any reference resolves (small_gicp stops at
# 0.1 deg / 1 mm, half a bunny voxel), one linearisation fewer (BENCHMARKS.md, issue 10); p2p's
# fixed-point steps shrink slowly, so a loose stop ends it short of the minimum: it keeps 1e-4 / 1e-3
STOP_TOLERANCES = {"p2p": (1e-4, 1e-3)}
STOP_TOLERANCES_OTHER = (1e-3, 1e-2)
# with scale, the pose steps get small while the scale still creeps, so the pipeline's scale probe
# (refinements from 3 % above and below must agree within 1 %) needs the tight stop: the looser one left a
# real urban tile's probes 2.1 % apart (tests/jobs/test_output_sets.py)
STOP_TOLERANCES_SIM3 = (1e-4, 1e-3)
DEFAULT_MAX_ITERATIONS = 50  # FineConfig.max_iterations None: 50, extended while the cost still falls
# a pose scale this close to 1 sizes the source's voxels as 1 does (a 1e-6 change of a voxel moves no sample
# that matters, while an incommensurate lattice reassigns every voxel face's points)
RIGID_SCALE_TOLERANCE = 1e-6


def stop_tolerances(cfg: FineConfig, resolution: float) -> tuple[float, float]:
    """(rotation [rad], translation) increments below which the iteration stops: configured, else derived."""
    rot, trans = STOP_TOLERANCES_SIM3 if cfg.with_scale else STOP_TOLERANCES.get(cfg.method, STOP_TOLERANCES_OTHER)
    return (cfg.rotation_tolerance_rad or rot), (cfg.translation_tolerance or trans * resolution)


def gicp_covariance_for(cfg: FineConfig) -> str:
    """GICP's covariance model: the configured one, else plane when rigid and normalised with a scale: in
    Sim(3) the planes' free in-plane motion leaves a flat scene's scale to drift (georef of the mvk-thin
    tile: scale 0.12 instead of 0.9995)."""
    return cfg.gicp_covariance or ("normalised" if cfg.with_scale else "plane")


def neighbours_for(cfg: FineConfig) -> int:
    """k of the normals / covariances: the configured one, else the method's default."""
    if cfg.k_neighbors is not None:
        return cfg.k_neighbors
    if cfg.method == "fgicp" or (cfg.method == "gicp" and gicp_covariance_for(cfg) == "plane"):
        return PLANE_COVARIANCE_NEIGHBOURS
    return DEFAULT_NEIGHBOURS_OTHER


def pose_step(T_new, T_old) -> tuple[float, float]:
    """(rotation angle, translation length) of T_new T_old^-1; the angle from atan2 of the rotation's
    skew part and trace (precise for small angles, and cheaper than a rotation-vector conversion)."""
    D = T_new @ tf.invert(T_old)
    R = D[:3, :3] / np.cbrt(np.linalg.det(D[:3, :3]))
    sin2 = np.sqrt((R[2, 1] - R[1, 2]) ** 2 + (R[0, 2] - R[2, 0]) ** 2 + (R[1, 0] - R[0, 1]) ** 2)
    angle = np.arctan2(0.5 * sin2, 0.5 * (R[0, 0] + R[1, 1] + R[2, 2] - 1.0))
    return float(angle), float(np.linalg.norm(D[:3, 3]))


def _constraint_analysis(src_q: np.ndarray, tgt_normals: np.ndarray, length: float, ratio: float,
                         with_scale: bool = False):
    """Eigen-analysis of the point-to-plane information of the matched pairs (rotation scaled by length,
    log-scale by length too when the scale is estimated).

    Directions whose eigenvalue falls below ``ratio`` x the largest are not constrained by the geometry
    (a plane leaves in-plane translation and rotation about its normal free; a line more; with a scale,
    a plane also trades scale against translation along its normal).
    """
    Jw = np.cross(src_q, tgt_normals) / length
    cols = [Jw, tgt_normals]
    if with_scale:
        cols.append((np.einsum("ij,ij->i", src_q, tgt_normals) / length)[:, None])
    J = np.hstack(cols)
    H = J.T @ J
    w, v = np.linalg.eigh(H)
    free = w < ratio * max(w[-1], 1e-300)
    return w, [v[:, i].tolist() for i in np.nonzero(free)[0]]


def _voxel_scale(T: np.ndarray) -> float:
    """The scale that sizes the source's voxels. A rigid pose read from text is orthonormal only to its
    digits (the LiDAR pair's reference: scale 1 - 3e-7); that must not reach the voxel, or the source's
    world lattice (``voxel_anchor: lattice``) becomes incommensurate with the target's and with a projected
    frame's offset (another answer in UTM coordinates), and the source is downsampled again at every level."""
    s = tf.sim3_decompose(T)[0]
    return 1.0 if abs(s - 1.0) <= RIGID_SCALE_TOLERANCE else s


def _warm(pc: PreparedCloud, cfg: FineConfig, is_target: bool) -> PreparedCloud:
    """Compute now what the method will read (tree, normals, covariances), so that preparing the source
    and the target on two threads does all of their work in parallel."""
    if cfg.pyramid_levels not in (None, 1) or len(pc) < max(cfg.k_neighbors, 3):
        return pc  # coarser levels come first (prepared from the raw points); too small: the level check says so
    if is_target:
        pc.tree
        pc.normals  # the constraint analysis reads the target's normals
    if cfg.method == "gicp" and cfg.gicp_covariance == "normalised":
        pc.gicp_covariances(cfg.gicp_min_eigen_ratio)
    elif cfg.method == "gicp":
        pc.fgicp_covariances(cfg.gicp_min_eigen_ratio)
    elif cfg.method == "fgicp":
        pc.fgicp_covariances(cfg.fgicp_epsilon)
    elif cfg.method == "plane2plane":
        pc.normals
    return pc


def _check_cloud(name: str, pts: np.ndarray) -> None:
    if not np.all(np.isfinite(pts)):
        raise InputError(f"{name} cloud contains NaN/inf points; drop them first")
    if len(pts) < 3:
        raise InputError(f"{name} cloud has {len(pts)} points; registration needs at least 3")


def _improving(energies: list[float], window: int, tolerance: float) -> bool:
    """The truncated cost fell by more than ``tolerance`` (relative) over the last ``window`` iterations."""
    if len(energies) <= window:
        return True
    before = energies[-window - 1]
    return before - min(energies[-window:]) > tolerance * max(before, 1e-300)


def _iterate(factor: Factor, T: np.ndarray, cfg: FineConfig, rot_tol: float, trans_tol: float, scale0: float,
             lvl_dist: float):
    """Steps from T until the increment is below tolerance; returns (T, iterations, converged, stopped_improving).

    At ``max_iterations`` (not given: DEFAULT_MAX_ITERATIONS) a cost still falling gets more,
    ``improving_window`` at a time up to ``extra_iterations_while_improving`` (only when not given); an iteration stopped with a flat cost returns the lowest-cost pose
    seen (Anderson-accelerated p2p oscillates about its minimum by more than the stop tolerance)."""
    need = max(cfg.min_correspondences, factor.dof)
    accel = AndersonAccelerator(cfg.anderson_memory) if factor.name == "p2p" and cfg.anderson_memory > 0 else None
    limit = cfg.max_iterations or DEFAULT_MAX_ITERATIONS
    cap = limit + (cfg.extra_iterations_while_improving if cfg.max_iterations is None else 0)
    energies: list[float] = []
    best_energy, best_T = np.inf, T
    it = 0
    while True:
        it += 1
        T_new = factor.step(T)
        m = int(factor.valid.sum())
        if m < need:
            raise RegistrationError(
                f"only {m} correspondences within {lvl_dist:.4g} (need {cfg.min_correspondences}); "
                "the initial guess is too far off or the clouds do not overlap")
        if not np.all(np.isfinite(T_new)):
            raise RegistrationError("the solve produced a non-finite transform")
        if factor.dof == 7 and not 1e-6 < tf.sim3_decompose(T_new)[0] / scale0 < 1e6:
            raise RegistrationError("the scale estimate diverged (the clouds barely overlap?)")
        # the truncated cost at T, from the search the step just made
        energy = float(np.minimum(factor.d2, lvl_dist ** 2).mean())
        energies.append(energy)
        if energy < best_energy:
            best_energy, best_T = energy, T
        drot, dtrans = pose_step(T_new, T)
        if drot < rot_tol and dtrans < trans_tol:
            return T_new, it, True, False
        if it >= limit:
            if limit < cap and _improving(energies, cfg.improving_window, cfg.improving_tolerance):
                limit = min(limit + cfg.improving_window, cap)
            else:
                break
        if accel is not None:  # the cost at T accepts or rejects the last jump
            T_new = accel.next(T, T_new, energy)
        T = T_new
    # only the default limit (max_iterations None) ends on the lowest-cost pose: a limit the caller gives returns
    # the last pose as before (the 3D loop checks' thresholds were measured on it: with the lowest-cost pose one
    # hku2 loop ends 5.1 deg off and is accepted)
    if cfg.max_iterations is None and not _improving(energies, cfg.improving_window, cfg.improving_tolerance):
        return best_T, it, False, True
    return T_new, it, False, False


def register(source: PointCloud | np.ndarray | PreparedCloud, target: PointCloud | np.ndarray | PreparedCloud,
             method: str | None = None, init: np.ndarray | None = None, config: FineConfig | None = None,
             **overrides) -> RegistrationResult:
    """Estimate T_target_source from ``init`` (identity by default).

    Either cloud may be a :class:`PreparedCloud` (tree and surface reused; no downsampling beyond what it
    was prepared with, coarser pyramid levels are cached in it). Raises RegistrationError when too few
    correspondences remain; degenerate directions are listed in the result for the caller to judge.
    """
    cfg = replace(config or FineConfig(), **overrides)
    if method is not None:
        cfg = replace(cfg, method=method)
    if cfg.k_neighbors is None:
        cfg = replace(cfg, k_neighbors=neighbours_for(cfg))
    if cfg.gicp_covariance is None:
        cfg = replace(cfg, gicp_covariance=gicp_covariance_for(cfg))
    kernel = cfg.kernel or "none"
    pyramid_levels = cfg.pyramid_levels or 1
    t0 = time.perf_counter()
    init = np.eye(4) if init is None else np.asarray(init, float)
    if not tf.is_valid_transform(init):
        raise InputError("initial guess is not a valid 4x4 SE(3)/Sim(3) transform")
    init_scale = tf.sim3_decompose(init)[0]
    if not cfg.with_scale and abs(init_scale - 1.0) > 1e-9:
        log.info("initial guess carries a scale; it is kept fixed (with_scale is off)")
    if not isinstance(source, PreparedCloud):
        _check_cloud("source", as_points(source))
    if not isinstance(target, PreparedCloud):
        _check_cloud("target", as_points(target))

    if isinstance(target, PreparedCloud):
        voxel = target.voxel_size if cfg.voxel_size is None else cfg.voxel_size
        resolution = voxel if voxel > 0 else target.spacing
    else:
        tgt_pts = as_points(target)
        voxel = cfg.voxel_size if cfg.voxel_size is not None else auto_voxel(tgt_pts - tgt_pts.mean(axis=0))
        resolution = voxel if voxel > 0 else mean_spacing(tgt_pts)
    max_dist = cfg.max_correspondence_distance or 4.0 * resolution
    levels = [voxel * 2 ** k for k in reversed(range(pyramid_levels))] if voxel > 0 else [0.0]
    if voxel == 0 and pyramid_levels > 1:
        levels = [resolution * 2 ** k for k in reversed(range(pyramid_levels))]
        levels[-1] = 0.0
    # raw clouds are prepared at the finest level (both at once on two threads); a pyramid level
    # downsamples the prepared cloud
    def make_source():
        if isinstance(source, PreparedCloud):
            return source
        return _warm(PreparedCloud.prepare(
            as_points(source), levels[-1] / _voxel_scale(init), anchor=cfg.voxel_anchor, k_neighbors=cfg.k_neighbors,
            normal_radius=cfg.normal_radius, viewpoint=cfg.source_viewpoint, num_threads=cfg.num_threads),
            cfg, is_target=False)

    def make_target():
        if isinstance(target, PreparedCloud):
            return target
        return _warm(PreparedCloud.prepare(
            as_points(target), levels[-1], anchor=cfg.voxel_anchor, k_neighbors=cfg.k_neighbors, normal_radius=cfg.normal_radius,
            viewpoint=cfg.target_viewpoint, num_threads=cfg.num_threads), cfg, is_target=True)

    both_raw = not isinstance(source, PreparedCloud) and not isinstance(target, PreparedCloud)
    src_base, tgt_base = run_pair(make_source, make_target, cfg.num_threads if both_raw else 1)
    # centred frames: T_c = Tr(-o_t) T Tr(o_s), the same offsets at every level (levels are re-centred)
    T_w = init.copy()
    rot_tol, trans_tol = stop_tolerances(cfg, resolution)
    scale0 = tf.sim3_decompose(init)[0]
    total_iters = 0
    converged = False
    for lvl, v in enumerate(levels):
        factor_l = (v / levels[-1]) if levels[-1] > 0 else 2 ** (len(levels) - 1 - lvl)
        # the voxel is in target units; the source may be in other units (a monocular map)
        src_l = src_base.level(v / _voxel_scale(T_w)) if v > 0 else src_base
        tgt_l = tgt_base.level(v) if v > 0 else tgt_base
        need = cfg.k_neighbors if cfg.method != "p2p" else 1
        for name, pc in (("source", src_l), ("target", tgt_l)):
            if len(pc) < max(need, 3):
                raise InputError(f"{name} cloud has {len(pc)} points after voxel {v:g}; "
                                 f"{cfg.method} needs at least {max(need, 3)} (k_neighbors)")
        lvl_dist = max_dist * factor_l
        settings = FactorSettings(max_distance=lvl_dist, with_scale=cfg.with_scale, kernel=kernel,
                                  kernel_scale=(cfg.kernel_scale or resolution) * factor_l,
                                  gicp_min_eigen_ratio=cfg.gicp_min_eigen_ratio, fgicp_epsilon=cfg.fgicp_epsilon,
                                  gicp_covariance=cfg.gicp_covariance, num_threads=cfg.num_threads)
        factor = make_factor(cfg.method, src_l, tgt_l, settings)
        T_c = tf.translation_matrix(-tgt_l.offset) @ T_w @ tf.translation_matrix(src_l.offset)
        T_c, iters, converged, stalled = _iterate(factor, T_c, cfg, rot_tol, trans_tol, scale0, lvl_dist)
        total_iters += iters
        T_w = tf.translation_matrix(tgt_l.offset) @ T_c @ tf.translation_matrix(-src_l.offset)
    if converged:
        reason = "increment below tolerance"
    elif stalled:
        reason = (f"stopped improving: the cost fell less than {cfg.improving_tolerance:g} (relative) over the last "
                  f"{cfg.improving_window} of {iters} iterations; the lowest-cost pose is returned")
    else:
        reason = "max iterations reached"

    # final statistics on the finest level, in its centred frame; once converged the last search's
    # correspondences (one step below tolerance away) are kept instead of searching again
    H, chi2, nres = factor.information(T_c, search=not converged)
    m = int(factor.valid.sum())
    if m < max(cfg.min_correspondences, factor.dof):
        raise RegistrationError(f"only {m} correspondences remain after convergence; the result is not supported by data")
    ok = factor.valid
    sigma2 = chi2 / max(nres - factor.dof, 1)
    try:
        cov_c = np.linalg.inv(H) * sigma2
    except np.linalg.LinAlgError:
        cov_c = np.linalg.pinv(H) * sigma2
    # reported about the source centroid (in the target frame), where a rotation uncertainty does not
    # turn into a translation one through the lever arm to a far-away origin
    centroid = tf.apply(T_w, src_l.offset[None])[0]
    cov = covariance_about(cov_c, tgt_l.offset, centroid)
    q = tf.apply(T_c, src_l.points)
    lo, hi = point_bounds(tgt_l.points)
    length = max(np.linalg.norm(hi - lo) / 2.0, 1e-12)
    eigvals, free = _constraint_analysis(q[ok], tgt_l.normals[factor.idx[ok]], length, cfg.degeneracy_ratio,
                                         with_scale=factor.dof == 7)
    if free:
        reason = f"{reason}; geometry leaves {len(free)} direction(s) unconstrained"
    return RegistrationResult(
        T_target_source=T_w,
        method=cfg.method,
        scale=tf.sim3_decompose(T_w)[0],
        fitness=m / len(src_l),
        inlier_rmse=float(np.sqrt(factor.d2[ok].mean())),
        num_correspondences=m,
        iterations=total_iters,
        converged=converged,
        reason=reason,
        stopped_improving=bool(stalled and not converged),
        time_s=time.perf_counter() - t0,
        covariance=cov,
        covariance_order=["rx", "ry", "rz", "tx", "ty", "tz"] + (["log_scale"] if factor.dof == 7 else []),
        degenerate_directions=free,
        constraint_eigenvalues=eigvals.tolist(),
        voxel_size=float(voxel),
        max_correspondence_distance=float(max_dist),
        covariance_point=centroid,
    )


def require_well_constrained(result: RegistrationResult) -> RegistrationResult:
    """Raise DegenerateGeometryError when the result leaves directions free (for strict callers)."""
    if result.degenerate:
        dirs = "; ".join("[" + ", ".join(f"{x:+.2f}" for x in d) + "]" for d in result.degenerate_directions)
        raise DegenerateGeometryError(
            f"geometry does not constrain {len(result.degenerate_directions)} direction(s) "
            f"(rx ry rz tx ty tz): {dirs}")
    return result
