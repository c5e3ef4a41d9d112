"""Tiled filtering on a local Dask cluster of 2 worker processes: a real airborne LiDAR tile cut into 4 tiles
with halos gives the single-process filter chain's result point for point."""

from __future__ import annotations

import numpy as np
import pytest
from fleet_cases import cut_tiles, local_cluster

from mapfuse.core.cloud import PointCloud
from mapfuse.core.errors import InputError
from mapfuse.distributed.tiled import SpilledTile, TiledConfig, tiled_filter
from mapfuse.distributed.tiles import build_index
from mapfuse.filters.pipeline import FilterPipeline
from mapfuse.io import read_cloud

CHAIN = {"filters": [{"pass_through": {"axis": "z", "min": 7080.0}}, {"voxel": {"size": 1.3}},
                     {"radius_outlier": {"radius": 2.9, "min_neighbors": 3}},
                     {"statistical_outlier": {"k": 8, "std_ratio": 1.5}}]}


@pytest.fixture(scope="module")
def client():
    with local_cluster() as c:
        yield c


@pytest.fixture(scope="module")
def urban(data_dir):
    return read_cloud(data_dir / "lidar_urban_las_pdal/4_6_crop.las")


def test_four_tiles_with_halos_equal_the_untiled_chain(urban, client, tmp_path):
    pipe = FilterPipeline.from_dict(CHAIN)
    expected, report = pipe.run(urban)
    assert report[-1]["points_out"] < report[1]["points_out"]  # every step removes something here
    res = tiled_filter(urban, pipe, TiledConfig(tile_size=100.0, halo=12.0), client)  # 200 ft tile -> 2 x 2
    assert res.grid.shape == (2, 2)
    got = res.gather(client)
    assert [r["points_out"] for r in res.report] == [r["points_out"] for r in report]
    assert np.array_equal(got.points, expected.points)  # same points, same order, bitwise
    assert np.array_equal(got.labels, expected.labels) and np.array_equal(got.colors, expected.colors)
    files = res.write(client, tmp_path / "tiles")
    assert len(files) == 4 and sum(len(read_cloud(f)) for f in files) == len(expected)


def test_tiled_refuses_what_it_cannot_reproduce(urban, client):
    with pytest.raises(InputError, match="cannot run per tile"):
        tiled_filter(urban, FilterPipeline.from_dict({"filters": [{"clusters": {"tolerance": 1.0}}]}),
                     TiledConfig(100.0, 10.0), client)
    with pytest.raises(InputError, match="explicit radius"):
        tiled_filter(urban, FilterPipeline.from_dict({"filters": ["radius_outlier"]}), TiledConfig(100.0, 10.0), client)
    with pytest.raises(InputError, match="halo 0.5 is too small"):
        tiled_filter(urban, FilterPipeline.from_dict({"filters": [{"statistical_outlier": {"k": 8}}]}),
                     TiledConfig(100.0, 0.5), client)


def test_tiled_from_a_tile_index_reads_on_the_workers(data_dir, client, tmp_path, urban):
    """The survey as 4 LAS files: workers read their own grid tiles (3 x 3, not aligned to the files)."""
    files = cut_tiles(data_dir, tmp_path / "survey")
    index = build_index(tmp_path / "survey")
    pipe = FilterPipeline.from_dict(CHAIN)
    # the untiled equivalent of an index: its files one after the other
    whole = PointCloud.concatenate([read_cloud(f) for f in sorted(files)])
    expected, _ = pipe.run(whole)
    got = tiled_filter(index, pipe, TiledConfig(tile_size=70.0, halo=12.0), client)
    assert got.grid.shape == (3, 3)
    out = got.gather(client)
    assert np.array_equal(out.points, expected.points) and np.array_equal(out.labels, expected.labels)


def test_tiles_through_files_between_steps_give_the_same_result(data_dir, client, tmp_path):
    """Spilled mode (bounded worker memory): each step's tiles go through files; same points, bitwise."""
    files = cut_tiles(data_dir, tmp_path / "survey")
    index = build_index(tmp_path / "survey")
    pipe = FilterPipeline.from_dict(CHAIN)
    expected, _ = pipe.run(PointCloud.concatenate([read_cloud(f) for f in sorted(files)]))
    work = tmp_path / "work"
    got = tiled_filter(index, pipe, TiledConfig(tile_size=70.0, halo=12.0), client, workdir=work)
    assert all(isinstance(f, SpilledTile) for f in got.futures.values())  # paths and counts, no points
    assert sorted(p.name for p in work.iterdir()) == ["step_04"]  # earlier steps' files already removed
    out = got.gather(client)
    assert np.array_equal(out.points, expected.points) and np.array_equal(out.colors, expected.colors)
    got.cleanup()
    assert not work.exists()
    with pytest.raises(InputError, match="halo 0.5 is too small"):  # a failing chain leaves no work folder
        tiled_filter(index, FilterPipeline.from_dict({"filters": [{"statistical_outlier": {"k": 8}}]}),
                     TiledConfig(70.0, 0.5), client, workdir=work)
    assert not work.exists()


def test_a_tile_without_points_of_its_own_beside_full_ones(urban, client):
    """The real tile with one quarter removed: that grid tile holds nothing but sees its neighbours' halos."""
    mid = 0.5 * (urban.points.min(axis=0) + urban.points.max(axis=0))
    part = urban.select(~np.all(urban.points[:, :2] > mid[:2], axis=1))
    pipe = FilterPipeline.from_dict({"filters": [{"voxel": {"size": 1.3}},
                                                 {"statistical_outlier": {"k": 8, "std_ratio": 1.5}}]})
    expected, _ = pipe.run(part)
    got = tiled_filter(part, pipe, TiledConfig(tile_size=100.0, halo=12.0), client).gather(client)
    assert np.array_equal(got.points, expected.points)
