"""The reference frame of an evaluation found from the maps, not the trajectories: the estimate's map registered
to the reference map, as the panoramic-camera thesis evaluates (an alignment fitted to the trajectories
themselves absorbs part of their error and flatters them).

The trajectory alignment is only the start: GICP then moves the estimate's map onto the reference map, and the
trajectory is carried by that transform. A registration that does not converge or leaves too little of the
estimate's map on the reference is refused (RegistrationError), never reported as an alignment.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from mapfuse.core import transforms as tf
from mapfuse.core.cloud import PointCloud
from mapfuse.core.errors import RegistrationError
from mapfuse.core.typed_config import Fraction, Int, Pos, typed_config
from mapfuse.registration.config import FineConfig
from mapfuse.registration.fine import register
from mapfuse.registration.global_search import default_voxel


@typed_config
class MapAlignmentConfig:
    # None: half the global stage's voxel rule (RMS radius / 60), as the coarse-to-fine pipeline refines; on hku2's
    # 58 m keyframe map (0.31 m) 4.6 s, and 0.1 m moves the result by 1.1 cm ATE for 8x the time
    voxel_size: Pos | None = None
    max_correspondence_factor: Pos = 2.0  # x voxel
    pyramid_levels: Int = 1  # the start is the trajectory alignment, already within a voxel or two
    # share of the estimate's map within the correspondence distance of the reference map: an estimate whose map
    # mostly lies elsewhere has no common frame to measure in (hku2's FAST-LIO2 odometry map: 1.00)
    min_fitness: Fraction = 0.5


@dataclass
class MapAlignment:
    """T_reference_estimate from the maps, and how far it is from the trajectory-fitted start."""

    T_reference_estimate: np.ndarray
    fitness: float
    inlier_rmse: float
    voxel_size: float
    iterations: int
    from_trajectory_alignment: dict  # rotation / translation between this and the trajectory-fitted alignment

    def to_dict(self) -> dict:
        d = asdict(self)
        d["T_reference_estimate"] = self.T_reference_estimate.tolist()
        return d


def align_maps(reference: PointCloud | np.ndarray, estimate: PointCloud | np.ndarray, init: np.ndarray,
               config: MapAlignmentConfig | None = None) -> MapAlignment:
    """Register the estimate's map to the reference map from ``init`` (the trajectory alignment, T_ref_est)."""
    cfg = config or MapAlignmentConfig()
    ref = reference.points if isinstance(reference, PointCloud) else np.asarray(reference, float)
    est = estimate.points if isinstance(estimate, PointCloud) else np.asarray(estimate, float)
    voxel = cfg.voxel_size or default_voxel(ref) / 2.0
    fine = FineConfig(method="gicp", voxel_size=voxel, pyramid_levels=cfg.pyramid_levels,
                      max_correspondence_distance=cfg.max_correspondence_factor * voxel)
    res = register(est, ref, init=init, config=fine)
    if not res.converged:
        raise RegistrationError(f"map alignment: the estimate's map did not settle on the reference map ({res.reason})")
    if res.fitness < cfg.min_fitness:
        raise RegistrationError(f"map alignment: only {res.fitness:.0%} of the estimate's map lies on the reference "
                                f"map (at least {cfg.min_fitness:.0%} needed); the maps share too little to align")
    return MapAlignment(res.T_target_source, float(res.fitness), float(res.inlier_rmse), float(voxel),
                        int(res.iterations), tf.transform_errors(res.T_target_source, np.asarray(init, float)))
