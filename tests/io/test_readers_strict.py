"""Every reader defect of issue 13 as a regression test: the real files in ../shared/data, mutated as copies
in tmp_path, must raise one typed mapfuse error (never a raw exception, an abort or a silent wrong answer)."""

import os
import shutil
import struct

import numpy as np
import pytest

from mapfuse.cli.main import main
from mapfuse.core.errors import FileFormatError, InputError
from mapfuse.io import read_cloud, read_trajectory, read_transform, write_cloud
from mapfuse.io.pcd import read_pcd_viewpoint
from mapfuse.io.safe_yaml import load_yaml_file
from mapfuse.sensors.calibration import read_calibration, write_calibration


def _copy(src, dst):
    shutil.copyfile(src, dst)
    return dst


def _edit(path, old: bytes, new: bytes):
    raw = path.read_bytes()
    assert old in raw
    path.write_bytes(raw.replace(old, new, 1))
    return path


@pytest.fixture
def ply_binary(tmp_path, data_dir):
    return _copy(data_dir / "lidar_pair_koide_gicp/small_gicp/source.ply", tmp_path / "source.ply")


@pytest.fixture
def las(tmp_path, data_dir):
    return _copy(data_dir / "lidar_urban_las_pdal/sample_c.las", tmp_path / "sample_c.las")


# ---------------------------------------------------------------- PLY
def test_ply_binary_with_a_property_line_removed_is_refused(ply_binary):
    """On main this returned 69,792 garbage points."""
    header = ply_binary.read_bytes()[:400].decode("latin-1")
    line = next(ln for ln in header.splitlines() if ln.startswith("property") and ln.endswith(" z"))
    _edit(ply_binary, (line + "\n").encode(), b"")
    with pytest.raises(FileFormatError, match="longer than the header declares"):
        read_cloud(ply_binary)


def test_ply_lowered_count_and_longer_body_are_refused(ply_binary, tmp_path, data_dir):
    _edit(ply_binary, b"element vertex 69792", b"element vertex 69791")
    with pytest.raises(FileFormatError, match="longer"):
        read_cloud(ply_binary)
    longer = _copy(data_dir / "lidar_pair_koide_gicp/small_gicp/source.ply", tmp_path / "longer.ply")
    longer.write_bytes(longer.read_bytes() + b"\0" * 16)
    with pytest.raises(FileFormatError, match="longer"):
        read_cloud(longer)
    raised = _copy(data_dir / "lidar_pair_koide_gicp/small_gicp/source.ply", tmp_path / "raised.ply")
    _edit(raised, b"element vertex 69792", b"element vertex 4000000000")
    with pytest.raises(FileFormatError, match="truncated"):
        read_cloud(raised)


def test_ply_ascii_lowered_count_is_refused(tmp_path, data_dir):
    p = _copy(data_dir / "stanford_bunny_scans/reconstruction/bun_zipper_res4.ply", tmp_path / "b.ply")
    assert len(read_cloud(p)) == 453
    _edit(p, b"element vertex 453", b"element vertex 452")
    with pytest.raises(FileFormatError, match="ascii body has"):
        read_cloud(p)


# ---------------------------------------------------------------- PCD
def test_pcd_lowered_count_longer_body_and_bad_ascii_lines(tmp_path, data_dir):
    src = data_dir / "lidar_pair_koide_gicp/fast_gicp/251370668.pcd"
    low = _edit(_copy(src, tmp_path / "low.pcd"), b"POINTS 69088", b"POINTS 69087")
    with pytest.raises(FileFormatError, match="WIDTH x HEIGHT"):
        read_cloud(low)
    low = _edit(low, b"WIDTH 69088", b"WIDTH 69087")
    with pytest.raises(FileFormatError, match="longer than declared"):
        read_cloud(low)
    cloud = read_cloud(src).select(np.arange(50))
    write_cloud(tmp_path / "a.pcd", cloud, binary=False)
    lines = (tmp_path / "a.pcd").read_text().splitlines()
    data_start = lines.index("DATA ascii") + 1
    lines[data_start + 1] = lines[data_start + 1] + " 7.5"  # 5 values after a line with 4
    (tmp_path / "a.pcd").write_text("\n".join(lines) + "\n")
    with pytest.raises(FileFormatError, match=rf"a.pcd:{data_start + 2}: 5 values, expected 4"):
        read_cloud(tmp_path / "a.pcd")


