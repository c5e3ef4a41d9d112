"""Maps built from registered keyframes: obstacle level maps of growing tiles (UAV obstacle-map thesis)."""

from mapfuse.core.lazy import lazy_namespace

__getattr__, __dir__, __all__ = lazy_namespace(__name__, {
    "mapfuse.maps.config": ("ObstacleConfig",),
    "mapfuse.maps.obstacles": ("KeyframeOutcome", "ObstacleMap"),
    "mapfuse.maps.query": ("Window", "is_free", "occupied", "window_occupancy"),
})
