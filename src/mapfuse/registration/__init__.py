"""Registration: the fine ICP family, global (feature) registration with scale, and the coarse-to-fine pipeline.

Two levels, as in small_gicp: one call (:func:`register`, :func:`register_global`,
:func:`register_coarse_to_fine`) or the pieces (:mod:`.neighbors`, :mod:`.features`, :mod:`.fine`).
"""

from mapfuse.registration.config import FineConfig, GlobalConfig
from mapfuse.registration.fine import METHODS, register
from mapfuse.registration.global_ import register_global
from mapfuse.registration.pipeline import register_coarse_to_fine
from mapfuse.registration.result import GlobalResult, RegistrationResult

__all__ = [
    "FineConfig",
    "GlobalConfig",
    "METHODS",
    "register",
    "register_global",
    "register_coarse_to_fine",
    "RegistrationResult",
    "GlobalResult",
]
