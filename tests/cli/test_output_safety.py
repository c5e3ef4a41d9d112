"""No command deletes or replaces an input or a file it did not write.

Every command that writes is run against the three situations a user can put it in (each refused before any
work, in one line, exit 2, every file left as it was):
  A. the output folder holds the input (``-o DIR`` with ``DIR/input``), with --overwrite where it exists;
  B. the output folder is the user's own (a notes.txt, no mapfuse manifest), with --overwrite;
  C. the output is the input itself (``-o DIR/input``).
The inputs are copies of real files from ../shared/data; the commands are refused before they read them.
"""

from __future__ import annotations

import hashlib
import shutil
from pathlib import Path

import pytest

from mapfuse.cli.main import main

BUNNY = "stanford_bunny_scans/data/bun000.ply"
TUM = "evo_trajectories/fr2_desk_ORB.txt"
G2O = "laser2d_radish_freiburg_slam_eval/g2o/parking-garage.g2o"
LAS = "lidar_urban_las_pdal/sample_c.las"
IMAGES = "kitti_mono_2x51/KITTI_sequence_1/image_l"
CALIB = "kitti_mono_2x51/KITTI_sequence_1/calib.txt"


def _inputs(data_dir: Path, folder: Path) -> dict[str, str]:
    """Real files copied into ``folder``, by role."""
    folder.mkdir(parents=True, exist_ok=True)
    files = {"cloud": BUNNY, "cloud2": "stanford_bunny_scans/data/bun045.ply", "tum": TUM, "g2o": G2O,
             "las": LAS, "calib": CALIB}
    out = {}
    for role, rel in files.items():
        dst = folder / f"{role}{Path(rel).suffix}"
        shutil.copyfile(data_dir / rel, dst)
        out[role] = str(dst)
    images = folder / "images"
    images.mkdir()
    for p in sorted((data_dir / IMAGES).iterdir())[:3]:
        shutil.copyfile(p, images / p.name)
    out["images"] = str(images)
    out["img_a"], out["img_b"] = str(images / "000000.png"), str(images / "000001.png")
    tiles = folder / "tiles"
    tiles.mkdir()
    shutil.copyfile(data_dir / LAS, tiles / "t0.las")
    out["tiles"] = str(tiles)
    (folder / "chain.yaml").write_text("filters:\n  - voxel: {size: 0.01}\n")
    out["chain"] = str(folder / "chain.yaml")
    (folder / "sessions.yaml").write_text(
        f"sessions:\n  - {{name: a, map: {out['cloud']}, anchor: true}}\n  - {{name: b, map: {out['cloud2']}}}\n")
    out["sessions"] = str(folder / "sessions.yaml")
    return out


# command -> (argv builder from the inputs and the output path, the input that situation C names as output)
COMMANDS = {
    "georef": (lambda i, o: ["georef", "--reference", i["cloud"], "--moving", i["cloud2"], "--trajectory", i["tum"],
                             "-o", o, "--overwrite"], "cloud"),
    "map": (lambda i, o: ["map", i["g2o"], "-o", o, "--overwrite"], "g2o"),
    "localize": (lambda i, o: ["localize", i["g2o"], "--map", i["cloud"], "-o", o, "--overwrite"], "cloud"),
    "vo": (lambda i, o: ["vo", i["images"], "--calib", i["calib"], "-o", o, "--overwrite"], "images"),
    "eval": (lambda i, o: ["eval", i["tum"], i["tum"], "-o", o, "--overwrite"], "tum"),
    "filter": (lambda i, o: ["filter", i["cloud"], o, "--config", i["chain"]], "cloud"),
    "register": (lambda i, o: ["register", i["cloud2"], i["cloud"], "-o", o], "cloud"),
    "stereo": (lambda i, o: ["stereo", i["img_a"], i["img_b"], "--calib", i["calib"], "-o", o], "img_a"),
    "obstacles": (lambda i, o: ["obstacles", "--clouds", i["cloud"], "--poses", i["tum"], "-o", o, "--overwrite"],
                  "cloud"),
    "lod": (lambda i, o: ["lod", i["cloud"], "-o", o, "--overwrite"], "cloud"),
    "view --export": (lambda i, o: ["view", i["cloud"], "--lod-dir", i["lod_dir"], "--export", o, "--overwrite"],
                      "cloud"),
    "fuse": (lambda i, o: ["fuse", i["sessions"], "-o", o, "--overwrite"], "sessions"),
    "index": (lambda i, o: ["index", i["tiles"], "-o", o], "tiles"),
    "relpose": (lambda i, o: ["relpose", i["img_a"], i["img_b"], "--calib", i["calib"], "-o", o], "img_a"),
    "posegraph": (lambda i, o: ["posegraph", i["g2o"], "-o", o], "g2o"),
    "tiled filter": (lambda i, o: ["tiled", "filter", i["las"], "--config", i["chain"], "--halo", "1", "--tile-size",
                                      "20", "-o", o, "--overwrite"],
                     "las"),
    "tiled lod": (lambda i, o: ["tiled", "lod", i["las"], "--tile-size", "20", "-o", o, "--overwrite"], "las"),
}


