"""Fleet batch geo-referencing on a local Dask cluster of 2 worker processes started here: the tile index
over real LAS tiles, a batch equal to the same jobs run one by one, a worker killed mid-batch, the CLI."""

from __future__ import annotations

import json
import os
import signal

import numpy as np
import pytest
import yaml
from fleet_cases import cut_tiles, drone_job, local_cluster, read_urban

from mapfuse.cli.main import main
from mapfuse.core.errors import InputError
from mapfuse.distributed.batch import load_jobs, run_batch, run_local
from mapfuse.distributed.tiles import build_index, load_index, read_tile_box
from mapfuse.jobs.georef import GeorefConfig

GOOD_SEEDS = (0, 1, 2, 3, 7, 8, 11)  # flights over distinct parts of the tile
GEOREF = GeorefConfig(with_scale=False).to_dict()  # metric drone LiDAR: SE(3)


@pytest.fixture(scope="module")
def fleet(tmp_path_factory, data_dir):
    root = tmp_path_factory.mktemp("fleet")
    tiles = cut_tiles(data_dir, root / "tiles")
    index = build_index(root / "tiles")
    (root / "index.json").write_text(json.dumps(index.to_dict()))
    ref = read_urban(data_dir)
    jobs = [drone_job(ref, s, root / f"flight_{s:02d}", with_init=bool(i % 2)) for i, s in enumerate(GOOD_SEEDS)]
    # a real bunny scan handed in as a drone map: nothing in the survey matches it, the job must fail alone
    bunny = data_dir / "stanford_bunny_scans/data/bun000.ply"
    jobs.insert(3, {"name": "bunny", "moving": str(bunny), "trajectory": jobs[0]["trajectory"]})
    (root / "jobs.yaml").write_text(yaml.safe_dump({"jobs": jobs}))
    return root, tiles, load_jobs(root / "jobs.yaml")


@pytest.fixture(scope="module")
def client():
    with local_cluster() as c:
        yield c


@pytest.fixture(scope="module")
def one_by_one(fleet, client):
    from mapfuse.distributed.cluster import task_threads

    root, _, jobs = fleet
    # the batch's own thread count per task, so both sum in the same order
    return run_local(jobs, root / "index.json", root / "out_local", GEOREF, threads=task_threads(client))


def test_index_bounds_counts_and_box_reads(fleet, data_dir, tmp_path):
    root, tiles, _ = fleet
    index = load_index(root / "index.json")
    whole = read_urban(data_dir)
    assert index.point_count == len(whole) and len(index.tiles) == 4
    assert np.allclose(index.mins, whole.points.min(axis=0)) and np.allclose(index.maxs, whole.points.max(axis=0))
    assert "2903" in (index.crs_wkt or "") or "New Mexico" in index.crs_wkt
    c = whole.points.mean(axis=0)
    lo, hi = c - [30, 20, 1e9], c + [30, 20, 1e9]
    box, used = index.read_box(lo, hi)
    inside = np.all((whole.points >= lo) & (whole.points <= hi), axis=1)
    assert len(used) == 4 and len(box) == inside.sum()  # the centre box touches every tile
    assert np.array_equal(np.unique(box.points, axis=0), np.unique(whole.points[inside], axis=0))
    # chunked streaming equals one read of the tile
    small = read_tile_box(tiles[0], lo, hi, chunk_size=1000)
    assert np.array_equal(small.points, read_tile_box(tiles[0], lo, hi).points)
    corner, used = index.read_box(index.mins, index.mins + [10, 10, 1e9])
    assert used == ["tile_0_0.las"] and len(corner) > 0


def test_index_refuses_mixed_crs(data_dir, tmp_path, capsys):
    with pytest.raises(InputError, match="different CRSs: 4_6_crop.las has EPSG:2903, mvk-thin.las has EPSG:26995"):
        build_index(data_dir / "lidar_urban_las_pdal")
    assert main(["index", str(data_dir / "lidar_urban_las_pdal"), "-o", str(tmp_path / "i.json")]) == 2
    assert "different CRSs" in capsys.readouterr().err and not (tmp_path / "i.json").exists()


