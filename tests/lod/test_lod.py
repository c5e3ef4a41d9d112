"""Level-of-detail octree: invariants on real scans (bunny, airborne LAS), COPC and Potree read back
by independent parsers (laspy's CopcReader; a hierarchy parser written after Potree's loader), bad input."""

from __future__ import annotations

import json
import os
from dataclasses import replace

import numpy as np
import pytest

from mapfuse.core.cloud import PointCloud
from mapfuse.core.errors import InputError
from mapfuse.lod import LodConfig, Sink, build_octree
from mapfuse.lod.records import RECORD, xyz
from mapfuse.lod.source import LasSource

# small grids and budgets so the real scans (10^4-10^5 points) make trees of several levels
SMALL = LodConfig(node_budget=2000, voxel_grid_bits=5, gapfill_grid_bits=3)
FIELDS = ("red", "green", "blue", "intensity", "classification", "label")


class MemorySink(Sink):
    """Keeps every node with a copy of its records (tests only: the real sinks stream to disk)."""

    def __init__(self):
        self.nodes = []

    def node(self, node, rec):
        gap = None if node.gapfill is None else node.gapfill.copy()
        self.nodes.append((replace(node, gapfill=gap), rec.copy()))


def cells(points, origin, size, bits):
    """Integer cell of each point on a grid of 2^bits per axis over the cube (brute force, no morton)."""
    ijk = np.floor((points - origin) * (2.0 ** 21 / size)).astype(np.int64)
    return np.clip(ijk, 0, 2 ** 21 - 1) >> (21 - bits)


def sort_records(rec):
    return rec[np.lexsort([rec[f] for f in ("label", "intensity", "z", "y", "x")])]


@pytest.fixture(scope="session")
def bunny_records(bunny_pair):
    """Two real bunny scans fused with their reference pose (80k points)."""
    from mapfuse.core import transforms as tf

    source, target, T_target_source = bunny_pair
    return np.vstack([target.points, tf.apply(T_target_source, source.points)])


@pytest.fixture(scope="session")
def bunny_tree(bunny_records):
    sink = MemorySink()
    result, _ = build_octree(PointCloud(bunny_records), [sink], SMALL)
    return result, sink.nodes


@pytest.fixture(scope="session", params=["bunny", "airborne building"])
def tree_case(request, bunny_records, bunny_tree, building_records):
    """(input points, build result, nodes) for the fused bunny scans and the classified airborne tile."""
    if request.param == "bunny":
        return bunny_records, *bunny_tree
    sink = MemorySink()  # 14k points: a smaller budget for a tree of several levels
    result, _ = build_octree(building_records, [sink], replace(SMALL, node_budget=500))
    return xyz(building_records), result, sink.nodes


@pytest.fixture(scope="session")
def building_records(data_dir):
    src = LasSource(data_dir / "lidar_urban_las_pdal/sample_c.las", 10 ** 6)
    return np.concatenate(list(src.chunks()))


def test_every_input_point_is_in_exactly_one_leaf(tree_case):
    bunny_records, result, nodes = tree_case
    leaves = [(n, r) for n, r in nodes if n.leaf]
    assert result.points == len(bunny_records) == sum(len(r) for _, r in leaves)
    assert result.depth >= 3 and result.leaves == len(leaves)
    got = np.vstack([xyz(r) for _, r in leaves])
    order_got = np.lexsort(got.T[::-1])
    order_in = np.lexsort(bunny_records.T[::-1])
    np.testing.assert_array_equal(got[order_got], bunny_records[order_in])
    origin, size = np.array(result.cube_origin), result.cube_size
    for node, rec in leaves:  # and each leaf's points lie in its own cube
        c = cells(xyz(rec), origin, size, node.level)
        from mapfuse.lod.octree import node_ijk

        assert (c == node_ijk(node.level, node.prefix)).all(), node.name
        assert len(rec) <= SMALL.node_budget or node.level == SMALL.max_level


