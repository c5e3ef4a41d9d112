"""The viewer in a real browser (Debian chromium driven by Playwright, WebGL2 on SwiftShader) on a
10-million-point map: the real airborne building (sample_c.las) repeated with jitter, as the issue allows."""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np
import pytest

MAP_POINTS = 10_000_000
POINT_BUDGET = 1_000_000
WIDTH, HEIGHT = 800, 600


def big_map(data_dir: Path, n: int) -> np.ndarray:
    """n points: the building's 14,408 real points repeated, each copy jittered by its point spacing."""
    from mapfuse.lod.source import LasSource

    base = np.concatenate(list(LasSource(data_dir / "lidar_urban_las_pdal/sample_c.las", 10 ** 6).chunks()))
    rec = np.resize(base, n)
    rng = np.random.default_rng(15)
    for axis, sigma in (("x", 0.3), ("y", 0.3), ("z", 0.05)):
        rec[axis] += rng.normal(0.0, sigma, n)
    return rec


@pytest.fixture(scope="session")
def browser(chromium_browser):
    return chromium_browser


@pytest.fixture(scope="session")
def site_10m(data_dir, tmp_path_factory):
    """The 10M-point octree, built once, exported as the static viewer page and served over HTTP."""
    from mapfuse.lod.output import write_lod
    from mapfuse.viewer import export_viewer
    from mapfuse.viewer.server import make_server

    root = tmp_path_factory.mktemp("lod10m")
    result = write_lod(big_map(data_dir, MAP_POINTS), root / "lod", ("potree",))
    track = np.column_stack([np.linspace(674_530, 674_600, 50), np.full(50, 1_206_780.0), np.full(50, 690.0)])
    export_viewer(root / "site", root / "lod", {"robot": track}, "10M test", POINT_BUDGET)
    server = make_server(root / "site", port=0)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    yield f"http://127.0.0.1:{server.server_address[1]}/", result, root / "site"
    server.shutdown()
    server.server_close()


def settle(page) -> dict:
    return page.evaluate("window.mapfuse.idle()")


def drawn_fraction(png: bytes) -> tuple[float, float]:
    """Share of canvas pixels that are not the background, and the colour spread among them."""
    import cv2

    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR).astype(int)
    img = img[:, 300:]  # right of the stats panel
    background = np.array([17, 17, 17])
    lit = np.abs(img - background).sum(axis=2) > 30
    return float(lit.mean()), float(img[lit].std()) if lit.any() else 0.0