def _compare_sets(a, b, names):
    for name in names:
        for f in ("T_reference_moving.txt", "trajectory_georeferenced.tum", "moving_georeferenced.ply"):
            assert (a / name / f).read_bytes() == (b / name / f).read_bytes(), (name, f)


def test_batch_equals_one_by_one(fleet, client, one_by_one):
    root, _, jobs = fleet
    res = run_batch(jobs, root / "index.json", root / "out_dask", GEOREF, client=client)
    ok = [r["name"] for r in one_by_one.rows if r["status"] == "ok"]
    assert len(ok) == len(GOOD_SEEDS) and [r["name"] for r in one_by_one.failed] == ["bunny"]
    assert [r["name"] for r in res.failed] == ["bunny"]
    assert not (root / "out_dask/bunny").exists()
    for a, b in zip(one_by_one.rows, res.rows):
        assert (a["name"], a["status"], a["tiles_used"]) == (b["name"], b["status"], b["tiles_used"])
        if a["status"] == "ok":
            assert a["corrected_rmse_m"] == b["corrected_rmse_m"] and a["corrected_rmse_m"] < 0.5  # survey ft
            # (EPSG:2903 is in US feet; the drone maps are cut from it, units_per_metre stays 1: errors in ft)
    _compare_sets(root / "out_local", root / "out_dask", ok)
    workers = {r["worker"] for r in res.rows if r["status"] == "ok"}
    assert len(workers) == 2  # both processes did work
    lines = (root / "out_dask/summary.csv").read_text().splitlines()
    assert lines[0].startswith("name,status,tiles_used,scale,improvement,corrected_rmse_m,trusted,time_s,worker")
    assert len(lines) == len(jobs) + 1 and "bunny,failed" in lines[4]
    assert "flight_00/report.html" in (root / "out_dask/summary.html").read_text()


def test_killed_worker_mid_batch_still_completes_identically(fleet, client, one_by_one):
    root, _, jobs = fleet
    killed = []

    def kill_a_busy_worker(row, c):
        if killed:
            return
        busy = [w for w, tasks in c.processing().items() if tasks]
        pids = c.run(os.getpid, workers=busy[:1])
        for pid in pids.values():
            os.kill(pid, signal.SIGKILL)
            killed.append(pid)

    res = run_batch(jobs, root / "index.json", root / "out_kill", GEOREF, client=client, on_row=kill_a_busy_worker)
    assert killed
    assert [r["name"] for r in res.failed] == ["bunny"]
    assert any(r["retried"] for r in res.rows), res.rows
    ok = [r["name"] for r in one_by_one.rows if r["status"] == "ok"]
    _compare_sets(root / "out_local", root / "out_kill", ok)
    assert not list((root / "out_kill").glob(".partial-*"))  # no half-written set is left
    client.wait_for_workers(2, timeout=60)  # the nanny restarted the killed process


def test_cli_batch_on_an_existing_scheduler(fleet, client, tmp_path, capsys):
    root, _, _ = fleet
    (tmp_path / "jobs.yaml").write_text(yaml.safe_dump({"jobs": [
        {"name": "f0", "moving": str(root / "flight_00/map.ply"), "trajectory": str(root / "flight_00/traj.tum"),
         "ground_truth": str(root / "flight_00/gt.tum")}]}))
    addr = client.scheduler.address
    rc = main(["batch", "georef", str(tmp_path / "jobs.yaml"), "--reference", str(root / "index.json"),
               "--scheduler", addr, "--no-scale", "-o", str(tmp_path / "out")])
    assert rc == 0, capsys.readouterr().err
    m = json.loads((tmp_path / "out/f0/metrics.json").read_text())
    assert m["trajectory"]["corrected"]["rmse_m"] < 0.5
    assert (tmp_path / "out/f0/report.html").exists() and (tmp_path / "out/summary.html").exists()
    (tmp_path / "bad.yaml").write_text("jobs:\n  - {name: a, moving: nope.ply, trajectory: t.tum}\n")
    assert main(["batch", "georef", str(tmp_path / "bad.yaml"), "--reference", str(root / "index.json"),
                 "-o", str(tmp_path / "out2")]) == 2
    assert "jobs[0] (a): moving file" in capsys.readouterr().err and not (tmp_path / "out2").exists()
