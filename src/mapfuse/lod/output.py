"""One call from a map to a finished LOD folder: Potree 2.0 (and/or COPC), written atomically."""

from __future__ import annotations

import json
import os
from pathlib import Path

from mapfuse.core.errors import InputError
from mapfuse.io.outputs import OutputSet
from mapfuse.lod.config import LodConfig
from mapfuse.lod.copc import CopcSink
from mapfuse.lod.octree import BuildResult, Progress, build_octree
from mapfuse.lod.potree import PotreeSink

FORMATS = ("potree", "copc")
RESULT_FILE = "lod-result.json"


def write_lod(data, out_dir: str | Path, formats: tuple[str, ...] = ("potree",), cfg: LodConfig | None = None,
              progress: Progress | None = None, overwrite: bool = False, name: str = "map",
              extra_files: dict[str, str] | None = None) -> BuildResult:
    """Build the octree of ``data`` (a cloud file, PointCloud or RECORD array) into ``out_dir``.

    The folder is a mapfuse output set (io.outputs): checked before any work (never a folder that holds the
    input or one mapfuse did not write), built beside its final place and moved in whole at the end; an
    earlier set is replaced only with ``overwrite``. ``extra_files`` (name -> text) are written into the set.
    """
    for f in formats:
        if f not in FORMATS:
            raise InputError(f"unknown LOD format {f!r}; use one of {', '.join(FORMATS)}")
    if not formats:
        raise InputError("no LOD format requested")
    inputs = [data] if isinstance(data, (str, os.PathLike)) else []
    out_set = OutputSet(out_dir, inputs=inputs, overwrite=overwrite).check()
    with out_set as stage:
        sinks = []
        if "potree" in formats:
            sinks.append(PotreeSink(stage, name))
        if "copc" in formats:
            sinks.append(CopcSink(stage / f"{name}.copc.laz"))
        result, _ = build_octree(data, sinks, cfg, progress, workdir=stage)
        (stage / RESULT_FILE).write_text(json.dumps(result.to_dict() | {"formats": list(formats)}, indent=1) + "\n")
        for fname, text in (extra_files or {}).items():
            (stage / fname).write_text(text)
    return result
