"""The reports as a reader sees them: report.html of `mapfuse demo` (georef) and of `mapfuse eval` on the real
KITTI 00 trajectories, rendered in headless Chromium (Playwright, as tests/viewer/test_viewer.py drives it). What is
asserted is what a person looks at first: the verdict at the top of the page and inside the first screen,
numbers rounded (no 16-digit floats, no nested lists), every figure loaded at a readable aspect ratio, and
nothing wider than the window."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from mapfuse.cli.main import main

WIDTH, HEIGHT = 1280, 800
NUMBER = re.compile(r"\d[\d,]*(?:\.\d+)?")


def unrounded(text: str) -> list[str]:
    """Numbers printed with more digits than a reader can use: more than 6 significant decimals (0.0007527
    is fine, 0.08336824853369917 is not) or more than 13 significant digits in all (a UTM northing to the
    micrometre, 5403020.996163, is the most a matrix entry needs)."""
    bad = []
    for tok in NUMBER.findall(text):
        whole, _, frac = tok.replace(",", "").partition(".")
        sig_frac = frac.lstrip("0") if whole.strip("0") == "" else frac
        if len(sig_frac) > 6 or len((whole + frac).lstrip("0")) > 13:
            bad.append(tok)
    return bad


@pytest.fixture(scope="module")
def page(chromium_browser):
    pg = chromium_browser.new_page(viewport={"width": WIDTH, "height": HEIGHT})
    yield pg
    pg.close()


def _seen(page, report: Path, shot: Path) -> dict:
    page.goto(report.resolve().as_uri())
    page.wait_for_load_state("load")
    page.screenshot(path=str(shot), full_page=True)
    return page.evaluate("""() => {
        const v = document.querySelector('.verdict');
        const r = v ? v.getBoundingClientRect() : null;
        const first = document.body.children[1];
        return {
          verdict: v ? {top: r.top, bottom: r.bottom, height: r.height, text: v.innerText,
                        colour: getComputedStyle(v).backgroundColor} : null,
          verdict_is_first: first === v,
          text: document.body.innerText,
          images: Array.from(document.images).map(i => ({src: i.getAttribute('src'), complete: i.complete,
                   w: i.naturalWidth, h: i.naturalHeight, shown: i.getBoundingClientRect().width})),
          scroll_width: document.documentElement.scrollWidth, window_width: window.innerWidth};
    }""")


def _assert_readable(seen: dict, n_images: int) -> None:
    v = seen["verdict"]
    assert v is not None and seen["verdict_is_first"], "the page must open with the verdict, right under the title"
    assert v["height"] > 0 and v["bottom"] < HEIGHT / 2, f"verdict not in the top half of the first screen: {v}"
    assert v["colour"] not in ("rgba(0, 0, 0, 0)", "transparent"), "the verdict box has no background"
    assert not unrounded(seen["text"]), f"unrounded numbers: {unrounded(seen['text'])[:5]}"
    assert "[[" not in seen["text"], "a matrix shown as a nested list"
    assert len(seen["images"]) == n_images
    for img in seen["images"]:
        assert img["complete"] and img["w"] > 0 and img["h"] > 0, f"{img['src']} did not load"
        assert 0.4 <= img["w"] / img["h"] <= 3.0, f"{img['src']}: aspect {img['w']}x{img['h']} is a strip"
        assert img["shown"] <= seen["window_width"]
    assert seen["scroll_width"] <= seen["window_width"], "the page scrolls sideways"


def test_unrounded_numbers_are_caught():
    assert unrounded("rmse 0.08336824853369917 m") == ["0.08336824853369917"]
    assert unrounded("0.0007527 m, 5403020.996163, 4,541 poses, 30.6x") == []


def test_georef_report_reads_verdict_first(page, demo_output, tmp_path):
    out, _ = demo_output
    seen = _seen(page, out / "report.html", tmp_path / "georef.png")
    _assert_readable(seen, 3)
    v = seen["verdict"]["text"]
    assert v.startswith("Trusted") and "corrected RMSE" in v and "m (uncorrected" in v and "improvement" in v
    # the headline numbers carry their units and a handful of digits
    rmse = re.search(r"corrected RMSE ([0-9.]+) m", v).group(1)
    assert len(rmse.replace(".", "").lstrip("0")) <= 4
    assert (tmp_path / "georef.png").stat().st_size > 10_000


def test_eval_report_reads_headline_first(page, data_dir, tmp_path):
    d = data_dir / "evo_trajectories"
    out = tmp_path / "eval"
    assert main(["-q", "eval", str(d / "KITTI_00_gt.txt"), str(d / "KITTI_00_ORB.txt"), "--format", "kitti",
                 "--assoc", "index", "-o", str(out)]) == 0
    seen = _seen(page, out / "report.html", tmp_path / "eval.png")
    _assert_readable(seen, 4)
    assert re.search(r"ATE RMSE 1\.\d{1,3} m over 4,?541 poses", seen["verdict"]["text"])


def test_map_report_reads_headline_first(page, data_dir, tmp_path):
    """The real aces log, its first 300 scans with the hand-verified relations: the page opens with what was
    mapped, how many loops held and the relation error, then the two figures."""
    d = data_dir / "laser2d_radish_freiburg_slam_eval"
    out = tmp_path / "map"
    assert main(["-q", "map", str(d / "aces.clf.bz2"), "--relations", str(d / "aces.relations"), "--max-scans", "300",
                 "--no-progress", "-o", str(out)]) == 0
    seen = _seen(page, out / "report.html", tmp_path / "map.png")
    _assert_readable(seen, 2)
    v = seen["verdict"]["text"]
    assert v.startswith("300 scans") and "loop closures accepted" in v
    assert re.search(r"relation error [0-9.]+ m, [0-9.]+ deg mean over [0-9,]+ relations", v)