def test_pcd_binary_compressed_round_trip_and_viewpoint(tmp_path, data_dir):
    from mapfuse.core import transforms as tf

    cloud = read_cloud(data_dir / "lidar_pair_koide_gicp/fast_gicp/251370668.pcd")
    T_cloud_sensor = tf.make_transform(tf.so3_exp(np.array([0.1, -0.2, 0.3])), [1.5, -2.0, 0.7])
    out = tmp_path / "c.pcd"
    write_cloud(out, cloud, pcd_mode="binary_compressed", viewpoint=T_cloud_sensor)
    assert b"DATA binary_compressed" in out.read_bytes()[:600]
    back = read_cloud(out)
    assert np.array_equal(back.points, cloud.points) and np.array_equal(back.intensity, cloud.intensity)
    assert np.allclose(read_pcd_viewpoint(out), T_cloud_sensor)
    assert out.stat().st_size < 0.9 * len(cloud) * 32  # LZF shrinks the real scan's float64 columns
    raw = out.read_bytes()
    body = raw.index(b"DATA binary_compressed\n") + len(b"DATA binary_compressed\n")
    csize, usize = struct.unpack_from("<II", raw, body)
    cut = raw[:body] + struct.pack("<II", csize - 100, usize) + raw[body + 8:body + 8 + csize - 100]
    out.write_bytes(cut)  # a stream that ends early: the decoder must say so, not return short columns
    with pytest.raises(FileFormatError, match="corrupt LZF"):
        read_cloud(out)
    # POINTS / WIDTH and the unpacked-size word raised together to 10^8 points (3.2 GB): consistent, but more
    # than 88x the LZF bytes: refused before the output buffer is allocated
    head = raw[:body].decode("ascii")
    n = len(cloud)
    head = head.replace(f"WIDTH {n}\n", "WIDTH 100000000\n").replace(f"POINTS {n}\n", "POINTS 100000000\n")
    huge = 100_000_000 * (usize // n)
    out.write_bytes(head.encode() + struct.pack("<II", csize, huge) + raw[body + 8:])
    with pytest.raises(FileFormatError, match="more than its .* LZF bytes can unpack to"):
        read_cloud(out)


# ---------------------------------------------------------------- NPY / KITTI bin
def test_npy_and_kitti_bin_sizes_must_match(tmp_path, data_dir):
    cloud = read_cloud(data_dir / "lidar_pair_koide_gicp/fast_gicp/251370668.pcd")
    write_cloud(tmp_path / "c.npy", cloud)
    p = tmp_path / "c.npy"
    p.write_bytes(p.read_bytes() + b"\0" * 32)
    with pytest.raises(FileFormatError, match="longer than its header"):
        read_cloud(p)
    p.write_bytes(p.read_bytes()[:-1000])
    with pytest.raises(FileFormatError, match="truncated"):
        read_cloud(p)
    raw = bytearray(p.read_bytes())
    raw[6] = 3  # version 3.0: a 4-byte header length of ~660 MB, which numpy would allocate (found by fuzzing)
    p.write_bytes(bytes(raw))
    with pytest.raises(FileFormatError, match="header length"):
        read_cloud(p)
    write_cloud(tmp_path / "c.bin", cloud)
    b = tmp_path / "c.bin"
    assert len(read_cloud(b)) == len(cloud)
    b.write_bytes(b.read_bytes() + b"\0" * 8)  # 8 more bytes: still a multiple of 4, not of 16
    with pytest.raises(FileFormatError, match="multiple of 16"):
        read_cloud(b)


# ---------------------------------------------------------------- LAS / LAZ
def _poke(path, offset, fmt, value):
    raw = bytearray(path.read_bytes())
    struct.pack_into(fmt, raw, offset, value)
    path.write_bytes(bytes(raw))


def test_las_impossible_headers_are_refused_before_reading(las, tmp_path):
    cases = {"vlrs": (100, "<I", 2**32 - 1, "VLRs"), "count": (107, "<I", 10**8, "truncated"),
             "scale": (139, "<d", 0.0, "scales"), "nan offset": (155, "<d", float("nan"), "offsets")}
    for name, (offset, fmt, value, message) in cases.items():
        p = _copy(las, tmp_path / f"{name}.las")
        _poke(p, offset, fmt, value)
        with pytest.raises(FileFormatError, match=message):
            read_cloud(p)
    trunc = _copy(las, tmp_path / "trunc.las")
    trunc.write_bytes(trunc.read_bytes()[:60000])  # on main: 1,742 of 14,408 points and a log line
    with pytest.raises(FileFormatError, match="truncated"):
        read_cloud(trunc)
    longer = _copy(las, tmp_path / "longer.las")
    longer.write_bytes(longer.read_bytes() + b"\0" * 34)
    with pytest.raises(FileFormatError, match="longer"):
        read_cloud(longer)


def test_laz_with_a_byte_deleted_is_refused_without_allocating(las, tmp_path):
    """On main the LAZ decoder allocated 36 GB and aborted the process; in a subprocess so an abort fails
    this test instead of ending the test run."""
    import subprocess
    import sys

    laz = tmp_path / "c.laz"
    write_cloud(laz, read_cloud(las))
    assert len(read_cloud(laz)) == 14408
    raw = laz.read_bytes()
    bad = tmp_path / "bad.laz"
    bad.write_bytes(raw[:1000] + raw[1001:])
    code = ("import resource, sys; resource.setrlimit(resource.RLIMIT_AS, (2 << 30, 2 << 30));"
            "from mapfuse.io import read_cloud; from mapfuse.core.errors import FileFormatError\n"
            f"try:\n read_cloud({str(bad)!r}); print('READ')\nexcept FileFormatError as e: print('REFUSED', e)")
    env = dict(os.environ, PYTHONPATH=str(__import__("pathlib").Path(__file__).parents[2] / "src"))
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, env=env)
    assert run.returncode == 0, run.stderr[-500:]
    assert run.stdout.startswith("REFUSED") and "chunk table" in run.stdout


