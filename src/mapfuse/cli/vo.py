"""`mapfuse vo IMAGES --calib CALIB -o OUT`: visual odometry from a folder / glob / video (mono), or with
--right (stereo, metric); trajectory, keyframes, sparse map, metrics and a report."""

from __future__ import annotations

import argparse
import time

from mapfuse.cli.common import load_yaml, positive_float, positive_int, status  # --max-frames -1 read every frame
from mapfuse.core.errors import InputError

EXAMPLES = """examples:
  mapfuse vo ../shared/data/kitti_mono_2x51/KITTI_sequence_2/image_l \\
      --calib ../shared/data/kitti_mono_2x51/KITTI_sequence_2/calib.txt -o out/vo_seq2
  mapfuse vo ../shared/data/euroc_V1_01_micro/mav0/cam0 --right ../shared/data/euroc_V1_01_micro/mav0/cam1 \\
      --calib ../shared/data/euroc_V1_01_micro/mav0/cam0/sensor.yaml -o out/vo_euroc
"""


def add_parser(sub) -> None:
    p = sub.add_parser("vo", help="visual odometry from images or a video (mono, or stereo with --right)",
                       epilog=EXAMPLES)
    p.add_argument("images", help="left/mono images: a folder, a glob pattern (quote it) or a video file")
    p.add_argument("--calib", required=True, help="calibration: KITTI calib.txt, EuRoC sensor.yaml, "
                   "KITTI/ORB-SLAM yaml or a mapfuse calibration")
    p.add_argument("--right", help="right images (stereo VO, metric scale from the baseline)")
    p.add_argument("--right-calib", help="right camera's sensor.yaml (EuRoC) when not beside the left one")
    p.add_argument("--times", help="timestamps file, one per frame (default: EuRoC data.csv, else --fps)")
    p.add_argument("--fps", type=positive_float, help="frame rate for timestamps (default: the video's, else 10)")
    p.add_argument("--max-frames", type=positive_int, help="use only the first N frames")
    p.add_argument("--corner-recovery", action="store_true", help="stereo: where the tracked features collapse "
                   "or VO fails, take the motion of an ICP between consecutive SGBM clouds (flags in metrics.json)")
    p.add_argument("--features", choices=["klt", "orb"], help="front end: Shi-Tomasi + KLT tracking (the default) "
                   "or ORB keypoints matched by descriptor (the aerial/ground paper's); overrides features.detector")
    p.add_argument("--config", help="YAML with VOConfig keys (features, two_view, keyframes, bundle, ...)")
    p.add_argument("-o", "--output", required=True, help="output folder")
    p.add_argument("--overwrite", action="store_true", help="replace an earlier run in the output folder")
    p.set_defaults(func=run)


def vo_config(path):
    """The VO settings from --config: VOConfig keys (``mapfuse defaults vo``) or a whole mapfuse config
    tree (``mapfuse defaults``) whose ``vo`` branch is used; the tree's one loader names a bad key."""
    from mapfuse.config import BRANCHES, load_config

    data = load_yaml(path)
    tree = data if data and "vo" in data and set(data) <= set(BRANCHES) else {"vo": data}
    return load_config(tree, str(path) if path else "config").vo


def run(args: argparse.Namespace) -> int:
    from mapfuse.io.outputs import OutputSet
    from mapfuse.vo.images import load_calibration
    from mapfuse.vo.output import write_vo_outputs
    from mapfuse.vo.pipeline import run_vo

    inputs = [args.images, args.right, args.calib, args.right_calib, args.times, args.config]
    OutputSet(args.output, inputs=inputs, overwrite=args.overwrite).check()  # before any work
    cfg = vo_config(args.config)
    if args.features:
        cfg.features.detector = args.features
    calib = load_calibration(args.calib, args.right_calib, monocular=not args.right)
    t0 = time.perf_counter()

    def progress(i, rec):
        if i % 50 == 0:
            status(f"frame {i}: {rec.tracked_features} tracks, {rec.map_matches} map matches, {rec.status}")

    extra = None
    if args.corner_recovery:
        if not args.right:
            raise InputError("--corner-recovery needs stereo input (--right): it registers stereo clouds")
        from mapfuse.vo.pipeline import stereo_frames
        from mapfuse.vo.recovery import recover_corners

        rec = recover_corners(list(stereo_frames(args.images, args.right, args.times, args.fps, args.max_frames)),
                              calib, cfg)
        res, extra = rec.vo, rec.metrics()
        res.trajectory_vo = res.trajectory
        res.trajectory = rec.trajectory
        m = res.metrics()
        flagged = extra["corner_recovery"]["flagged_frames"]
        print(f"corner recovery: {len(flagged)} frames flagged {flagged}; ICP bridges {list(extra['corner_recovery']['icp'])}")
    else:
        res = run_vo(args.images, calib, args.right, cfg, args.times, args.fps, args.max_frames, progress)
        m = res.metrics()
    written = write_vo_outputs(res, args.output, {"vo": cfg.to_dict(), "command": {k: v for k, v in vars(args).items()
                                                                                   if k != "func"}}, extra,
                               overwrite=args.overwrite, inputs=inputs)
    print(f"{'stereo' if args.right else 'mono'} VO: {m['posed_frames']}/{m['frames']} frames posed, "
          f"{m['keyframes']} keyframes, {m['map_points']} map points, {m['fps']:.1f} frames/s, "
          f"path length {res.trajectory.path_length():.3f} {'m' if args.right else '(map units)'}")
    for e in m["events"]:
        print(f"  frame {e['frame']}: {e['event']}" + (f" ({e['reason']})" if "reason" in e else ""))
    status(f"wrote {len(written)} files to {args.output} ({time.perf_counter() - t0:.1f} s)")
    return 0
