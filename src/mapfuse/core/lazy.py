"""Package namespaces whose members are imported on first use.

``from mapfuse.registration import register`` works as before, but importing a package (or the CLI that
lists every command) no longer loads numba, scipy or gtsam: a member's module is imported when the member
is first read. Submodules are reached as usual (``import mapfuse.registration.fine``).
"""

from __future__ import annotations

import importlib
import sys


def lazy_namespace(package: str, members: dict[str, tuple[str, ...]]):
    """``__getattr__``, ``__dir__`` and ``__all__`` for ``package``: ``members`` maps a module to its names."""
    where = {name: module for module, names in members.items() for name in names}

    def __getattr__(name: str):
        module = where.get(name)
        if module is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = getattr(importlib.import_module(module), name)
        setattr(sys.modules[package], name, value)  # later reads skip this function
        return value

    def __dir__() -> list[str]:
        return sorted(set(vars(sys.modules[package])) | set(where))

    for name, module in where.items():  # a member named like its module would be shadowed by the module
        if module.rsplit(".", 1)[-1] == name:
            setattr(sys.modules[package], name, getattr(importlib.import_module(module), name))
    return __getattr__, __dir__, list(where)
