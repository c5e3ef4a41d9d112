"""`mapfuse view`: build (or reuse) a map's octree and show it in the browser, or export a static page."""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

from mapfuse.cli.common import status
from mapfuse.cli.lod import add_lod_options, build, lod_config_from_args
from mapfuse.core.choices import TRAJECTORY_FORMATS
from mapfuse.core.errors import InputError

STAMP_FILE = "mapfuse-source.json"
EXAMPLES = """examples:
  mapfuse view fused_map.ply                                # builds its octree in the cache, serves it
  mapfuse view tile.las --trajectory robot_a.tum robot_b.tum
  mapfuse view map_lod/ --export site/                      # a static folder for any web server
"""


def add_parser(sub) -> None:
    p = sub.add_parser("view", help="browse a map's level-of-detail octree in the web browser",
                       epilog=EXAMPLES)
    p.add_argument("map", help="point cloud file, or a folder written by `mapfuse lod`")
    p.add_argument("--lod-dir", help="where the octree is built or reused (default: a folder under ~/.cache/mapfuse/lod)")
    p.add_argument("--trajectory", nargs="+", default=[], help="trajectories to draw (tum, kitti, euroc)")
    p.add_argument("--trajectory-format", choices=TRAJECTORY_FORMATS,
                   help="format of the trajectories when the extension does not tell")
    p.add_argument("--point-budget", type=int, default=2_000_000, help="points drawn at most (default 2M)")
    p.add_argument("--export", help="write the static page to this folder instead of serving it")
    p.add_argument("--host", default="127.0.0.1", help="address the local server listens on")
    p.add_argument("--port", type=int, default=8765, help="port of the local server (0: any free one)")
    p.add_argument("--no-browser", action="store_true", help="serve without opening a browser")
    add_lod_options(p)
    p.set_defaults(func=run)


def default_lod_dir(src: Path) -> Path:
    """Where ``view MAP`` keeps the octree of MAP without --lod-dir: the user's cache folder, never beside
    the user's data. One folder per map path, so two maps of the same name do not share an octree."""
    import hashlib
    import os

    cache = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "mapfuse" / "lod"
    key = hashlib.sha256(str(src.resolve()).encode()).hexdigest()[:16]
    return cache / f"{src.name}-{key}.lod"


def lod_folder(args: argparse.Namespace) -> Path:
    """The octree to show: MAP itself when it is one, else built into --lod-dir unless it is up to date."""
    src = Path(args.map)
    if src.is_dir():
        if not (src / "metadata.json").is_file():
            raise InputError(f"{src}: a folder without metadata.json is not an octree from `mapfuse lod`")
        return src
    if not src.is_file():
        raise InputError(f"{src}: no such file")
    out = Path(args.lod_dir) if args.lod_dir else default_lod_dir(src)
    stamp = {"source": str(src.resolve()), "size": src.stat().st_size, "mtime_ns": src.stat().st_mtime_ns}
    stamp_file = out / STAMP_FILE
    ours = stamp_file.is_file()  # an octree `view` built: rebuilt when its map changed
    if out.is_dir() and ours and json.loads(stamp_file.read_text()) == stamp and not args.overwrite:
        status(f"reusing the octree in {out}")
        return out
    res = build(src, out, ["potree"], lod_config_from_args(args), overwrite=ours or args.overwrite,
                extra_files={STAMP_FILE: json.dumps(stamp) + "\n"})
    status(f"built {res.nodes} nodes from {res.points} points in {res.seconds:.1f} s into {out}")
    return out


def read_trajectories(paths: list[str], fmt: str | None) -> dict:
    from mapfuse.io import read_trajectory

    return {Path(p).stem: read_trajectory(p, fmt).positions for p in paths}


def run(args: argparse.Namespace) -> int:
    from mapfuse.viewer import export_viewer

    if args.point_budget < 1:
        raise InputError(f"--point-budget must be >= 1, got {args.point_budget}")
    if args.export:  # before the octree is built or anything read
        from mapfuse.io.outputs import check_output_folder

        check_output_folder(args.export, [args.map, args.lod_dir, *args.trajectory], args.overwrite, "--export")
    trajectories = read_trajectories(args.trajectory, args.trajectory_format)
    lod = lod_folder(args)
    title = Path(args.map).name
    if args.export:
        export_viewer(args.export, lod, trajectories, title, args.point_budget, overwrite=args.overwrite)
        status(f"wrote the viewer to {args.export}; serve it with any static web server")
        return 0
    from mapfuse.viewer.server import make_server

    with tempfile.TemporaryDirectory(prefix="mapfuse-view-") as tmp:
        page = export_viewer(Path(tmp) / "page", lod, trajectories, title, args.point_budget, link=True)
        server = make_server(page, args.host, args.port)
        url = f"http://{args.host}:{server.server_address[1]}/"
        status(f"serving {lod} at {url} (Ctrl-C stops)")
        if not args.no_browser:
            import webbrowser

            webbrowser.open(url)
        try:
            server.serve_forever()
        except KeyboardInterrupt:
            pass
        finally:
            server.server_close()
    return 0