# ---------------------------------------------------------------- text
def test_xyz_bom_header_rule_and_underscores(tmp_path):
    """Synthetic text on purpose: the data folder holds no XYZ files; each case is one line of text."""
    p = tmp_path / "c.xyz"
    p.write_bytes("\ufeff1 2 3\n4 5 6\n".encode("utf-8"))
    assert len(read_cloud(p)) == 2  # on main the BOM made the first point a "header"
    p.write_text("1 2 x3\n4 5 6\n")
    with pytest.raises(FileFormatError, match=r"c.xyz:1: non-numeric value 'x3'"):
        read_cloud(p)
    p.write_text("x y z\n1 2 3\n4 5 6\n")
    assert len(read_cloud(p)) == 2
    p.write_text("1 2 3\n1_000 2 3\n")
    with pytest.raises(FileFormatError, match=r"c.xyz:2: non-numeric value '1_000'"):
        read_cloud(p)
    p.write_text("1 2 3\n4 5 6 7 8\n")
    with pytest.raises(FileFormatError, match=r"c.xyz:2: 5 columns"):
        read_cloud(p)


# ---------------------------------------------------------------- trajectories / transforms
def test_quaternion_norms_off_by_more_than_one_percent_are_refused(tmp_path, data_dir, monkeypatch):
    src = data_dir / "evo_trajectories/freiburg1_xyz-rgbdslam_drift_short.txt"
    lines = src.read_text().splitlines()
    i = next(k for k, ln in enumerate(lines) if ln.strip() and not ln.startswith("#"))
    for factor in (1e-6, 1000.0):
        v = lines[i].split()
        v[4:8] = [repr(float(x) * factor) for x in v[4:8]]
        p = tmp_path / f"t{factor}.txt"
        p.write_text("\n".join(lines[:i] + [" ".join(v)] + lines[i + 1:]) + "\n")
        with pytest.raises(FileFormatError, match=rf":{i + 1}: quaternion norm .* MAPFUSE_QUATERNION_TOLERANCE"):
            read_trajectory(p)
    monkeypatch.setenv("MAPFUSE_QUATERNION_TOLERANCE", "inf")
    assert len(read_trajectory(p)) == len(read_trajectory(src))


