"""Write the viewer as a static folder: page, vendored three.js, the Potree 2.0 octree, trajectories."""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from importlib import resources
from pathlib import Path

import numpy as np

from mapfuse.core.errors import InputError

STATIC_FILES = ("index.html", "viewer.js", "three.module.min.js", "three.LICENSE")
LOD_FOLDER = "lod"


def static_dir() -> Path:
    return Path(str(resources.files("mapfuse.viewer") / "static"))


def trajectories_json(trajectories: dict[str, np.ndarray]) -> list[dict]:
    """name -> (N, 3) positions, as the page reads them (subsampled to 20k vertices per robot)."""
    out = []
    for name, pos in trajectories.items():
        pos = np.asarray(pos, dtype=np.float64)
        if pos.ndim != 2 or pos.shape[1] != 3:
            raise InputError(f"trajectory {name!r}: positions must be N x 3, got {pos.shape}")
        step = max(1, len(pos) // 20_000)
        out.append({"name": name, "positions": pos[::step].tolist()})
    return out


def write_page(folder: Path, trajectories: dict[str, np.ndarray] | None, title: str, budget: int) -> None:
    for name in STATIC_FILES:
        shutil.copyfile(static_dir() / name, folder / name)
    config = {"title": title, "pointcloud": f"{LOD_FOLDER}/metadata.json", "pointBudget": int(budget),
              "trajectories": trajectories_json(trajectories or {})}
    (folder / "config.json").write_text(json.dumps(config) + "\n")


def export_viewer(out_dir: str | Path, lod_dir: str | Path, trajectories: dict[str, np.ndarray] | None = None,
                  title: str = "mapfuse map", budget: int = 2_000_000, overwrite: bool = False,
                  link: bool = False) -> Path:
    """A folder that any static web server can serve (the octree is fetched with HTTP range requests,
    or whole when the server ignores ranges). ``link`` symlinks the octree instead of copying it.
    The folder is a mapfuse output set (io.outputs): checked before the work, moved in whole."""
    from mapfuse.io.outputs import OutputSet

    out, lod = Path(out_dir), Path(lod_dir)
    if not (lod / "metadata.json").is_file():
        raise InputError(f"{lod}: no Potree 2.0 octree here (metadata.json missing)")
    if budget < 1:
        raise InputError(f"point budget must be >= 1, got {budget}")
    with OutputSet(out, inputs=[lod], overwrite=overwrite, flag="--export").check() as stage:
        write_page(stage, trajectories, title, budget)
        if link:
            os.symlink(lod.resolve(), stage / LOD_FOLDER)
        else:
            (stage / LOD_FOLDER).mkdir()
            for f in ("metadata.json", "hierarchy.bin", "octree.bin", "gapfill.bin", "mapfuse-lod.json"):
                if (lod / f).is_file():
                    shutil.copyfile(lod / f, stage / LOD_FOLDER / f)
    return out


def export_map_viewer(out_dir: str | Path, data, trajectories: dict[str, np.ndarray] | None = None,
                      title: str = "mapfuse map", cfg=None, budget: int = 2_000_000, overwrite: bool = False,
                      progress=None) -> Path:
    """Build the octree of a map (file, PointCloud or records) and write the static viewer around it."""
    from mapfuse.io.outputs import check_output_folder
    from mapfuse.lod.output import write_lod

    out = Path(out_dir)
    inputs = [data] if isinstance(data, (str, os.PathLike)) else []
    check_output_folder(out, inputs, overwrite, "--export")  # before the octree is built
    out.parent.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".lod", dir=out.parent))
    try:
        write_lod(data, work / "lod", ("potree",), cfg, progress)
        return export_viewer(out, work / "lod", trajectories, title, budget, overwrite=overwrite)
    finally:
        shutil.rmtree(work, ignore_errors=True)
