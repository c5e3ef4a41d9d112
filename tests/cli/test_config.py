"""The typed config tree: wrong types, ranges and keys are refused at load with one line naming the key;
the pipeline fills only what the user left None and reports what it derived; `mapfuse defaults` is the
models' own dump and loads back."""

import json

import numpy as np
import pytest
import yaml

from mapfuse.cli.main import main
from mapfuse.config import MapfuseConfig, defaults, load_config
from mapfuse.core.errors import InputError
from mapfuse.io import write_cloud, write_trajectory
from mapfuse.jobs.georef import GeorefConfig
from mapfuse.registration import FineConfig, GlobalConfig, register_coarse_to_fine


@pytest.mark.parametrize("make,key", [
    (lambda: GlobalConfig(voxel_size="abc"), "GlobalConfig.voxel_size"),
    (lambda: GlobalConfig(scale_range=(100.0, 0.01)), "GlobalConfig.scale_range"),
    (lambda: GlobalConfig(max_points=-5), "GlobalConfig.max_points"),
    (lambda: GlobalConfig(min_overlap=1.5), "GlobalConfig.min_overlap"),
    (lambda: FineConfig(k_neighbors="20"), "FineConfig.k_neighbors"),
    (lambda: FineConfig(max_iterations=0), "FineConfig.max_iterations"),
    (lambda: FineConfig(method="magic"), "FineConfig.method"),
    (lambda: FineConfig(kernel="blur"), "FineConfig.kernel"),
    (lambda: FineConfig(voxel_size=float("nan")), "FineConfig.voxel_size"),
    (lambda: FineConfig(num_threads=-1), "FineConfig.num_threads"),
    (lambda: FineConfig(bogus=1), "'bogus'"),
    (lambda: GeorefConfig(global_config={"max_points": -5}), "GeorefConfig.global_config.max_points"),
    (lambda: GeorefConfig(fine_config={"k_neighbors": "20"}), "GeorefConfig.fine_config.k_neighbors"),
    (lambda: GeorefConfig(units_per_metre=0), "GeorefConfig.units_per_metre"),
    (lambda: load_config({"fine": {"kernel_scale": -1}}), "fine.kernel_scale"),
    (lambda: load_config({"odometer": {}}), "'odometer'"),
])
def test_bad_values_raise_one_line_naming_the_key(make, key):
    with pytest.raises(InputError) as info:
        make()
    msg = str(info.value)
    assert key in msg and "\n" not in msg, msg


def test_replace_validates_too():
    from dataclasses import replace

    with pytest.raises(InputError, match="FineConfig.max_correspondence_distance"):
        replace(FineConfig(), max_correspondence_distance=-1.0)


def test_georef_fine_config_method_is_used_and_a_conflict_is_refused():
    assert GeorefConfig(fine_config={"method": "p2p"}).fine().method == "p2p"
    assert GeorefConfig(fine_method="plane2plane").fine().method == "plane2plane"
    with pytest.raises(InputError, match="disagree"):
        GeorefConfig(fine_method="plane2plane", fine_config={"method": "p2p"})


def test_defaults_are_the_models_dump_and_load_back(capsys):
    assert main(["defaults"]) == 0
    dumped = yaml.safe_load(capsys.readouterr().out)
    assert dumped == defaults()
    assert set(dumped) == {"fine", "global", "georef", "vo", "obstacles", "lod", "mapping", "anchor", "pipeline"}
    tree = load_config(dumped)
    assert isinstance(tree, MapfuseConfig)
    assert tree.global_ == GlobalConfig() and tree.fine == FineConfig()
    # georef's registration stages are printed in full, and read back they are the stages' defaults
    g = dumped["georef"]
    assert set(g["global_config"]) == set(dumped["global"]) and "voxel_size" in g["fine_config"]
    assert tree.georef.fine() == GeorefConfig().fine() and "method" not in g["fine_config"]
    from mapfuse.core.typed_config import config_from_dict

    assert config_from_dict(GlobalConfig, tree.georef.global_config) == GlobalConfig()
    edited = GeorefConfig(**{**g, "fine_method": "p2plane"})  # the printed file, one setting changed
    assert edited.fine().method == "p2plane"
    from mapfuse.lod.config import LodConfig
    from mapfuse.maps.config import ObstacleConfig
    from mapfuse.vo.config import VOConfig

    assert tree.vo == VOConfig() and tree.obstacles == ObstacleConfig() and tree.lod == LodConfig()
    from mapfuse.mapping.config import MapConfig

    assert tree.mapping == MapConfig()
    # every value derived from the data is None in the defaults
    assert dumped["fine"]["voxel_size"] is None and dumped["global"]["voxel_size"] is None
    # one way to every branch: `mapfuse defaults X` for each of them, the same as its part of the tree
    from mapfuse.cli.defaults import SECTIONS
    from mapfuse.config import BRANCHES

    assert set(SECTIONS) == set(BRANCHES)
    for section in SECTIONS:
        assert main(["defaults", section]) == 0
        assert yaml.safe_load(capsys.readouterr().out) == dumped[section]