def test_inner_nodes_are_brute_force_voxel_averages(tree_case):
    bunny_records, result, nodes = tree_case
    origin, size = np.array(result.cube_origin), result.cube_size
    inner = [(n, r) for n, r in nodes if not n.leaf]
    assert len(inner) >= 10
    for node, rec in inner:
        from mapfuse.lod.octree import node_ijk

        inside = (cells(bunny_records, origin, size, node.level) == node_ijk(node.level, node.prefix)).all(axis=1)
        pts = bunny_records[inside]
        vox, inverse, counts = np.unique(cells(pts, origin, size, node.level + SMALL.voxel_grid_bits), axis=0,
                                         return_inverse=True, return_counts=True)
        mean = np.zeros((len(vox), 3))
        np.add.at(mean, inverse.ravel(), pts)
        mean /= counts[:, None]
        assert len(rec) == len(vox), node.name
        got = xyz(rec)
        got_vox = cells(got, origin, size, node.level + SMALL.voxel_grid_bits)
        order = np.lexsort(got_vox.T[::-1])  # np.unique sorts lexicographically too
        np.testing.assert_array_equal(got_vox[order], vox)
        # a few float64 steps of the coordinates (projected ones are ~1e6) plus the averaging's rounding
        np.testing.assert_allclose(got[order], mean, rtol=0, atol=4 * np.spacing(np.abs(mean).max()) + 1e-12 * size)
        np.testing.assert_array_equal(rec["weight"][order], counts)


def test_level_point_counts_shrink_geometrically(tree_case):
    _, result, nodes = tree_case
    # voxel averages of a surface: each level up holds ~4x fewer points (bunny 4.9x, 3.0x, 2.6x; the
    # airborne tile 3.7x, 3.7x, 1.6x where leaves of full points join a level); the deepest level is left
    # out because only part of the tree reaches it
    totals = result.level_points
    assert result.depth >= 3
    for level in range(result.depth - 1):
        assert 1.5 <= totals[level + 1] / totals[level] <= 8.0, totals
    for node, rec in nodes:
        if not node.leaf:
            kids = [r for n, r in nodes if n.level == node.level + 1 and n.prefix >> 3 == node.prefix]
            assert len(rec) < sum(len(k) for k in kids)


def test_gapfill_cells_cover_each_inner_node(tree_case):
    bunny_records, result, nodes = tree_case
    origin, size = np.array(result.cube_origin), result.cube_size
    checked = 0
    for node, _ in nodes:
        if node.leaf:
            continue
        from mapfuse.lod.octree import node_ijk

        bits = node.level + SMALL.gapfill_grid_bits
        assert node.gap_cell == pytest.approx(size / 2 ** bits)
        inside = (cells(bunny_records, origin, size, node.level) == node_ijk(node.level, node.prefix)).all(axis=1)
        occupied = np.unique(cells(bunny_records[inside], origin, size, bits), axis=0)
        centres = xyz(node.gapfill)
        gap_cells = np.floor((centres - origin) / node.gap_cell).astype(np.int64)
        # centres sit in the middle of their cells, the cells are exactly the occupied ones
        np.testing.assert_allclose(centres, origin + (gap_cells + 0.5) * node.gap_cell, atol=1e-9)
        np.testing.assert_array_equal(np.unique(gap_cells, axis=0), occupied)
        lo, hi = centres.min(axis=0) - node.gap_cell / 2, centres.max(axis=0) + node.gap_cell / 2
        pts = bunny_records[inside]
        assert (pts >= lo - 1e-12).all() and (pts <= hi + 1e-12).all()
        checked += 1
    assert checked >= 10


