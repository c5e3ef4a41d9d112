"""Shared fixtures. Real data comes from ../shared/data (or $MAPFUSE_DATA); under CI=true its absence fails."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from mapfuse import transforms as tf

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
def bunny_side_union(data_dir):
    """The side scans fused in bun000's frame with the reference poses: a 'ground' map of the bunny."""
    from mapfuse.cloud import PointCloud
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
