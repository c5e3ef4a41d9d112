"""Registration: the fine ICP family, global (feature) registration with scale, and the coarse-to-fine pipeline.

Two levels, as in small_gicp: one call (:func:`register`, :func:`register_global`,
:func:`register_coarse_to_fine`) or the pieces:

- :class:`PreparedCloud` (``PreparedCloud.prepare(points, voxel)``): centred points, k-d tree and lazily
  cached normals / covariances, made once and passed to :func:`register` as source or target as often
  as needed (odometry, loop checks, verification); coarser pyramid levels are cached in it too.
- one factor per method (:data:`FACTORS`, :func:`make_factor`): ``linearize(T) -> (H, b, e)`` from the
  compiled inner loop, ``error(T)`` with the same correspondences, ``retract(T, dx)``, ``step(T)``.
- :mod:`mapfuse.geometry` for neighbour search, voxel grids, normals and covariances, :mod:`.features`.
"""

from mapfuse.core.lazy import lazy_namespace

__getattr__, __dir__, __all__ = lazy_namespace(__name__, {
    "mapfuse.registration.config": ("FineConfig", "GlobalConfig"),
    "mapfuse.registration.factors": ("FACTORS", "Factor", "FactorSettings", "make_factor"),
    "mapfuse.registration.fine": ("METHODS", "register"),
    "mapfuse.registration.global_search": ("register_global",),
    "mapfuse.registration.pipeline": ("register_coarse_to_fine",),
    "mapfuse.registration.prepared": ("PreparedCloud", "prepare"),
    "mapfuse.registration.result": ("GlobalResult", "RegistrationResult"),
})
