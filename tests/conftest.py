"""Shared fixtures. Real data comes from ../shared/data (or $MAPFUSE_DATA); under CI=true its absence fails."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from mapfuse.core import transforms as tf

REPO = Path(__file__).resolve().parents[1]


def _data_root() -> Path:
    return Path(os.environ.get("MAPFUSE_DATA", REPO.parent / "shared" / "data"))


@pytest.fixture(scope="session")
def data_dir() -> Path:
    root = _data_root()
    if not root.is_dir():
        msg = f"real test data not found at {root} (set MAPFUSE_DATA)"
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail(msg)
        pytest.skip(msg)
    return root


def bunny_pose(data_dir: Path, name: str) -> np.ndarray:
    """T_world_scan from bun.conf (the conjugate-quaternion convention of its README)."""
    from mapfuse.io.datasets import read_bunny_conf

    return read_bunny_conf(data_dir / "stanford_bunny_scans/data/bun.conf")[name]


def bunny_gt(data_dir: Path, source: str, target: str) -> np.ndarray:
    """T_target_source between two bunny scans."""
    return tf.invert(bunny_pose(data_dir, target)) @ bunny_pose(data_dir, source)


@pytest.fixture(scope="session")
def bunny_pair(data_dir):
    from mapfuse.io import read_cloud

    d = data_dir / "stanford_bunny_scans/data"
    return read_cloud(d / "bun045.ply"), read_cloud(d / "bun000.ply"), bunny_gt(data_dir, "bun045.ply", "bun000.ply")


@pytest.fixture(scope="session")
def lidar_pair(data_dir):
    from mapfuse.io import read_cloud

    d = data_dir / "lidar_pair_koide_gicp/small_gicp"
    return read_cloud(d / "source.ply"), read_cloud(d / "target.ply"), np.loadtxt(d / "T_target_source.txt")


@pytest.fixture(scope="session")
def environment(lidar_pair):
    """The outdoor LiDAR pair fused in the target frame: the real geometry the 3D tests cut scans from."""
    src, tgt, T = lidar_pair
    return np.vstack([tgt.points, tf.apply(T, src.points)])


@pytest.fixture(scope="session")
def bunny_side_union(data_dir):
    """The side scans fused in bun000's frame with the reference poses: a 'ground' map of the bunny."""
    from mapfuse.core.cloud import PointCloud
    from mapfuse.io import read_cloud

    d = data_dir / "stanford_bunny_scans/data"
    T0 = tf.invert(bunny_pose(data_dir, "bun000.ply"))
    names = ["bun000.ply", "bun045.ply", "bun090.ply", "bun180.ply", "bun270.ply", "bun315.ply"]
    return PointCloud(np.vstack([tf.apply(T0 @ bunny_pose(data_dir, n), read_cloud(d / n).points) for n in names]))


@pytest.fixture(scope="session")
def demo_output(tmp_path_factory) -> tuple[Path, str]:
    """`mapfuse demo -o DIR` run once per session (synthetic by design: the demo needs no data): the output
    folder and what the command printed."""
    import contextlib
    import io

    from mapfuse.cli.main import main

    out = tmp_path_factory.mktemp("demo") / "demo"
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = main(["demo", "-o", str(out)])
    assert rc == 0
    return out, buf.getvalue()


CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--no-sandbox", "--use-gl=swiftshader", "--enable-unsafe-swiftshader",
                 "--disable-background-networking", "--disable-component-update"]


@pytest.fixture(scope="session")
def chromium_browser():
    """One headless Debian Chromium (Playwright, WebGL2 on SwiftShader) per session: Playwright's sync API
    drives one at a time. Skips where chromium is not installed, fails under CI=true."""
    if not os.path.exists(CHROMIUM):
        msg = f"{CHROMIUM} missing (apt-get install -y chromium)"
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail(msg)
        pytest.skip(msg)
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        yield b
        b.close()


