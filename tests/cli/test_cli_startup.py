"""The command line starts fast: `mapfuse --help`, `--version` and a command's --help load none of the heavy
libraries (numba, scipy, pydantic, gtsam, OpenCV, numpy), which the command's work imports when it runs."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
from conftest import REPO

HEAVY = ("numba", "scipy", "pydantic", "gtsam", "cv2", "numpy", "open3d", "dask", "matplotlib")
PROBE = """
import contextlib, io, json, sys
from mapfuse.cli.main import main
with contextlib.redirect_stdout(io.StringIO()):
    code = main(sys.argv[1:])
print(json.dumps({"code": code, "loaded": sorted(m for m in sys.modules if m.split('.')[0] in %r)}))
""" % (HEAVY,)


@pytest.mark.parametrize("argv", [["--help"], ["--version"], ["georef", "--help"], ["register", "--help"],
                                  ["eval", "--help"], ["lod", "--help"]])
def test_help_and_version_load_no_heavy_library(argv):
    out = subprocess.run([sys.executable, "-c", PROBE, *argv], capture_output=True, text=True, check=True,
                         env={"PYTHONPATH": str(REPO / "src"), "PATH": ""}, cwd=REPO)
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert result == {"code": 0, "loaded": []}, result


def test_lazy_package_members_resolve_to_their_objects():
    """The lazy package namespaces give the same objects as their modules (and dir() lists them)."""
    import mapfuse
    import mapfuse.registration as registration
    from mapfuse.registration.fine import register
    from mapfuse.sensors import colorize
    from mapfuse.sensors.colorize import colorize as colorize_fn

    assert registration.register is register and colorize is colorize_fn and callable(colorize)
    assert "register" in dir(registration) and mapfuse.PointCloud.__name__ == "PointCloud"
    with pytest.raises(AttributeError):
        registration.not_a_member  # noqa: B018


def test_every_argument_of_every_command_has_a_description():
    import argparse

    from mapfuse.cli.main import build_parser

    missing = []

    def walk(parser, prefix):
        for a in parser._actions:
            if isinstance(a, argparse._SubParsersAction):
                for name, sub in a.choices.items():
                    walk(sub, f"{prefix} {name}")
            elif not a.help:
                missing.append(f"{prefix} {'/'.join(a.option_strings) or a.dest}")

    walk(build_parser(), "mapfuse")
    assert not missing, missing


def test_first_run_says_it_compiles(monkeypatch, capsys, tmp_path):
    """Without numba's cache of this install the first command mostly compiles: one line says so on a terminal
    (piped or captured stderr keeps its one-line errors), never once the cache exists."""
    import mapfuse.cli.main as cli

    monkeypatch.setattr(cli, "on_terminal", lambda: True)
    for cached, said in ((False, True), (True, False)):
        monkeypatch.setattr(cli, "kernels_cached", lambda: cached)
        assert cli.main(["eval", str(tmp_path / "missing.tum"), str(tmp_path / "missing.tum")]) != 0
        assert ("compiling mapfuse's numba kernels" in capsys.readouterr().err) == said


def test_obstacle_help_defaults_are_the_configs():
    """The help names the config's defaults literally (the parser must not import pydantic): they must agree."""
    import argparse
    import re

    from mapfuse.cli.main import build_parser
    from mapfuse.maps.config import ObstacleConfig

    parser = build_parser()
    obstacles = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction)).choices["obstacles"]
    cfg = ObstacleConfig()
    checked = 0
    for action in obstacles._actions:
        m = re.search(r"default: the config's (\w+), ([^)]+)\)", action.help or "")
        if m:
            key, said = m.groups()
            value = getattr(cfg, key)
            assert said.split(":")[0] == ("None" if value is None else str(value)), (key, said, value)
            checked += 1
    assert checked >= 8
