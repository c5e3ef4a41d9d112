"""One configuration tree for every stage (KISS-ICP's habit): ``fine``, ``global``, ``georef``, ``vo``,
``obstacles``, ``lod``, ``mapping``, ``anchor`` and ``pipeline``.

Each branch is a validated config of its own module (:class:`FineConfig`, :class:`GlobalConfig`,
:class:`GeorefConfig`), so a YAML file, Python code and ``mapfuse defaults`` all see one schema.
Other stages (odometry, loops) add their branch here.
"""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, ConfigDict, Field, TypeAdapter, ValidationError

from mapfuse.core.errors import InputError
from mapfuse.jobs.anchor import AnchorConfig
from mapfuse.jobs.georef import GeorefConfig
from mapfuse.jobs.pipeline import RigPipelineConfig
from mapfuse.lod.config import LodConfig
from mapfuse.mapping.config import MapConfig
from mapfuse.maps.config import ObstacleConfig
from mapfuse.core.typed_config import error_line
from mapfuse.registration.config import FineConfig, GlobalConfig
from mapfuse.vo.config import VOConfig


class MapfuseConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", populate_by_name=True)

    fine: FineConfig = Field(default_factory=FineConfig)
    global_: GlobalConfig = Field(default_factory=GlobalConfig, alias="global")
    georef: GeorefConfig = Field(default_factory=GeorefConfig)
    vo: VOConfig = Field(default_factory=VOConfig)
    obstacles: ObstacleConfig = Field(default_factory=ObstacleConfig)
    lod: LodConfig = Field(default_factory=LodConfig)
    mapping: MapConfig = Field(default_factory=MapConfig)
    anchor: AnchorConfig = Field(default_factory=AnchorConfig)
    pipeline: RigPipelineConfig = Field(default_factory=RigPipelineConfig)


BRANCHES = {"fine": FineConfig, "global": GlobalConfig, "georef": GeorefConfig, "vo": VOConfig,
            "obstacles": ObstacleConfig, "lod": LodConfig, "mapping": MapConfig,
            "anchor": AnchorConfig, "pipeline": RigPipelineConfig}


def load_config(data: dict | None, source: str = "config") -> MapfuseConfig:
    """The tree from a mapping (a parsed YAML file); one InputError line naming a bad key."""
    try:
        return MapfuseConfig.model_validate(data or {})
    except ValidationError as exc:
        raise InputError(error_line(exc, source)) from None
    except InputError as exc:  # a branch's own cross-field check
        raise InputError(f"{source}: {exc}") from None


def dump(value: Any) -> dict:
    """A config (the tree or one branch) as plain YAML/JSON types."""
    if isinstance(value, BaseModel):
        return value.model_dump(mode="json", by_alias=True)
    return TypeAdapter(type(value)).dump_python(value, mode="json")


def defaults(which: str = "all") -> dict:
    """Every default value, from the models themselves (``mapfuse defaults``), nested settings included."""
    if which == "all":
        tree = dump(MapfuseConfig())
        tree["georef"] = _georef_defaults(tree["georef"])
        return tree
    branch = dump(BRANCHES[which]())
    return _georef_defaults(branch) if which == "georef" else branch


def _georef_defaults(georef: dict) -> dict:
    """georef's registration stages spelled out: its global_config / fine_config hold only the keys a user
    changes, and empty they mean the stages' defaults, which are printed instead. The fine method is left to
    ``fine_method`` (one place to set it)."""
    fine = dump(FineConfig())
    fine.pop("method")
    return {**georef, "global_config": dump(GlobalConfig()) | georef["global_config"],
            "fine_config": fine | georef["fine_config"]}
