"""`mapfuse anchor`: carry a robot's map into a CRS by fitting its SLAM trajectory to recorded positions."""

from __future__ import annotations

import argparse

from mapfuse.cli.common import examples, load_yaml, status

POSITION_FORMATS = ("csv", "tum", "nmea")  # mapfuse.jobs.anchor.POSITION_FORMATS, named here to keep start-up light


def add_parser(sub) -> None:
    p = sub.add_parser(
        "anchor", help="geo-reference a map from the robot's own GNSS or marker positions (robust Umeyama fit)",
        description=__doc__,
        epilog=examples("mapfuse anchor map.ply trajectory.tum --positions gnss.nmea --crs EPSG:32632 -o anchored/",
                        "mapfuse anchor map.ply kf.tum --positions markers.csv --positions-crs EPSG:25832 "
                        "--crs EPSG:25832 --rigid -o out/"))
    p.add_argument("map", help="the robot's map in its SLAM frame (any cloud format)")
    p.add_argument("trajectory", help="the SLAM trajectory (TUM, or a bag) in the map's frame, stamped like the positions")
    p.add_argument("--positions", required=True, help="recorded positions: CSV (t,x,y,z or named columns), TUM, "
                   "or NMEA 0183 (GGA; RMC gives the date)")
    p.add_argument("--positions-format", choices=POSITION_FORMATS, help="format of --positions (default: from the "
                   "file: NMEA when it starts with $, CSV with commas, TUM otherwise)")
    p.add_argument("--positions-crs", help="CRS of the positions (default: WGS 84 for NMEA, --crs otherwise)")
    p.add_argument("--crs", required=True, help="projected output CRS, e.g. EPSG:32632 (pyproj syntax)")
    p.add_argument("--rigid", action="store_true", help="no scale: for metric SLAM (stereo, RGB-D, LiDAR)")
    p.add_argument("--time-offset", type=float, default=0.0, help="seconds added to the positions' stamps to "
                   "bring them to the trajectory's clock")
    p.add_argument("--config", help="YAML with the anchor settings (`mapfuse defaults anchor`); flags override it")
    p.add_argument("--overwrite", action="store_true", help="replace an earlier mapfuse output set in the folder")
    p.add_argument("-o", "--output", required=True, help="output folder")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import json

    import numpy as np

    from mapfuse.io import read_cloud, read_trajectory, write_cloud, write_trajectory
    from mapfuse.io.jsonable import jsonable
    from mapfuse.io.las import LasGeoInfo
    from mapfuse.io.outputs import OutputSet, check_output_folder
    from mapfuse.io.transforms import write_transform
    from mapfuse.jobs.anchor import AnchorConfig, fit_anchor, read_positions
    from mapfuse.jobs.geo_outputs import GeoContext, parse_crs, to_wgs84, units_per_metre

    inputs = [f for f in (args.map, args.trajectory, args.positions, args.config) if f]
    check_output_folder(args.output, inputs, args.overwrite)
    crs = parse_crs(args.crs)
    units_per_metre(crs)  # a projected CRS, or one line now
    crs_in = parse_crs(args.positions_crs, "--positions-crs") if args.positions_crs else None
    data = load_yaml(args.config)
    if args.rigid:
        data["with_scale"] = False
    cfg = AnchorConfig(**data)
    positions = read_positions(args.positions, args.positions_format, crs_in, crs)
    positions.timestamps = positions.timestamps + args.time_offset
    trajectory = read_trajectory(args.trajectory)
    cloud = read_cloud(args.map)
    result = fit_anchor(trajectory, positions, cfg)
    T = result.T_crs_map
    anchored = trajectory.transformed(T)  # poses stay SE(3): the scale moves positions only
    geo = GeoContext(crs, f"--crs {args.crs}")
    m = result.metrics
    m["crs"] = geo.describe()
    with OutputSet(args.output, inputs=inputs, overwrite=args.overwrite) as tmp:
        las = LasGeoInfo(crs, np.full(3, 0.001 * geo.units_per_metre), np.floor(anchored.positions.mean(axis=0)))
        write_cloud(tmp / "map_anchored.las", cloud.transformed(T), geo=las)
        write_trajectory(tmp / "trajectory_anchored.tum", anchored, "tum")
        write_transform(tmp / "T_crs_map.txt", T)
        llh = to_wgs84(geo, anchored.positions)
        rows = ["timestamp_s,latitude_deg,longitude_deg,height_m"]
        rows += [f"{t!r},{p[1]:.9f},{p[0]:.9f},{p[2]:.4f}" for t, p in zip(anchored.timestamps.tolist(), llh)]
        (tmp / "trajectory_anchored_wgs84.csv").write_text("\n".join(rows) + "\n")
        res_rows = ["timestamp_s,dx,dy,dz,distance,inlier"]
        for i, d, ok in zip(result.matched, result.residuals, result.inliers):
            res_rows.append(f"{positions.timestamps[i]!r},{d[0]:.4f},{d[1]:.4f},{d[2]:.4f},"
                            f"{float(np.linalg.norm(d)):.4f},{int(ok)}")
        (tmp / "residuals.csv").write_text("\n".join(res_rows) + "\n")
        (tmp / "metrics.json").write_text(json.dumps(jsonable(m), indent=2) + "\n")
        (tmp / "config.json").write_text(json.dumps(jsonable({"anchor": cfg.to_dict(), "crs": args.crs,
                                                               "positions_crs": args.positions_crs,
                                                               "time_offset_s": args.time_offset}), indent=2) + "\n")
    r, p = m["residuals"], m["positions"]
    print(f"{p['matched']} of {p['given']} positions matched, {p['outliers']} outliers; scale {result.scale:.6g}; "
          f"residual RMSE {r['rmse']:.3f}, median {r['median']:.3f}, max {r['max']:.3f} ({geo.describe()['unit']})")
    status(f"wrote results to {args.output}")
    return 0
