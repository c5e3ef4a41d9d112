"""Writing an obstacle map for planners: per level its tiles as PNG with ROS map_server YAMLs, the
level stitched into one image (+ YAML), its contour image and its obstacle polygons as GeoJSON; the
used config, metrics.json and report.html. Everything goes to a temporary folder first and is moved
into place whole, so a failed run leaves nothing half-written."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from mapfuse.core.errors import InputError
from mapfuse.maps.obstacles import ObstacleMap

# map_server reads p = value / 255 with negate 1: white obstacles (255) occupied, black (0) free
OCCUPIED_THRESH = 0.65
FREE_THRESH = 0.196


def level_dir_name(level: int) -> str:
    return f"level_{level:+d}"


def occupancy_image(counts: np.ndarray) -> np.ndarray:
    """Tile counts (row = y up) -> uint8 image, obstacles white, north up."""
    return np.flipud(np.where(counts > 0, 255, 0).astype(np.uint8))


def map_server_yaml(image: str, resolution_m: float, origin_xy: tuple[float, float], note: str = "") -> str:
    head = f"# {note}\n" if note else ""
    return (f"{head}image: {image}\nresolution: {resolution_m:.9g}\n"
            f"origin: [{origin_xy[0]:.9g}, {origin_xy[1]:.9g}, 0.0]\nnegate: 1\n"
            f"occupied_thresh: {OCCUPIED_THRESH}\nfree_thresh: {FREE_THRESH}\nmode: trinary\n")


def stitched_level(omap: ObstacleMap, level: int) -> tuple[np.ndarray, tuple[float, float]] | None:
    """(counts > 0 over the bounding range of explored tiles, row = y up; map-plane lower-left corner),
    or None when larger than the config allows."""
    keys = np.array(sorted(omap.levels.explored | set(omap.levels.levels.get(level, {}))))
    if not len(keys):
        return None
    (i0, j0), (i1, j1) = keys.min(axis=0), keys.max(axis=0)
    D = omap.grid.size
    h, w = (j1 - j0 + 1) * D, (i1 - i0 + 1) * D
    if h * w > omap.config.max_stitched_pixels:
        return None
    img = np.zeros((h, w), bool)
    for (i, j), t in omap.levels.levels.get(level, {}).items():
        img[(j - j0) * D:(j - j0 + 1) * D, (i - i0) * D:(i - i0 + 1) * D] = t > 0
    return img, omap.grid.lower_left((int(i0), int(j0)))


def contour_image(occupancy_north_up: np.ndarray) -> np.ndarray:
    contours, _ = cv2.findContours(occupancy_north_up.astype(np.uint8), cv2.RETR_LIST, cv2.CHAIN_APPROX_NONE)
    out = np.zeros(occupancy_north_up.shape, np.uint8)
    cv2.drawContours(out, contours, -1, 255, 1)
    return out


def level_geojson(omap: ObstacleMap, level: int) -> dict:
    lo, hi = omap.levels.level_range(level)
    features = []
    for p in omap.polygons(level):
        ring = np.vstack([p.outline, p.outline[:1]]).tolist()
        features.append({"type": "Feature", "geometry": {"type": "Polygon", "coordinates": [ring]},
                         "properties": {"keyframe": p.keyframe, "cluster": p.cluster, "z_min": p.z_min,
                                        "z_max": p.z_max, "first_level": p.levels[0], "last_level": p.levels[1]}})
    out = {"type": "FeatureCollection", "features": features,
           "mapfuse": {"level": level, "altitude_range": [lo, hi], "frame": _frame_note(omap)}}
    if omap.config.crs:
        out["crs"] = {"type": "name", "properties": {"name": omap.config.crs}}
    return out


def _frame_note(omap: ObstacleMap) -> str:
    R = omap.R_map_world
    names = ["x", "y", "z"]

    def axis(v):
        i = int(np.argmax(np.abs(v)))
        return ("-" if v[i] < 0 else "+") + names[i]

    return f"map plane of the reference frame: X = world {axis(R[0])}, Y = world {axis(R[1])}, up = world {axis(R[2])}"


def prepare_output(path: str | Path, overwrite: bool, inputs=()) -> Path:
    """Check the output folder can be written before any work is done (io.outputs' one check)."""
    from mapfuse.io.outputs import check_output_folder

    return check_output_folder(path, inputs, overwrite)


def write_outputs(omap: ObstacleMap, out_dir: str | Path, trajectory_xyz: np.ndarray | None = None,
                  extra_metrics: dict | None = None, overwrite: bool = False, inputs=()) -> dict:
    """Write the whole results folder as a mapfuse output set (io.outputs); returns the metrics written."""
    import yaml

    from mapfuse.io.outputs import OutputSet

    with OutputSet(out_dir, inputs=inputs, overwrite=overwrite).check() as tmp:
        g = omap.grid
        res_m = 1.0 / g.resolution
        level_files = {}
        figures: dict[int, bytes] = {}
        for k in omap.level_numbers():
            lo, hi = omap.levels.level_range(k)
            note = f"mapfuse obstacle level {k}: altitude [{lo:g}, {hi:g}) m"
            ldir = tmp / "levels" / level_dir_name(k)
            (ldir / "tiles").mkdir(parents=True)
            tiles = omap.levels.levels.get(k, {})
            blank = None
            for key in sorted(omap.levels.explored | set(tiles)):
                name = f"tile_{key[0]}_{key[1]}"
                t = tiles.get(key)
                if t is None:
                    blank = blank if blank is not None else np.zeros((g.size, g.size), np.uint8)
                    img = blank
                else:
                    img = occupancy_image(t)
                _imwrite(ldir / "tiles" / f"{name}.png", img)
                (ldir / "tiles" / f"{name}.yaml").write_text(
                    map_server_yaml(f"{name}.png", res_m, g.lower_left(key), f"{note}, tile {key}"))
            entry = {"tiles": len(omap.levels.explored | set(tiles)), "altitude_range": [lo, hi]}
            stitched = stitched_level(omap, k)
            if stitched is not None:
                occ, origin = stitched
                north_up = np.flipud(occ)
                _imwrite(ldir / "level.png", np.where(north_up, 255, 0).astype(np.uint8))
                (ldir / "level.yaml").write_text(map_server_yaml("level.png", res_m, origin, note))
                _imwrite(ldir / "contours.png", contour_image(north_up))
                from mapfuse.maps.report import level_figure

                traj_xy = None if trajectory_xyz is None or not len(trajectory_xyz) else \
                    omap.to_map(trajectory_xyz)[:, :2]
                figures[k] = level_figure(omap, k, traj_xy)
                (ldir / "figure.png").write_bytes(figures[k])  # for people: axes, legend, altitude band
                entry["stitched"] = {"origin": list(origin), "size_px": [occ.shape[1], occ.shape[0]]}
            else:
                entry["stitched"] = None  # too large: the tiles are the map
            (ldir / "obstacles.geojson").write_text(json.dumps(level_geojson(omap, k)) + "\n")
            level_files[str(k)] = entry
        metrics = omap.metrics()
        metrics["outputs"] = level_files
        if extra_metrics:
            metrics.update(extra_metrics)
        from mapfuse.registration.result import jsonable

        (tmp / "metrics.json").write_text(json.dumps(jsonable(metrics), indent=2) + "\n")
        (tmp / "config.yaml").write_text(yaml.safe_dump(omap.config.to_dict(), sort_keys=False))
        from mapfuse.maps.report import write_report

        write_report(tmp / "report.html", omap, metrics, trajectory_xyz, figures)
    return metrics


def _imwrite(path: Path, img: np.ndarray) -> None:
    if not cv2.imwrite(str(path), img):
        raise InputError(f"{path}: cannot write image")
