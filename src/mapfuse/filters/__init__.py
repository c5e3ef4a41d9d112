"""Point cloud and depth-image filters: each a function on PointCloud (or a depth image), composable in a
YAML pipeline (:mod:`mapfuse.filters.pipeline`)."""

from mapfuse.filters.depth import decimate_depth, depth_range, spatial_edge_preserving
from mapfuse.filters.grid import keep_closest, pass_through, voxel_grid
from mapfuse.filters.outliers import radius_outlier_removal, statistical_outlier_removal
from mapfuse.filters.planes import PlaneFitResult, discontinuity_map, plane_fitting, ransac_plane
from mapfuse.filters.segmentation import euclidean_clusters, region_growing
from mapfuse.filters.temporal import temporal_union

__all__ = [
    "decimate_depth",
    "depth_range",
    "spatial_edge_preserving",
    "keep_closest",
    "pass_through",
    "voxel_grid",
    "radius_outlier_removal",
    "statistical_outlier_removal",
    "PlaneFitResult",
    "discontinuity_map",
    "plane_fitting",
    "ransac_plane",
    "euclidean_clusters",
    "region_growing",
    "temporal_union",
]
