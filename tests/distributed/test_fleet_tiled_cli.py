"""`mapfuse tiled filter|lod` through main([...]) on the real urban tile (cut into 4 LAS files, indexed)."""

from __future__ import annotations

import json

import laspy
import numpy as np
import yaml
from fleet_cases import URBAN, cut_tiles
from scipy.spatial import cKDTree

from mapfuse.cli.main import main
from mapfuse.core.cloud import PointCloud
from mapfuse.filters.pipeline import FilterPipeline
from mapfuse.io import read_cloud

CHAIN = {"filters": [{"voxel": {"size": 1.3}}, {"radius_outlier": {"radius": 2.9, "min_neighbors": 3}},
                     {"statistical_outlier": {"k": 8, "std_ratio": 1.5}}]}


def test_tiled_filter_with_lod_writes_one_whole_output_set(data_dir, tmp_path):
    files = cut_tiles(data_dir, tmp_path / "survey")
    assert main(["index", str(tmp_path / "survey"), "-o", str(tmp_path / "index.json")]) == 0
    (tmp_path / "chain.yaml").write_text(yaml.safe_dump(CHAIN))
    out = tmp_path / "out"
    rc = main(["tiled", "filter", str(tmp_path / "index.json"), "--config", str(tmp_path / "chain.yaml"),
               "-o", str(out), "--tile-size", "70", "--halo", "12", "--workers", "2", "--lod", "copc",
               "--budget", "1000"])
    assert rc == 0
    expected, steps = FilterPipeline.from_dict(CHAIN).run(PointCloud.concatenate([read_cloud(f) for f in sorted(files)]))
    tiles = sorted((out / "tiles").glob("*.las"))
    got = np.vstack([read_cloud(f).points for f in tiles])
    # the same points (bitwise in memory: test_fleet_tiled.py), here quantized by the LAS files to 0.01 ft
    assert len(got) == len(expected)
    assert cKDTree(expected.points).query(got)[0].max() <= 0.0051
    assert cKDTree(got).query(expected.points)[0].max() <= 0.0051
    report = json.loads((out / "report.json").read_text())
    assert [s["points_out"] for s in report["steps"]] == [s["points_out"] for s in steps]
    assert report["grid"]["shape"] == [3, 3]
    tileset = json.loads((out / "lod" / "tileset.json").read_text())
    assert tileset["points"] == len(expected) and len(tileset["tiles"]) == len(tiles)
    las = laspy.read(str(out / "lod" / tileset["tiles"][0]["copc"]))
    assert (np.asarray(las.synthetic) == 0).sum() == tileset["tiles"][0]["points"]
    manifest = json.loads((out / "manifest.json").read_text())
    names = {f["name"] for f in manifest["files"]}
    assert "report.json" in names and not any(".tiled-work" in n for n in names)  # the work folder is gone
    assert not any(p.name.startswith(".") for p in tmp_path.iterdir())  # no staging folder left beside it
    # a second run into the same folder needs --overwrite
    assert main(["tiled", "filter", str(tmp_path / "index.json"), "--config", str(tmp_path / "chain.yaml"),
                 "-o", str(out), "--tile-size", "70", "--halo", "12"]) == 2


def test_tiled_lod_of_a_cloud_file(data_dir, tmp_path):
    out = tmp_path / "lod"
    assert main(["tiled", "lod", str(data_dir / URBAN), "-o", str(out), "--tile-size", "100", "--workers", "1",
                 "--format", "potree", "--budget", "5000"]) == 0
    tileset = json.loads((out / "tileset.json").read_text())
    assert tileset["points"] == 23875 and tileset["grid"]["shape"] == [2, 2]
    assert all((out / t["potree"]).is_file() for t in tileset["tiles"])


def test_tiled_filter_refuses_a_chain_it_cannot_tile(data_dir, tmp_path, capsys):
    (tmp_path / "chain.yaml").write_text(yaml.safe_dump({"filters": [{"clusters": {"tolerance": 1.0}}]}))
    rc = main(["tiled", "filter", str(data_dir / URBAN), "--config", str(tmp_path / "chain.yaml"),
               "-o", str(tmp_path / "out"), "--tile-size", "100", "--halo", "5"])
    assert rc == 2 and "cannot run per tile" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()
