"""The browser viewer: a static three.js page that streams a Potree 2.0 octree, and its local server."""

from mapfuse.core.lazy import lazy_namespace

__getattr__, __dir__, __all__ = lazy_namespace(__name__, {
    "mapfuse.viewer.export": ("export_map_viewer", "export_viewer"),
})
