"""Point cloud and depth-image filters: each a function on PointCloud (or a depth image), composable in a
YAML pipeline (:mod:`mapfuse.filters.pipeline`)."""

from mapfuse.core.lazy import lazy_namespace

__getattr__, __dir__, __all__ = lazy_namespace(__name__, {
    "mapfuse.filters.depth": ("decimate_depth", "depth_range", "spatial_edge_preserving"),
    "mapfuse.filters.grid": ("keep_closest", "pass_through", "voxel_grid"),
    "mapfuse.filters.outliers": ("radius_outlier_removal", "statistical_outlier_removal"),
    "mapfuse.filters.planes": ("PlaneFitResult", "discontinuity_map", "plane_fitting", "ransac_plane",
                                "ground_mask", "split_ground"),
    "mapfuse.filters.segmentation": ("euclidean_clusters", "region_growing"),
    "mapfuse.filters.temporal": ("temporal_union",),
})