# The fast tier (`pytest -m "not slow"`) leaves out the tests marked here as slow. Measured with --durations on
# this 2-core machine under load (full suite 46 min at load 8; about 12 min idle): every test over 5 s there,
# and every test that needs one of the fixtures that take tens of seconds to build (those alone cost minutes,
# whichever test builds them first). A test module may mark more itself with @pytest.mark.slow.
HEAVY_FIXTURES = {"bunny_side_union", "tracked", "aces_mapped", "fused", "fleet", "one_by_one", "bunny_map",
                  "demo_output", "site_10m", "chromium_browser", "mono_runs"}
SLOW_TESTS = {
    "tests/cli/test_cli.py::test_demo_command",
    "tests/cli/test_cli.py::test_register_cli_global_with_scale",
    "tests/cli/test_cli.py::test_register_low_overlap_pair_with_viewpoints",
    "tests/cli/test_cli.py::test_register_non_overlapping_refuses",
    "tests/cli/test_config.py::test_cli_bad_config_files_fail_fast_naming_the_key",
    "tests/cli/test_config.py::test_pipeline_keeps_what_the_user_set_and_reports_what_it_derived",
    "tests/filters/test_filters.py::test_temporal_filter_reduces_noise_on_stationary_frames",
    "tests/registration/test_fine_results.py::test_cli_writes_the_result_file_when_it_refuses",
    "tests/distributed/test_fleet_batch.py::test_batch_equals_one_by_one",
    "tests/distributed/test_fleet_batch.py::test_cli_batch_on_an_existing_scheduler",
    "tests/distributed/test_fleet_batch.py::test_killed_worker_mid_batch_still_completes_identically",
    "tests/distributed/test_fleet_fuse.py::test_five_sessions_placed_within_pair_accuracy",
    "tests/distributed/test_fleet_fuse.py::test_fused_outputs_and_cli",
    "tests/distributed/test_fleet_fuse.py::test_session_of_unknown_scale_is_placed_by_a_similarity",
    "tests/distributed/test_fleet_lod.py::test_lod_of_a_tiled_filter_result",
    "tests/distributed/test_fleet_lod.py::test_lod_per_tile_in_parallel_holds_every_point_once",
    "tests/distributed/test_fleet_tiled.py::test_four_tiles_with_halos_equal_the_untiled_chain",
    "tests/distributed/test_fleet_tiled.py::test_tiles_through_files_between_steps_give_the_same_result",
    "tests/distributed/test_fleet_tiled_cli.py::test_tiled_filter_with_lod_writes_one_whole_output_set",
    "tests/jobs/test_georef.py::test_bad_inputs",
    "tests/jobs/test_georef.py::test_cli_georef_end_to_end",
    "tests/jobs/test_georef.py::test_cli_georef_unreliable_writes_nothing",
    "tests/jobs/test_georef.py::test_demo_improves_at_least_fourfold",
    "tests/jobs/test_georef.py::test_demo_other_seeds[1]",
    "tests/jobs/test_georef.py::test_demo_other_seeds[2]",
    "tests/jobs/test_georef.py::test_demo_other_seeds[3]",
    "tests/jobs/test_georef.py::test_demo_other_seeds[4]",
    "tests/jobs/test_georef.py::test_demo_other_seeds[5]",
    "tests/jobs/test_georef.py::test_georef_on_real_scans",
    "tests/jobs/test_georef.py::test_near_flat_airborne_tile_is_never_confidently_wrong",
    "tests/registration/test_global_registration.py::test_aerial_view_against_one_side_scan_is_never_confidently_wrong",
    "tests/registration/test_global_registration.py::test_aerial_view_against_side_map",
    "tests/registration/test_global_registration.py::test_bunny_side_pair_unknown_pose_and_scale",
    "tests/registration/test_global_registration.py::test_lidar_pair_unknown_pose_and_scale",
    "tests/registration/test_global_registration.py::test_non_overlapping_clouds_are_not_trusted",
    "tests/registration/test_global_registration.py::test_second_aerial_view_against_one_side_scan",
    "tests/io/test_io.py::test_bunny_conf_convention",
    "tests/io/test_io.py::test_bunny_ply",
    "tests/mapping/test_localize3d.py::test_a_failed_registration_is_bridged_by_the_prediction",
    "tests/mapping/test_localize3d.py::test_a_foreign_first_scan_at_an_initial_pose_is_refused",
    "tests/mapping/test_localize3d.py::test_a_kidnapped_sensor_is_not_tracked_wrongly_and_relocalised",
    "tests/mapping/test_localize3d.py::test_a_scan_from_another_data_set_is_refused",
    "tests/mapping/test_localize3d.py::test_per_point_stamps_are_deskewed_with_the_tracked_velocity",
    "tests/mapping/test_localize3d.py::test_scans_localised_in_a_map_built_by_mapfuse_map",
    "tests/registration/test_low_overlap.py::test_lidar_crops_with_little_overlap_are_never_trusted_wrong",
    "tests/registration/test_low_overlap.py::test_low_overlap_answer_survives_the_coarse_to_fine_pipeline",
    "tests/registration/test_low_overlap.py::test_scanner_crops_with_less_overlap_are_never_trusted_wrong[21.0-1.6]",
    "tests/registration/test_low_overlap.py::test_scanner_crops_with_less_overlap_are_never_trusted_wrong[22.0-0.0]",
    "tests/registration/test_low_overlap.py::test_scanner_crops_with_less_overlap_are_never_trusted_wrong[24.0-1.6]",
    "tests/registration/test_low_overlap.py::test_side_scans_90_deg_apart_are_solved_from_random_poses[bun090.ply]",
    "tests/registration/test_low_overlap.py::test_side_scans_90_deg_apart_are_solved_from_random_poses[bun270.ply]",
    "tests/mapping/test_mapping2d.py::test_branch_and_bound_finds_the_exhaustive_searchs_best",
    "tests/mapping/test_mapping2d.py::test_carmen_reader_reads_every_flaser_scan",
    "tests/mapping/test_mapping2d.py::test_localize_on_the_prior_map_of_the_same_area",
    "tests/mapping/test_mapping2d.py::test_localize_without_initial_pose_searches_the_whole_map",
    "tests/mapping/test_mapping2d.py::test_map_command_lod_viewer_is_part_of_the_output_set",
    "tests/mapping/test_mapping2d.py::test_map_command_writes_the_results_folder",
    "tests/mapping/test_mapping2d.py::test_map_ground_truth_and_eval_on_a_log_whose_stamps_step_back",
    "tests/mapping/test_mapping2d.py::test_odometry_beats_wheel_odometry_in_rotation",
    "tests/mapping/test_mapping2d.py::test_other_freiburg_logs_map_without_error[fr079-360]",
    "tests/mapping/test_mapping2d.py::test_other_freiburg_logs_map_without_error[intel-180]",
    "tests/mapping/test_mapping2d.py::test_other_freiburg_logs_map_without_error[mit-csail-361]",
    "tests/mapping/test_mapping3d.py::test_bunny_loop_closure_beats_odometry",
    "tests/mapping/test_mapping3d.py::test_hashed_map_normals_kept_across_keyframes_equal_a_full_estimate",
    "tests/mapping/test_mapping3d.py::test_local_map_covariances_kept_across_keyframes_equal_a_full_estimate",
    "tests/mapping/test_mapping3d.py::test_rgbd_frames_against_reference_poses",
    "tests/mapping/test_mapping_inputs.py::test_euroc_folder_stereo_pairs_map_without_drift",
    "tests/mapping/test_mapping_inputs.py::test_rgbd_map_keeps_the_frames_colours",
    "tests/maps/test_obstacles.py::test_cli_ready_clouds_and_map_with_keyframes",
    "tests/maps/test_obstacles.py::test_cli_stereo_takes_a_recorded_body_trajectory_by_timestamp",
    "tests/maps/test_obstacles.py::test_cli_stereo_writes_planner_outputs",
    "tests/cli/test_output_safety.py::test_overwrite_replaces_an_earlier_mapfuse_set_only",
    "tests/jobs/test_output_sets.py::test_georef_carries_the_reference_crs[mvk-thin-metre]",
    "tests/jobs/test_output_sets.py::test_killed_georef_leaves_a_complete_set_and_no_temporary_folder",
    "tests/mapping/test_posegraph.py::test_cauchy_kernel_keeps_the_result_against_wrong_loops",
    "tests/mapping/test_posegraph.py::test_g2o_roundtrip_and_missing_vertex",
    "tests/mapping/test_posegraph.py::test_isam2_matches_batch_lm[1]",
    "tests/mapping/test_posegraph.py::test_posegraph_command",
    "tests/eval/test_reports.py::test_map_report_reads_headline_first",
    "tests/sensors/test_sensors.py::test_cli_stereo_sequence_into_one_map",
    "tests/sensors/test_sensors.py::test_rgbd_clouds_register_near_reference_poses",
    "tests/sensors/test_sensors.py::test_sgbm_on_aloe_beats_opencv_defaults",
    "tests/viewer/test_viewer.py::test_potree_core_loads_the_octree",
    "tests/viewer/test_viewer.py::test_viewer_draws_10m_points_within_budget_and_follows_zoom",
    "tests/registration/test_visibility.py::test_low_overlap_pair_with_scanner_positions_rigid",
    "tests/registration/test_visibility.py::test_low_overlap_pair_with_scanner_positions_unknown_scale",
    "tests/registration/test_visibility.py::test_scale_climb_with_viewpoints_tries_few_hypotheses",
    "tests/registration/test_visibility.py::test_scale_scan_with_viewpoints_stops_at_a_decisive_hypothesis",
    "tests/registration/test_visibility.py::test_true_bunny_alignments_respect_free_space[bun045.ply]",
    "tests/registration/test_visibility.py::test_true_bunny_alignments_respect_free_space[bun090.ply]",
    "tests/registration/test_visibility.py::test_true_bunny_alignments_respect_free_space[top2.ply]",
    "tests/registration/test_visibility.py::test_true_bunny_alignments_respect_free_space[top3.ply]",
    "tests/registration/test_visibility.py::test_unknown_scale_with_viewpoints_refuses_an_unpinned_scale",
    "tests/registration/test_visibility.py::test_viewpoints_keep_true_solutions",
    "tests/registration/test_visibility.py::test_wrong_low_overlap_poses_contradict_free_space",
    "tests/vo/test_vo.py::test_mono_kitti_ate_under_one_percent_of_distance[1]",
    "tests/vo/test_vo_corner.py::test_stereo_cloud_icp_recovers_the_blurred_turn",
    "tests/vo/test_vo_georef.py::test_demo_from_images_improves_the_trajectory",
    "tests/vo/test_vo_georef.py::test_georef_from_moving_images",
    "tests/vo/test_vo_georef.py::test_georef_from_moving_stereo_images",
}


def pytest_collection_modifyitems(config, items):
    for item in items:
        if HEAVY_FIXTURES & set(item.fixturenames) or item.nodeid in SLOW_TESTS or \
                item.nodeid.split("[")[0] in SLOW_TESTS:
            item.add_marker(pytest.mark.slow)


@pytest.fixture(autouse=True)
def _root_logging_level():
    """`mapfuse -q ...` run in-process sets the root logger to ERROR (logging.basicConfig, as a command should),
    and import-linter's run disables every existing logger: later tests that read warnings with caplog must not
    inherit either."""
    import logging

    root = logging.getLogger()
    level, handlers = root.level, list(root.handlers)
    # ... nor loggers a library's logging.config (import-linter's) disabled
    disabled = {name: lg.disabled for name, lg in logging.root.manager.loggerDict.items()
                if isinstance(lg, logging.Logger)}
    yield
    root.setLevel(level)
    for h in list(root.handlers):
        if h not in handlers:
            root.removeHandler(h)
    for name, lg in logging.root.manager.loggerDict.items():
        if isinstance(lg, logging.Logger):
            lg.disabled = disabled.get(name, False)
