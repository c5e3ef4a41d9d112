"""`mapfuse demo`: the embedded scenario end to end (no data download)."""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from mapfuse.cli.common import examples, nonnegative_int, status
from mapfuse.cli.georef import print_summary


def add_parser(sub) -> None:
    p = sub.add_parser("demo", help="run georef on the embedded street-block scenario and print the table",
                       epilog=examples("mapfuse demo", "mapfuse demo --seed 3 -o demo_out --save-inputs"))
    p.add_argument("--seed", type=nonnegative_int, default=7, help="scenario seed, >= 0 (default 7)")
    p.add_argument("-o", "--output", help="output folder (default: a temporary folder)")
    p.add_argument("--save-inputs", action="store_true", help="also write the generated inputs to OUTPUT/inputs")
    p.add_argument("--from-images", action="store_true", help="render the drone camera's images of the street "
                   "(synthetic), run the monocular VO on them, then georef the VO map and trajectory")
    p.add_argument("--frames", type=int, default=40, help="with --from-images: number of drone frames")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if getattr(args, "from_images", False):
        return run_from_images(args)
    from mapfuse.io import write_cloud, write_trajectory
    from mapfuse.io.transforms import write_transform
    from mapfuse.jobs.georef import GeorefConfig, georeference, write_outputs
    from mapfuse.synthetic.demo import make_scenario

    if args.output:
        from mapfuse.io.outputs import OutputSet

        OutputSet(args.output, overwrite=True).check()  # an earlier demo is replaced, any other folder refused
    t0 = time.perf_counter()
    sc = make_scenario(args.seed)
    status(f"scenario (seed {args.seed}): reference map {len(sc.reference_map)} points, drone map "
           f"{len(sc.moving_map)} points, {len(sc.moving_trajectory)} drone poses, {time.perf_counter() - t0:.2f} s")
    out = Path(args.output) if args.output else Path(tempfile.mkdtemp(prefix="mapfuse-demo-"))
    res = georeference(sc.reference_map, sc.moving_map, sc.moving_trajectory, sc.ground_truth, sc.init_guess,
                       GeorefConfig())
    res.metrics["demo"] = {"seed": args.seed, "drift_floor_rmse_m": sc.drift_floor_rmse_m}
    write_outputs(res, sc.reference_map, sc.moving_map, out, sc.ground_truth, {"demo_seed": args.seed})
    if args.save_inputs:
        inp = out / "inputs"
        write_cloud(inp / "reference_map.ply", sc.reference_map)
        write_cloud(inp / "drone_map.ply", sc.moving_map)
        write_trajectory(inp / "drone_trajectory.tum", sc.moving_trajectory)
        write_trajectory(inp / "drone_ground_truth.tum", sc.ground_truth)
        write_transform(inp / "init_guess.txt", sc.init_guess)
    print_summary(res.metrics)
    print(f"drift floor (true similarity, drifting trajectory): RMSE {sc.drift_floor_rmse_m:.3f} m")
    status(f"results in {out} ({time.perf_counter() - t0:.1f} s)")
    return 0


def run_from_images(args: argparse.Namespace) -> int:
    """Images -> VO -> georef on the embedded street: the drone's frames are rendered (synthetic), the VO
    map and trajectory go into georef exactly as a monocular SLAM's would."""
    import cv2
    import numpy as np

    from mapfuse.core.errors import InputError
    from mapfuse.eval import alignment_transform
    from mapfuse.eval.association import associate
    from mapfuse.io import write_cloud, write_trajectory
    from mapfuse.io.transforms import write_transform
    from mapfuse.jobs.georef import GeorefConfig, georeference, write_outputs
    from mapfuse.sensors.calibration import PinholeCamera, StereoCalibration, write_calibration
    from mapfuse.synthetic.demo import make_image_scenario, rough_fix
    from mapfuse.vo.output import write_vo_files
    from mapfuse.vo.pipeline import run_mono_frames

    if args.frames < 10:
        raise InputError(f"--frames must be at least 10, got {args.frames}")
    t0 = time.perf_counter()
    sc = make_image_scenario(args.seed, args.frames, (320, 240))
    status(f"scenario (seed {args.seed}): reference map {len(sc.reference_map)} points, {len(sc.frames)} rendered "
           f"drone frames {sc.image_size[0]}x{sc.image_size[1]}, {time.perf_counter() - t0:.1f} s")
    cam = PinholeCamera(sc.K, np.zeros(5), sc.image_size)
    calib = StereoCalibration(cam, cam, np.eye(4), rectified=True)
    vo = run_mono_frames(sc.frames, calib)
    status(f"VO: {len(vo.trajectory)} frames posed, {len(vo.map)} map points, {vo.metrics()['fps']:.1f} frames/s")
    # the rough fix a user would give: the true similarity (fitted to the ground truth), knocked off by
    # 1.5 m, 6 degrees and 8 % of scale, as the point-cloud demo does
    a = associate(sc.ground_truth, vo.trajectory, "time", 0.01)
    init = rough_fix(alignment_transform(a.reference.positions, a.estimate.positions, "sim3"),
                     sc.ground_truth.positions.mean(axis=0))
    out = Path(args.output) if args.output else Path(tempfile.mkdtemp(prefix="mapfuse-demo-images-"))
    res = georeference(sc.reference_map, vo.map, vo.trajectory, sc.ground_truth, init, GeorefConfig())
    res.metrics["demo"] = {"seed": args.seed, "from_images": True, "frames": args.frames}

    def save_inputs(tmp):
        inp = tmp / "inputs"
        (inp / "images").mkdir(parents=True, exist_ok=True)
        for i, (_, img) in enumerate(sc.frames):
            cv2.imwrite(str(inp / "images" / f"{i:06d}.png"), img)
        write_calibration(inp / "calib.yaml", StereoCalibration(cam, cam, np.eye(4), rectified=True))
        write_cloud(inp / "reference_map.ply", sc.reference_map)
        write_trajectory(inp / "drone_ground_truth.tum", sc.ground_truth)
        write_transform(inp / "init_guess.txt", init)

    # the VO folder and the saved inputs belong to the same output set (one manifest, one swap)
    extras = [lambda tmp: write_vo_files(vo, tmp / "vo", {"demo_seed": args.seed})]
    if args.save_inputs:
        extras.append(save_inputs)
    write_outputs(res, sc.reference_map, vo.map, out, sc.ground_truth, {"demo_seed": args.seed, "from_images": True},
                  extra_writers=extras)
    print_summary(res.metrics)
    status(f"results in {out} ({time.perf_counter() - t0:.1f} s)")
    return 0