def test_folders_and_missing_files_are_typed_errors(tmp_path):
    for reader in (read_trajectory, read_transform, read_cloud, load_yaml_file, read_calibration):
        with pytest.raises(InputError):
            reader(tmp_path if reader is not read_trajectory else tmp_path / "x.tum")
    (tmp_path / "d.tum").mkdir()
    with pytest.raises(FileFormatError, match="is a folder"):
        read_trajectory(tmp_path / "d.tum")
    (tmp_path / "T.txt").write_text("1 0 0 1_0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n")
    with pytest.raises(FileFormatError, match="underscore"):
        read_transform(tmp_path / "T.txt")


def test_deep_yaml_is_refused_without_recursion_error(tmp_path):
    """Synthetic: a hostile config of 100,000 nested lists (on main: RecursionError)."""
    p = tmp_path / "deep.yaml"
    p.write_text("a: " + "[" * 100000 + "]" * 100000 + "\n")
    with pytest.raises(FileFormatError, match="nested deeper"):
        load_yaml_file(p)
    p.write_text("a: &x [1, 2]\n" + "".join(f"b{i}: *x\n" for i in range(300)))
    with pytest.raises(FileFormatError, match="aliases"):
        load_yaml_file(p)


# ---------------------------------------------------------------- calibrations
@pytest.mark.parametrize("old,new,message", [
    (b"Camera.fx: 707.0912", b"Camera.fx: .nan", "NaN or inf"),
    (b"Camera.fx: 707.0912", b"Camera.fx: 0.0", "focal|unusable"),
    (b"Camera.bf: ", b"Camera.bf: 0.0 #", "baseline is zero"),
    (b"Camera.bf: ", b"Camera.bf: 1e308 #", r"baseline 1.41e\+305 is no rig's"),  # on main: an inf baseline
])
def test_kitti_calibration_values_are_validated(tmp_path, data_dir, old, new, message):
    p = _copy(data_dir / "kitti_odometry_06_frames_pyslam/KITTI04-12.yaml", tmp_path / "k.yaml")
    _edit(p, old, new)
    with pytest.raises(InputError, match=message):
        read_calibration(p)


def test_mapfuse_calibration_rotation_and_distortion_are_validated(tmp_path, data_dir):
    import yaml

    calib = read_calibration(data_dir / "euroc_V1_01_micro/mav0/cam0/sensor.yaml")
    write_calibration(tmp_path / "c.yaml", calib)
    good = yaml.safe_load((tmp_path / "c.yaml").read_text())
    assert read_calibration(tmp_path / "c.yaml").baseline == pytest.approx(calib.baseline)
    for key, value, message in (("R", (2 * np.eye(3)).tolist(), "not orthonormal"), ("D1", [0.1], "distortion"),
                                ("T", [0.0, 0.0, 0.0], "baseline is zero"),
                                ("T", [1e308, 0.0, 0.0], "baseline 1e\\+308 is no rig's"),
                                ("D1", [], r"0 distortion coefficients.*write \[0, 0, 0, 0\]")):
        bad = dict(good, **{key: value})
        (tmp_path / "bad.yaml").write_text(yaml.safe_dump(bad))
        with pytest.raises(InputError, match=message):
            read_calibration(tmp_path / "bad.yaml")


# ---------------------------------------------------------------- filter chains
@pytest.mark.parametrize("chain", ["plane_fitting: {k: 0}", "statistical_outlier: {k: -1}",
                                   "voxel: {size: .nan}", "radius_outlier: {min_neighbors: 2.5}",
                                   "statistical_outlier: {k: .nan}", "keep_closest: {n: .inf}"])
