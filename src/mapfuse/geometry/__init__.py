"""Geometry under both the filters and registration: neighbour search, voxel grids, normals, covariances."""

from mapfuse.core.lazy import lazy_namespace

__getattr__, __dir__, __all__ = lazy_namespace(__name__, {
    "mapfuse.geometry.neighbors": ("NeighborIndex", "estimate_normals", "local_covariances", "mean_spacing",
        "normals_from_covariances", "orient_normals", "symmetric_eigenvalues"),
    "mapfuse.geometry.voxel": ("auto_voxel", "voxel_downsample"),
})
