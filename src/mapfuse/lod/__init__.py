"""Level-of-detail octree for large maps and its standard outputs (Potree 2.0, COPC)."""

from mapfuse.core.lazy import lazy_namespace

__getattr__, __dir__, __all__ = lazy_namespace(__name__, {
    "mapfuse.lod.config": ("LodConfig",),
    "mapfuse.lod.octree": ("BuildResult", "Node", "Sink", "build_octree"),
})
