"""COPC box reads of the tile index and the LOD build per tile on a local Dask cluster, on the real urban
airborne LiDAR tile (lidar_urban_las_pdal/4_6_crop.las)."""

from __future__ import annotations

import json

import laspy
import numpy as np
import pytest
from fleet_cases import cut_tiles, local_cluster
from scipy.spatial import cKDTree

from mapfuse.distributed.tiled import TiledConfig, tiled_filter
from mapfuse.distributed.tiled_lod import TILESET_FILE, tiled_lod
from mapfuse.distributed.tiles import build_index, read_tile_box
from mapfuse.filters.pipeline import FilterPipeline
from mapfuse.io import read_cloud
from mapfuse.io.las import record_cloud
from mapfuse.lod.config import LodConfig
from mapfuse.lod.output import write_lod

SMALL_NODES = LodConfig(node_budget=1000)  # a 153-node octree over the 23,875 points: a box touches few


@pytest.fixture(scope="module")
def urban(data_dir):
    return read_cloud(data_dir / "lidar_urban_las_pdal/4_6_crop.las")


@pytest.fixture(scope="module")
def client():
    with local_cluster() as c:
        yield c


def _rows(points: np.ndarray) -> np.ndarray:
    return points[np.lexsort(points.T[::-1])]


def _survey_rows(points: np.ndarray) -> np.ndarray:
    """Rows on the survey's 0.01 ft grid (the COPC writer's own quantum is finer), sorted."""
    return _rows(np.round(points, 2))


def test_copc_box_read_decodes_only_the_nodes_it_overlaps(urban, tmp_path, monkeypatch):
    built = write_lod(urban, tmp_path / "lod", ("copc",), SMALL_NODES)
    path = tmp_path / "lod" / "map.copc.laz"
    index = build_index(tmp_path / "lod")
    assert [t.copc for t in index.tiles] == [True]
    m = urban.points.min(axis=0)  # a 45 x 45 ft box inside one quarter of the 200 x 200 ft tile
    lo, hi = np.r_[m[:2] + 5.0, -np.inf], np.r_[m[:2] + 50.0, np.inf]

    read_nodes = []
    original = laspy.CopcReader._fetch_and_decompress_points_of_nodes

    def spy(self, nodes):
        read_nodes.extend(nodes)
        return original(self, nodes)

    monkeypatch.setattr(laspy.CopcReader, "_fetch_and_decompress_points_of_nodes", spy)
    got = read_tile_box(path, lo, hi)
    whole = laspy.read(str(path))
    brute = record_cloud(whole.points, set(whole.point_format.dimension_names))
    inside = np.all((brute.points >= lo) & (brute.points <= hi), axis=1)
    assert inside.sum() > 1000 and len(got) == inside.sum()
    assert np.array_equal(_rows(got.points), _rows(brute.points[inside]))  # same points as a brute-force crop
    decoded = sum(n.point_count for n in read_nodes)
    # 5 % of the area: a few of the nodes; the coarse levels (voxel averages over the whole tile) weigh most
    assert len(read_nodes) < 0.2 * built.nodes and decoded < 0.5 * len(brute)
    for n in read_nodes:  # every node read touches the box
        assert np.all(n.bounds.mins[:2] <= hi[:2]) and np.all(n.bounds.maxs[:2] >= lo[:2])
    # the input points among them (COPC inner nodes are flagged synthetic): the original crop, quantized
    real = np.asarray(whole.synthetic) == 0
    orig = urban.points[np.all((urban.points >= lo) & (urban.points <= hi), axis=1)]
    mine = brute.points[inside & real]
    assert len(mine) == len(orig)
    assert np.abs(_rows(mine) - _rows(orig)).max() <= 0.5 * whole.header.scales.max() + 1e-9
    ref, used = index.read_box(lo, hi)  # the index reads the same through its COPC tile
    assert used == ["map.copc.laz"] and np.array_equal(_rows(ref.points), _rows(got.points))


def test_lod_per_tile_in_parallel_holds_every_point_once(data_dir, urban, client, tmp_path):
    cut_tiles(data_dir, tmp_path / "survey")
    index = build_index(tmp_path / "survey")
    res = tiled_lod(index, tmp_path / "out", client, tile_size=100.0, formats=("copc", "potree"),
                    lod_config=SMALL_NODES)
    tileset = json.loads((tmp_path / "out" / TILESET_FILE).read_text())
    assert tileset["grid"]["shape"] == [2, 2] and len(tileset["tiles"]) == 4 and tileset["points"] == len(urban)
    assert tileset["crs_wkt"] == index.crs_wkt
    real = []
    for t in tileset["tiles"]:
        assert (tmp_path / "out" / t["potree"]).is_file()
        las = laspy.read(str(tmp_path / "out" / t["copc"]))
        pts = np.column_stack([las.x, las.y, las.z])[np.asarray(las.synthetic) == 0]
        assert len(pts) == t["points"]
        lo = [-np.inf if v is None else v for v in t["cell_min"]]
        hi = [np.inf if v is None else v for v in t["cell_max"]]
        assert np.all((pts[:, :2] >= lo) & (pts[:, :2] <= np.asarray(hi) + 1e-3))  # a tile holds its own cell
        real.append(pts)
    real = np.vstack(real)
    assert len(real) == len(urban)  # every input point once over the tiles
    assert np.array_equal(_survey_rows(real), _survey_rows(urban.points))
    assert res.points == len(urban) and len(res.folders) == 4


def test_lod_of_a_tiled_filter_result(urban, client, tmp_path):
    """The filter chain per tile, then each filtered tile's octree on the worker that holds it."""
    pipe = FilterPipeline.from_dict({"filters": [{"voxel": {"size": 1.3}}]})
    expected, _ = pipe.run(urban)
    filtered = tiled_filter(urban, pipe, TiledConfig(tile_size=100.0, halo=2.0), client)
    res = tiled_lod(filtered, tmp_path / "out", client, formats=("copc",), lod_config=SMALL_NODES)
    assert res.points == len(expected)
    pts = []
    for t in res.tileset["tiles"]:
        las = laspy.read(str(tmp_path / "out" / t["copc"]))
        pts.append(np.column_stack([las.x, las.y, las.z])[np.asarray(las.synthetic) == 0])
    pts = np.vstack(pts)  # voxel means lie off the survey grid: matched by nearest neighbour, both ways
    assert len(pts) == len(expected)
    assert cKDTree(expected.points).query(pts)[0].max() < 1e-3
    assert cKDTree(pts).query(expected.points)[0].max() < 1e-3