def test_copc_reads_back_with_laspy(tmp_path, building_records):
    import laspy

    from mapfuse.lod.output import write_lod

    result = write_lod(building_records, tmp_path / "out", ("copc", "potree"), SMALL, name="building")
    path = tmp_path / "out/building.copc.laz"
    with laspy.CopcReader.open(str(path)) as reader:
        assert len(reader.root_page.entries) == result.nodes
        pts = reader.query()
        assert reader.header.point_count == len(pts) == result.stored_points
        np.testing.assert_allclose(reader.header.mins, building_records_xyz_min(building_records), atol=1e-6)
        root = reader.level_query(0)
    synthetic = np.asarray(pts.synthetic).astype(bool)
    assert synthetic.sum() == result.stored_points - result.points
    assert len(root) > 0 and np.asarray(root.synthetic).all()
    orig = sort_records(building_records)
    back = np.zeros((~synthetic).sum(), dtype=RECORD)
    for a in "xyz":
        back[a] = np.asarray(getattr(pts, a))[~synthetic]
    for f, dim in zip(FIELDS, ("red", "green", "blue", "intensity", "classification", "point_source_id")):
        back[f] = np.asarray(pts[dim])[~synthetic]
    back = sort_records(back)
    assert len(back) == result.points == 14408
    np.testing.assert_allclose(xyz(back), xyz(orig), rtol=0, atol=1e-6)
    for f in FIELDS:
        np.testing.assert_array_equal(back[f], orig[f], err_msg=f)
    assert len(np.unique(orig["classification"])) >= 5  # the building's classes really went through
    # plain LAZ readers open the same file
    las = laspy.read(str(path))
    assert len(las) == result.stored_points


def building_records_xyz_min(rec):
    return xyz(rec).min(axis=0)


def test_potree_hierarchy_reads_back(tmp_path, building_records):
    from mapfuse.lod.output import write_lod
    from mapfuse.lod.potree import PotreeReader

    result = write_lod(building_records, tmp_path / "p", ("potree",), SMALL)
    reader = PotreeReader(tmp_path / "p")
    assert len(reader.nodes) == result.nodes
    assert (tmp_path / "p/hierarchy.bin").stat().st_size == 22 * result.nodes
    assert reader.meta["points"] == result.stored_points
    leaves = [n for n in reader.nodes if n.leaf]
    assert sum(n.count for n in leaves) == result.points
    back = np.vstack([reader.points(n)["xyz"] for n in leaves])
    scale = reader.meta["scale"][0]
    np.testing.assert_allclose(np.sort(back[:, 0]), np.sort(building_records["x"]), atol=scale)
    for n in reader.nodes:  # every node's points inside the box the hierarchy gives it
        p = reader.points(n)["xyz"]
        assert len(p) == n.count
        assert (p >= n.box_min - scale).all() and (p <= n.box_max + scale).all(), n.name
        if not n.leaf:
            assert reader.gapfill(n) is not None


def test_utm_northing_keeps_precision(tmp_path, building_records):
    import laspy

    from mapfuse.lod.output import write_lod
    from mapfuse.lod.potree import PotreeReader

    rec = building_records.copy()
    rec["y"] += 1.0e7 - 1.2e6  # a UTM northing of 10^7 m
    result = write_lod(rec, tmp_path / "utm", ("copc", "potree"), SMALL)
    reader = PotreeReader(tmp_path / "utm")
    leaves = [n for n in reader.nodes if n.leaf]
    back = np.vstack([reader.points(n)["xyz"] for n in leaves])
    assert back[:, 1].min() > 9.9e6
    np.testing.assert_allclose(np.sort(back[:, 1]), np.sort(rec["y"]), rtol=0, atol=1e-6)
    with laspy.CopcReader.open(str(tmp_path / "utm/map.copc.laz")) as r:
        pts = r.query()
    keep = np.asarray(pts.synthetic) == 0
    np.testing.assert_allclose(np.sort(np.asarray(pts.y)[keep]), np.sort(rec["y"]), rtol=0, atol=1e-6)
    assert result.points == len(rec)


def test_bad_input(tmp_path, bunny_records):
    from mapfuse.lod.output import write_lod

    pts = bunny_records[:5000].copy()
    pts[::7] = np.nan  # NaN coordinates are left out and counted
    sink = MemorySink()
    result, _ = build_octree(PointCloud(pts), [sink], SMALL)
    assert result.dropped_nonfinite == len(pts[::7]) and result.points == len(pts) - len(pts[::7])
    with pytest.raises(InputError, match="finite"):
        build_octree(PointCloud(np.full((10, 3), np.nan)), [MemorySink()], SMALL)
    # all points identical: one leaf that cannot be split, holding them all
    sink = MemorySink()
    result, _ = build_octree(PointCloud(np.tile(bunny_records[:1], (5000, 1))), [sink], SMALL)
    assert result.nodes == 1 and sink.nodes[0][0].leaf and len(sink.nodes[0][1]) == 5000
    sink = MemorySink()
    result, _ = build_octree(PointCloud(bunny_records[:1]), [sink], SMALL)
    assert result.nodes == 1 and result.points == 1
    with pytest.raises(InputError, match="node_budget"):
        build_octree(PointCloud(bunny_records), [MemorySink()], LodConfig(node_budget=0))
    write_lod(PointCloud(bunny_records[:100]), tmp_path / "exists", ("potree",), SMALL)
    with pytest.raises(InputError, match="earlier mapfuse run"):
        write_lod(PointCloud(bunny_records[:100]), tmp_path / "exists", ("potree",), SMALL)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["exists"]  # nothing half-written beside it