def test_pipeline_keeps_what_the_user_set_and_reports_what_it_derived(bunny_pair):
    src, tgt, _ = bunny_pair
    user = FineConfig(method="p2plane", pyramid_levels=1, kernel="none", voxel_size=0.003,
                      max_correspondence_distance=0.008)
    r = register_coarse_to_fine(src.points, tgt.points, with_scale=False, fine_config=user)
    assert r.fine_result.voxel_size == 0.003 and r.fine_result.max_correspondence_distance == 0.008
    for key in ("fine.pyramid_levels", "fine.kernel", "fine.voxel_size", "fine.max_correspondence_distance"):
        assert key not in r.derived
    left = register_coarse_to_fine(src.points, tgt.points, with_scale=False, fine_config=FineConfig(method="p2plane"))
    assert left.derived["fine.pyramid_levels"] == 3 and left.derived["fine.kernel"] == "cauchy"
    assert left.derived["fine.voxel_size"] == pytest.approx(left.global_result.voxel_size_target / 2)
    assert left.derived["fine.k_neighbors"] == 20  # the method's own k (FGICP takes 10), not the user's
    assert "fine.k_neighbors" not in register_coarse_to_fine(
        src.points, tgt.points, with_scale=False, fine_config=FineConfig(method="p2plane", k_neighbors=15)).derived
    assert "derived" in json.loads(json.dumps(left.to_dict()))
    gicp = register_coarse_to_fine(src.points, tgt.points, with_scale=False, fine_config=FineConfig(method="gicp"))
    # rigid GICP derives small_gicp's plane covariances and their k = 10, and says so
    assert gicp.derived["fine.gicp_covariance"] == "plane" and gicp.derived["fine.k_neighbors"] == 10


def test_cli_bad_config_files_fail_fast_naming_the_key(tmp_path, data_dir, capsys):
    bunny = data_dir / "stanford_bunny_scans/data/bun000.ply"
    from mapfuse.core import transforms as tf
    from mapfuse.core.trajectory import Trajectory
    from mapfuse.io import read_cloud

    c = read_cloud(bunny)
    write_cloud(tmp_path / "ref.ply", c)
    centre = c.points.mean(axis=0)
    write_trajectory(tmp_path / "t.tum", Trajectory(np.arange(3.0), np.tile(tf.translation_matrix(centre), (3, 1, 1))))
    args = ["georef", "--reference", str(tmp_path / "ref.ply"), "--moving", str(bunny), "--trajectory",
            str(tmp_path / "t.tum")]
    cases = {
        "fine_config: {k_neighbors: \"20\"}\n": "fine_config.k_neighbors",
        "global_config: {max_points: -5}\n": "global_config.max_points",
        "global_config: {scale_range: [100, 0.01]}\n": "scale_range",
        "fine_method: p2plane\nfine_config: {method: p2p}\n": "disagree",
        "min_fitness: high\n": "min_fitness",
    }
    for k, (text, key) in enumerate(cases.items()):
        (tmp_path / f"c{k}.yaml").write_text(text)
        out = tmp_path / f"out{k}"
        assert main(args + ["--config", str(tmp_path / f"c{k}.yaml"), "-o", str(out)]) == 2, text
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and key in err[0] and "Traceback" not in err[0], err
        assert not out.exists()


def test_numpy_scalars_are_accepted_where_python_ones_are():
    cfg = FineConfig(max_iterations=np.int64(30), with_scale=np.bool_(True), voxel_size=np.float64(0.25))
    assert cfg.max_iterations == 30 and cfg.with_scale is True and cfg.voxel_size == 0.25
    with pytest.raises(InputError, match="FineConfig.k_neighbors: expected an integer"):
        FineConfig(k_neighbors=10.5)


@pytest.mark.parametrize("branch,bad,says", [
    ("lod", {"node_budgt": 3}, "cfg.yaml.lod: unknown key 'node_budgt'"),
    ("lod", {"node_budget": 0}, "cfg.yaml.lod.node_budget: Input should be greater than or equal to 1"),
    ("lod", {"gapfill_grid_bits": 9}, "gapfill_grid_bits (9) <= voxel_grid_bits (7)"),
    ("obstacles", {"resolution": 0}, "cfg.yaml.obstacles.resolution: Input should be greater than 0"),
    ("obstacles", {"up": "z"}, "cfg.yaml.obstacles.up: unknown up 'z'"),
    ("obstacles", {"tile_size": "500"}, "cfg.yaml.obstacles.tile_size: expected an integer"),
    ("obstacles", {"min_depth": 9.0}, "need min_depth < max_depth"),
    ("obstacles", {"stripe": [0.5, -0.5]}, "stripe must be [lo, hi] with lo < hi"),
])
def test_lod_and_obstacle_branches_load_through_the_one_loader(branch, bad, says):
    """The LOD and obstacle configs are pydantic branches of the tree: a bad key or value in a YAML file is
    one line naming it, from the same loader as every other branch (they had loaders of their own)."""
    with pytest.raises(InputError) as err:
        load_config({branch: bad}, "cfg.yaml")
    line = str(err.value)
    assert says in line and "\n" not in line


def test_lod_and_obstacle_flat_files_and_flags_use_the_same_checks():
    from mapfuse.lod.config import LodConfig
    from mapfuse.maps.config import ObstacleConfig

    assert ObstacleConfig.from_dict({"resolution": 10}, tile_size=200).tile_size == 200
    assert LodConfig.from_dict({"voxel_grid_bits": 6}, node_budget=5000).node_budget == 5000
    with pytest.raises(InputError, match="^obst.yaml: unknown key 'resolutoin'"):
        ObstacleConfig.from_dict({"resolutoin": 10}, "obst.yaml")
    with pytest.raises(InputError, match="lod.yaml.node_budget"):
        LodConfig.from_dict({}, "lod.yaml", node_budget=-1)