def test_filter_chain_bad_parameters_exit_2_naming_the_key(tmp_path, data_dir, capsys, chain):
    """On main k=0 / k=-1 aborted the process (SIGABRT) inside the neighbour search."""
    (tmp_path / "f.yaml").write_text(f"filters:\n  - {chain}\n")
    src = data_dir / "stanford_bunny_scans/reconstruction/bun_zipper_res3.ply"
    rc = main(["filter", str(src), str(tmp_path / "out.ply"), "--config", str(tmp_path / "f.yaml")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1
    key = chain.split("{")[1].split(":")[0]
    assert f"{key}=" in err[0]
    assert not (tmp_path / "out.ply").exists()


@pytest.mark.parametrize("text,message", [
    ("filters: 5\n", "'filters' must be a list of filters, not int 5"),  # on main: internal error TypeError
    ("filters:\n  - voxel: {size: 0.004}\nfilters:\n  - voxel: {size: 0.04}\n", ":3: duplicate key 'filters'"),
    ("filters:\n  - voxel: {size: 0.004, size: 0.04}\n", ":2: duplicate key 'size'"),
])
def test_filter_chain_structure_errors_exit_2_naming_the_key(tmp_path, data_dir, capsys, text, message):
    (tmp_path / "f.yaml").write_text(text)
    src = data_dir / "stanford_bunny_scans/reconstruction/bun_zipper_res3.ply"
    rc = main(["filter", str(src), str(tmp_path / "out.ply"), "--config", str(tmp_path / "f.yaml")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and message in err[0], err
    assert not (tmp_path / "out.ply").exists()


# ---------------------------------------------------------------- duplicate keys, every YAML
def test_duplicate_yaml_keys_are_refused_in_calibrations_and_configs(tmp_path, data_dir):
    """PyYAML keeps the last of two equal keys without a word: an edited copy of Camera.fx silently won."""
    p = _copy(data_dir / "kitti_odometry_06_frames_pyslam/KITTI04-12.yaml", tmp_path / "k.yaml")
    lines = p.read_text().splitlines()
    i = next(k for k, ln in enumerate(lines) if ln.startswith("Camera.fx:"))
    p.write_text("\n".join(lines[:i + 1] + ["Camera.fx: 500.0"] + lines[i + 1:]) + "\n")
    for reader in (read_calibration, load_yaml_file):
        with pytest.raises(FileFormatError, match=rf"k.yaml:{i + 2}: duplicate key 'Camera.fx'"):
            reader(p)
    euroc = tmp_path / "mav0"
    shutil.copytree(data_dir / "euroc_V1_01_micro/mav0/cam0", euroc / "cam0", ignore=shutil.ignore_patterns("data"))
    shutil.copytree(data_dir / "euroc_V1_01_micro/mav0/cam1", euroc / "cam1", ignore=shutil.ignore_patterns("data"))
    assert read_calibration(euroc / "cam0/sensor.yaml").baseline == pytest.approx(0.110, abs=1e-3)
    (euroc / "cam1/sensor.yaml").write_text((euroc / "cam1/sensor.yaml").read_text() + "rate_hz: 30\n")
    with pytest.raises(FileFormatError, match="duplicate key 'rate_hz'"):
        read_calibration(euroc / "cam0/sensor.yaml")


def test_euroc_empty_distortion_list_is_refused(tmp_path, data_dir):
    """An empty list was read as zero distortion: EuRoC's k1 = -0.28 lens rectified as a pinhole."""
    euroc = tmp_path / "mav0"
    for cam in ("cam0", "cam1"):
        shutil.copytree(data_dir / f"euroc_V1_01_micro/mav0/{cam}", euroc / cam, ignore=shutil.ignore_patterns("data"))
    text = (euroc / "cam0/sensor.yaml").read_text()
    line = next(ln for ln in text.splitlines() if ln.startswith("distortion_coefficients:"))
    (euroc / "cam0/sensor.yaml").write_text(text.replace(line, "distortion_coefficients: []"))
    with pytest.raises(InputError, match=r"left camera has 0 distortion coefficients.*\[0, 0, 0, 0\]"):
        read_calibration(euroc / "cam0/sensor.yaml")
    (euroc / "cam0/sensor.yaml").write_text(text.replace(line, ""))
    with pytest.raises(FileFormatError, match="lacks 'distortion_coefficients'"):
        read_calibration(euroc / "cam0/sensor.yaml")


# ---------------------------------------------------------------- header counts below the data
def test_las_and_laz_with_a_lowered_or_raised_point_count_are_refused(las, tmp_path):
    """On main a LAZ whose header count was lowered by one gave 14,407 of 14,408 points without a word."""
    low = _copy(las, tmp_path / "low.las")
    _poke(low, 107, "<I", 14407)
    with pytest.raises(FileFormatError, match="longer than its 14407 points"):
        read_cloud(low)
    laz = tmp_path / "c.laz"
    write_cloud(laz, read_cloud(las))
    assert len(read_cloud(laz)) == 14408
    for count, message in ((14407, "compressed data holds more"), (7000, "compressed data holds more"),
                           (14409, "compressed data ends before")):
        p = _copy(laz, tmp_path / f"{count}.laz")
        _poke(p, 107, "<I", count)
        with pytest.raises(FileFormatError, match=f"header says {count} points, .*{message}"):
            read_cloud(p)


# ---------------------------------------------------------------- poses
def test_kitti_rotation_off_by_0_008_is_refused_with_its_line(tmp_path, data_dir):
    src = data_dir / "evo_trajectories/KITTI_00_gt.txt"
    lines = src.read_text().splitlines()[:50]
    row = np.array(lines[10].split(), float)
    row[0] *= 1.004  # |R^T R - I| = 0.008: inside the old 0.01 tolerance
    lines[10] = " ".join(f"{v:.9e}" for v in row)
    (tmp_path / "k.kitti").write_text("\n".join(lines) + "\n")
    with pytest.raises(FileFormatError, match=r"k.kitti:11: the rotation block is not orthonormal .*0.00801"):
        read_trajectory(tmp_path / "k.kitti")
    assert len(read_trajectory(data_dir / "evo_trajectories/KITTI_00_ORB.txt")) == 4541  # real ones: <= 1.3e-6


def test_two_records_spliced_into_one_line_are_refused_with_its_line(tmp_path, data_dir):
    src = data_dir / "evo_trajectories/freiburg1_xyz-rgbdslam_drift_short.txt"
    lines = src.read_text().splitlines()
    i = [k for k, ln in enumerate(lines) if ln.strip() and not ln.startswith("#")][3]
    (tmp_path / "t.tum").write_text("\n".join(lines[:i] + [lines[i] + " " + lines[i + 1]] + lines[i + 2:]) + "\n")
    with pytest.raises(FileFormatError, match=rf"t.tum:{i + 1}: 16 columns, expected 8"):
        read_trajectory(tmp_path / "t.tum")
    csv = (data_dir / "evo_trajectories/V102_groundtruth.csv").read_text().splitlines()
    (tmp_path / "g.csv").write_text("\n".join(csv[:5] + [csv[5] + "," + csv[6]] + csv[7:]) + "\n")
    with pytest.raises(FileFormatError, match=r"g.csv:6: 34 columns where line 2 has 17"):
        read_trajectory(tmp_path / "g.csv")


def test_g2o_non_finite_value_is_named(tmp_path, data_dir):
    from mapfuse.mapping.posegraph import read_posegraph

    p = _copy(data_dir / "laser2d_radish_freiburg_slam_eval/g2o/parking-garage.g2o", tmp_path / "g.g2o")
    _edit(p, b"VERTEX_SE3:QUAT 1 4.15448 -0.0665288", b"VERTEX_SE3:QUAT 1 4.15448 nan")
    with pytest.raises(FileFormatError, match=r"g.g2o:2: VERTEX_SE3:QUAT value 2 after the ids is 'nan', not a finite"):
        read_posegraph(p)


# ---------------------------------------------------------------- missing files: one check, every reader
def test_every_reader_says_no_such_file(tmp_path):
    from mapfuse.eval.relations import read_relations
    from mapfuse.io.las import read_las_geo
    from mapfuse.mapping.posegraph import read_posegraph
    from mapfuse.mapping.sources.sequences import read_carmen
    from mapfuse.vo.images import load_calibration

    readers = (read_cloud, read_las_geo, read_trajectory, read_transform, load_yaml_file, read_calibration,
               load_calibration, read_posegraph, read_carmen, read_relations)
    for reader in readers:
        with pytest.raises(FileFormatError, match="missing.txt: no such"):
            reader(tmp_path / "missing.txt")


def test_georef_missing_las_reference_is_no_such_file_exit_2(tmp_path, data_dir, capsys):
    """On main: "internal error: FileNotFoundError", exit 1 (a missing .ply was already exit 2)."""
    moving = data_dir / "stanford_bunny_scans/reconstruction/bun_zipper_res3.ply"
    traj = data_dir / "evo_trajectories/freiburg1_xyz-rgbdslam_drift_short.txt"
    rc = main(["georef", "--reference", str(tmp_path / "missing.las"), "--moving", str(moving), "--trajectory",
               str(traj), "-o", str(tmp_path / "out")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "missing.las: no such LAS/LAZ file" in err[0], err
    assert not (tmp_path / "out").exists()