def _snapshot(folder: Path) -> dict[str, str]:
    return {p.relative_to(folder).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def _refused(argv: list[str], capsys) -> str:
    capsys.readouterr()
    assert main([str(a) for a in argv]) == 2, argv
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    return err[0]


@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_no_command_replaces_an_input_or_a_users_folder(command, data_dir, tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    build, own_input = COMMANDS[command]
    work = tmp_path / "work"
    inputs = _inputs(data_dir, work)
    inputs["lod_dir"] = str(tmp_path / "lod")  # view: the octree is built elsewhere
    (work / "notes.txt").write_text("the user's own notes\n")
    user = tmp_path / "user"
    user.mkdir()
    (user / "notes.txt").write_text("not mapfuse's\n")
    before, before_user = _snapshot(work), _snapshot(user)

    folder_output = command not in ("filter", "register", "stereo", "index", "relpose", "posegraph")
    # A: the output folder holds the input
    message = _refused(build(inputs, str(work)), capsys)
    assert "input" in message or "is a folder" in message, message
    # B: a folder mapfuse did not write
    if folder_output:
        message = _refused(build(inputs, str(user)), capsys)
        assert "was not written by mapfuse" in message, message
    else:  # a single-file output given a folder
        assert "is a folder" in _refused(build(inputs, str(user)), capsys)
    # C: the output is the input itself
    message = _refused(build(inputs, inputs[own_input]), capsys)
    assert any(w in message for w in ("input", "is a file", "is a folder")), message

    assert _snapshot(work) == before and _snapshot(user) == before_user
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        ["work", "user"] + (["cache"] if (tmp_path / "cache").exists() else []))  # no output, no temporary left


def test_overwrite_replaces_an_earlier_mapfuse_set_only(data_dir, tmp_path, capsys):
    """The other side of the rule: --overwrite does replace a folder whose manifest shows mapfuse wrote it."""
    from mapfuse.io.outputs import verify_manifest

    cloud = data_dir / BUNNY
    out = tmp_path / "lod"
    assert main(["lod", str(cloud), "-o", str(out), "--budget", "5000"]) == 0
    first = verify_manifest(out)["created_utc"]
    assert "earlier mapfuse run" in _refused(["lod", str(cloud), "-o", str(out)], capsys)
    assert main(["lod", str(cloud), "-o", str(out), "--budget", "5000", "--overwrite"]) == 0
    assert verify_manifest(out)["files"] and (out / "metadata.json").is_file() and first
    mode = out.stat().st_mode & 0o777
    assert mode == 0o755 or mode == (0o777 & ~_umask() | 0o111) & 0o777, oct(mode)  # not mkdtemp's 0700


def _umask() -> int:
    import os

    m = os.umask(0o022)
    os.umask(m)
    return m