def test_out_of_core_partitions_give_the_same_tree(bunny_records, bunny_tree):
    """Partitioned through temporary files (chunk_points < N) the tree is identical to the in-memory one."""
    sink = MemorySink()
    result, _ = build_octree(PointCloud(bunny_records), [sink], replace(SMALL, chunk_points=20_000, read_points=30_000))
    assert result.partitions > 8
    ref = {(n.level, n.prefix): r for n, r in bunny_tree[1]}
    got = {(n.level, n.prefix): r for n, r in sink.nodes}
    assert ref.keys() == got.keys()
    for key, rec in got.items():
        np.testing.assert_array_equal(sort_records(rec), sort_records(ref[key]))


def test_cli_lod_and_view_export(tmp_path, data_dir, capsys, monkeypatch):
    import json

    import laspy

    from mapfuse.cli.main import main
    from mapfuse.lod.potree import PotreeReader

    las = data_dir / "lidar_urban_las_pdal/sample_c.las"
    out = tmp_path / "lod"
    assert main(["lod", str(las), "-o", str(out), "--format", "potree", "copc", "--budget", "2000"]) == 0
    assert "14408 points" in capsys.readouterr().out
    assert {"metadata.json", "hierarchy.bin", "octree.bin", "sample_c.copc.laz", "lod-result.json"} <= {
        p.name for p in out.iterdir()}
    with laspy.CopcReader.open(str(out / "sample_c.copc.laz")) as r:
        assert (np.asarray(r.query().synthetic) == 0).sum() == 14408
    # an existing folder is refused in one line, and left as it was
    before = sorted(p.name for p in out.iterdir())
    assert main(["lod", str(las), "-o", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "earlier mapfuse run" in err
    assert sorted(p.name for p in out.iterdir()) == before
    assert main(["lod", str(las), "-o", str(tmp_path / "zero"), "--budget", "0"]) == 2
    assert "node_budget" in capsys.readouterr().err and not (tmp_path / "zero").exists()

    traj = data_dir / "evo_trajectories/fr2_desk_ORB.txt"
    site = tmp_path / "site"
    assert main(["view", str(out), "--export", str(site), "--trajectory", str(traj), "--trajectory-format", "tum",
                 "--point-budget", "500000"]) == 0
    for f in ("index.html", "viewer.js", "three.module.min.js", "three.LICENSE", "lod/metadata.json",
              "lod/octree.bin", "lod/hierarchy.bin", "lod/gapfill.bin"):
        assert (site / f).is_file(), f
    config = json.loads((site / "config.json").read_text())
    assert config["pointBudget"] == 500000 and config["trajectories"][0]["name"] == "fr2_desk_ORB"
    assert len(PotreeReader(site / "lod").nodes) == json.loads((out / "lod-result.json").read_text())["nodes"]

    # `mapfuse view MAP` builds the octree once under the user's cache folder (never beside the map) and
    # reuses it; a changed map is rebuilt
    import argparse

    from mapfuse.cli.view import add_parser, lod_folder

    copy = tmp_path / "data" / "building.las"
    copy.parent.mkdir()
    copy.write_bytes(las.read_bytes())
    sub = argparse.ArgumentParser().add_subparsers()
    add_parser(sub)
    args = sub.choices["view"].parse_args([str(copy), "--budget", "2000"])
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    built = lod_folder(args)
    assert built.parent == tmp_path / "cache" / "mapfuse" / "lod" and built.name.startswith("building.las-")
    assert "built" in capsys.readouterr().err and sorted(p.name for p in copy.parent.iterdir()) == ["building.las"]
    assert lod_folder(args) == built and "reusing" in capsys.readouterr().err
    copy.write_bytes(las.read_bytes() + b"")
    os.utime(copy, ns=(1, 1))
    assert lod_folder(args) == built and "built" in capsys.readouterr().err


def test_georef_lod_writes_the_viewer(tmp_path, bunny_pair, data_dir):
    """`mapfuse georef --lod` hands its fused map and trajectories to the viewer export (the registration
    itself is covered by test_georef; here the bunny pair with its reference pose and a real TUM
    trajectory stand in for a georef result)."""
    import json
    from types import SimpleNamespace

    from mapfuse.cli.georef import write_viewer
    from mapfuse.cli.main import build_parser
    from mapfuse.core import transforms as tf
    from mapfuse.io import read_trajectory
    from mapfuse.lod.potree import PotreeReader

    assert build_parser().parse_args(["georef", "--reference", "r", "--moving", "m", "--trajectory", "t",
                                      "-o", "o", "--lod"]).lod
    source, target, T = bunny_pair
    traj = read_trajectory(data_dir / "evo_trajectories/fr2_desk_ORB.txt", "tum")
    res = SimpleNamespace(trajectory=traj, moving_georeferenced=PointCloud(tf.apply(T, source.points)))
    out = tmp_path / "out"
    write_viewer(out / "viewer", target, res, traj)  # georef passes its output set's folder
    config = json.loads((out / "viewer/config.json").read_text())
    assert [t["name"] for t in config["trajectories"]] == ["moving (georeferenced)", "ground truth"]
    assert len(config["trajectories"][0]["positions"]) == len(traj)
    reader = PotreeReader(out / "viewer/lod")
    leaves = [n for n in reader.nodes if n.leaf]
    assert sum(n.count for n in leaves) == len(source) + len(target)
    labels = np.concatenate([reader.points(n)["label"] for n in leaves])
    assert set(np.unique(labels)) == {0, 1}  # which robot each point came from
    assert [p.name for p in out.iterdir()] == ["viewer"]  # no staging folders left


def test_npy_file_streams_to_the_same_tree(tmp_path, bunny_records, bunny_tree):
    """A .npy map is read in blocks (out of core) and gives the same nodes as the cloud in memory."""
    from dataclasses import replace as dc_replace

    path = tmp_path / "bunny.npy"
    np.save(path, np.column_stack([bunny_records, np.zeros(len(bunny_records))]))
    sink = MemorySink()
    result, _ = build_octree(path, [sink], dc_replace(SMALL, chunk_points=30_000, read_points=7_000))
    assert result.points == len(bunny_records) and result.partitions > 1
    ref = {(n.level, n.prefix): len(r) for n, r in bunny_tree[1]}
    assert {(n.level, n.prefix): len(r) for n, r in sink.nodes} == ref


def test_the_inputs_crs_goes_into_potree_and_copc(tmp_path, data_dir):
    """4_6_crop.las is in EPSG:2903: both LOD formats say so (Potree's 'projection', COPC's WKT VLR); a file
    without a CRS leaves both empty."""
    import laspy
    from pyproj import CRS

    from mapfuse.lod.output import write_lod

    write_lod(data_dir / "lidar_urban_las_pdal/4_6_crop.las", tmp_path / "a", ("copc", "potree"), SMALL, name="m")
    meta = json.loads((tmp_path / "a/metadata.json").read_text())
    assert CRS.from_wkt(meta["projection"]).to_epsg() == 2903
    with laspy.open(str(tmp_path / "a/m.copc.laz")) as fh:
        assert fh.header.parse_crs().to_epsg() == 2903
    with laspy.CopcReader.open(str(tmp_path / "a/m.copc.laz")) as reader:
        assert len(reader.query()) > 0  # the copc info VLR is still where COPC readers look for it
    write_lod(data_dir / "lidar_urban_las_pdal/sample_c.las", tmp_path / "b", ("potree",), SMALL)
    assert json.loads((tmp_path / "b/metadata.json").read_text())["projection"] == ""