def test_viewer_draws_10m_points_within_budget_and_follows_zoom(browser, site_10m):
    url, result, _ = site_10m
    assert result.points == MAP_POINTS and result.nodes > 300
    page = browser.new_page(viewport={"width": WIDTH, "height": HEIGHT})
    errors = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(url)
    page.wait_for_function("window.mapfuse && window.mapfuse.stats.frames > 1", timeout=60_000)
    overview = settle(page)
    assert overview["error"] is None and not errors
    assert overview["totalNodes"] == result.nodes
    assert 0 < overview["points"] <= POINT_BUDGET
    lit, spread = drawn_fraction(page.screenshot())
    assert lit > 0.05, lit  # the map, not a blank canvas
    assert spread > 5, spread  # real colours, not one flat fill

    page.mouse.move(WIDTH * 0.6, HEIGHT / 2)
    for _ in range(3):
        page.mouse.wheel(0, -500)  # each notch brings the camera 1.1^5 = 1.6x closer
    zoomed_in = settle(page)
    assert zoomed_in["nodes"] > overview["nodes"], (overview, zoomed_in)
    assert zoomed_in["points"] <= POINT_BUDGET and zoomed_in["chosenPoints"] <= POINT_BUDGET
    lit_in, _ = drawn_fraction(page.screenshot())
    assert lit_in > lit

    page.evaluate("window.mapfuse.setDistance(4.0)")
    zoomed_out = settle(page)
    assert zoomed_out["nodes"] < overview["nodes"], (overview, zoomed_out)
    assert 0 < zoomed_out["points"] <= POINT_BUDGET
    # a budget below the full map's node set still holds: a quarter of it
    page.fill("#budget", str(POINT_BUDGET // 4))
    page.evaluate("window.mapfuse.setDistance(0.4)")
    tight = settle(page)
    assert 0 < tight["points"] <= POINT_BUDGET // 4
    # nodes whose children the budget left out show their gap-fill cells
    assert tight["gapNodes"] > 0
    shot_rgb = page.screenshot()
    page.select_option("#mode", "1")  # height colouring
    page.wait_for_timeout(300)
    settle(page)
    shot_height = page.screenshot()
    assert shot_rgb != shot_height
    assert not errors
    page.close()


def test_potree_core_loads_the_octree(browser, site_10m):
    """An independent Potree 2.0 loader (potree-core 2.0.15, vendored for tests only) opens the octree and
    decodes the root node's points to the coordinates mapfuse wrote."""
    import shutil
    import time

    from mapfuse.lod.potree import PotreeReader

    url, result, site = site_10m
    vendor = Path(__file__).parent / "vendor/potree-core"
    for name in ("potree-core.js", "potree_core.html"):
        shutil.copyfile(vendor / name, site / name)
    page = browser.new_page(viewport={"width": 640, "height": 480})
    errors = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(url + "potree_core.html?budget=200000")
    deadline = time.time() + 60
    got = {}
    while time.time() < deadline:
        got = page.evaluate("window.result")
        if got.get("state") == "error" or (got.get("rootSample") and got.get("loaded", 0) >= 2):
            break
        page.wait_for_timeout(250)
    page.close()
    assert got.get("state") == "ok" and not errors, (got, errors)
    reader = PotreeReader(site / "lod")
    assert got["rootPoints"] == reader.nodes[0].count
    assert 0 < got["numVisiblePoints"] <= 200_000 and got["visibleNodes"] >= 2
    np.testing.assert_allclose(got["min"], reader.meta["boundingBox"]["min"], atol=1e-6)
    ours = reader.points(reader.nodes[0])["xyz"][:len(got["rootSample"])]
    np.testing.assert_allclose(np.array(got["rootSample"]), ours, atol=1e-3)  # float32 in the browser


def test_viewer_draws_each_point_once_when_every_node_is_wanted(browser, data_dir, tmp_path):
    """The real building (sample_c.las) with every node chosen: the inner nodes' voxel averages give way to the
    children drawn under them, so the page shows the file's points, not parents and children at once."""
    from mapfuse.lod.config import LodConfig
    from mapfuse.lod.output import write_lod
    from mapfuse.lod.source import LasSource
    from mapfuse.viewer import export_viewer
    from mapfuse.viewer.server import make_server

    base = np.concatenate(list(LasSource(data_dir / "lidar_urban_las_pdal/sample_c.las", 10 ** 6).chunks()))
    result = write_lod(base, tmp_path / "lod", ("potree",), LodConfig(node_budget=2_000))
    assert result.nodes > 3  # inner nodes exist, or the case shows nothing
    export_viewer(tmp_path / "site", tmp_path / "lod", {}, "sample_c", 10 ** 6)
    server = make_server(tmp_path / "site", port=0)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        page = browser.new_page(viewport={"width": WIDTH, "height": HEIGHT})
        page.goto(f"http://127.0.0.1:{server.server_address[1]}/")
        page.wait_for_function("window.mapfuse && window.mapfuse.stats.frames > 1", timeout=60_000)
        page.fill("#sse", "0.01")  # every node in view is wanted
        stats = settle(page)
        assert stats["error"] is None
        assert stats["wanted"] == result.nodes and stats["chosenPoints"] > len(base)  # parents and children loaded
        assert stats["points"] == len(base)  # ... each point drawn once
        page.close()
    finally:
        server.shutdown()
        server.server_close()
