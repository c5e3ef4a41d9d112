"""Shared CLI helpers: JSON output written atomically, YAML configs, quiet/verbose logging."""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

from mapfuse.io.atomic import write_text


def write_json(path: str | Path, data: dict) -> None:
    from mapfuse.io.jsonable import jsonable  # numpy: loaded by the commands that write, not by --help

    write_text(path, json.dumps(jsonable(data), indent=2) + "\n")


def load_yaml(path: str | Path | None) -> dict:
    """A YAML config as a dict: size, nesting depth and aliases capped (mapfuse.io.safe_yaml)."""
    from mapfuse.io.safe_yaml import load_config_file

    return load_config_file(path)


# exit codes of every command (documented in `mapfuse --help` and the README)
EXIT_OK = 0
EXIT_INTERNAL = 1  # a bug in mapfuse: the message says so; -v prints the traceback
EXIT_BAD_INPUT = 2  # a file, config or value mapfuse refuses (mapfuse.core.errors.InputError)
EXIT_UNRELIABLE = 3  # the data gave no trustworthy result (mapfuse.core.errors.RegistrationError)
EXIT_USAGE = 64  # the command line itself: unknown flag, missing argument, a flag value out of range
EXIT_INTERRUPTED = 130
EXIT_CODES_HELP = ("exit codes: 0 ok, 1 internal error, 2 bad input (file, config or value), 3 unreliable result "
                   "(nothing written; `map` writes a map that its quality check calls broken, and says so), "
                   "64 usage (command line), 130 interrupted")

_quiet = False
_no_progress = False


def setup_logging(verbose: int, quiet: bool = False, no_progress: bool = False) -> None:
    global _quiet, _no_progress
    _quiet = quiet
    _no_progress = quiet or no_progress
    level = logging.ERROR if quiet else logging.WARNING if verbose <= 0 else logging.INFO if verbose == 1 \
        else logging.DEBUG
    logging.basicConfig(level=level, stream=sys.stderr, format="%(levelname)s %(name)s: %(message)s")


def progress_disable(hidden: bool = False) -> bool | None:
    """tqdm's ``disable``: off with --no-progress, -q or ``hidden``; otherwise None, which tqdm reads as "shown on a
    terminal only", so bars never leak into piped or redirected stderr."""
    return True if (hidden or _no_progress) else None


def bars(no_progress: bool, unit: str):
    """A job's progress (mapfuse.jobs.progress): one tqdm bar per stage, shown as :func:`progress_disable` says."""
    from tqdm import tqdm

    def progress(total: int, stage: str):
        return tqdm(total=total, desc=stage, unit=unit, disable=progress_disable(no_progress))

    return progress


def status(msg: str) -> None:
    """Progress and timings go to stderr so stdout stays machine-readable; --quiet silences them."""
    if not _quiet:
        print(msg, file=sys.stderr, flush=True)


class HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """Keeps the examples' line breaks and appends each option's default (when it has a meaningful one)."""

    def _get_help_string(self, action):
        text = action.help or ""
        default = action.default
        # by identity and type, not `in (None, False)`: 0 == False would hide every default of 0 or 0.0
        meaningless = default is None or isinstance(default, bool) or isinstance(action, argparse._CountAction) \
            or (isinstance(default, str) and default == argparse.SUPPRESS)
        if "%(default)" not in text and "default" not in text and action.option_strings and not meaningless:
            text += " (default: %(default)s)"
        return text


class CliParser(argparse.ArgumentParser):
    """argparse with one-line errors (naming the flag) and the usage exit code; subcommands inherit it."""

    def __init__(self, *args, **kwargs):
        kwargs.setdefault("formatter_class", HelpFormatter)
        super().__init__(*args, **kwargs)

    def error(self, message: str):
        print(f"{self.prog}: error: {message} (see {self.prog} --help)", file=sys.stderr)
        sys.exit(EXIT_USAGE)


def examples(*lines: str) -> str:
    """An epilog of usage examples, one command per line."""
    return "examples:\n" + "\n".join(f"  {ln}" for ln in lines)


# ---------------------------------------------------------------- value checks (argparse ``type=`` functions)
# argparse turns an ArgumentTypeError into one line naming the flag ("argument --voxel: ...") and exit 2,
# before any file is read.
def _number(text: str, kind=float):
    import argparse
    import math

    if "_" in str(text):
        raise argparse.ArgumentTypeError(f"{text!r} is not a number (no underscores)")
    try:
        value = kind(text)
    except (ValueError, OverflowError):
        raise argparse.ArgumentTypeError(f"{text!r} is not {'an integer' if kind is int else 'a number'}") from None
    if kind is float and not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"{text!r} is not finite")
    return value


def ranged(kind=float, lo=None, hi=None, lo_open: bool = False, hi_open: bool = False):
    """A ``type=`` for a finite number (int or float) in [lo, hi] (open ends where asked)."""
    import argparse

    def parse(text: str):
        value = _number(text, kind)
        if lo is not None and (value <= lo if lo_open else value < lo):
            raise argparse.ArgumentTypeError(f"{value} must be {'>' if lo_open else '>='} {lo}")
        if hi is not None and (value >= hi if hi_open else value > hi):
            raise argparse.ArgumentTypeError(f"{value} must be {'<' if hi_open else '<='} {hi}")
        return value

    parse.__name__ = f"{kind.__name__} in range"
    return parse


finite_float = ranged(float)
positive_float = ranged(float, 0.0, lo_open=True)
nonnegative_float = ranged(float, 0.0)
positive_int = ranged(int, 1)


def direction(text: str) -> tuple[float, float, float]:
    """A ``type=`` for a direction "X,Y,Z" (three finite numbers, not all zero), e.g. ``--up 0,0,1``."""
    import argparse
    import math

    parts = str(text).split(",")
    if len(parts) != 3:
        raise argparse.ArgumentTypeError(f"{text!r}: give a direction as X,Y,Z (e.g. 0,0,1)")
    v = tuple(_number(p.strip()) for p in parts)
    if math.hypot(*v) == 0:
        raise argparse.ArgumentTypeError(f"{text!r}: a direction must not be zero")
    return v
nonnegative_int = ranged(int, 0)


def add_camera_inputs(rgbd, stereo) -> None:
    """The RGB-D and stereo-pair options of the commands that read 3D frame sequences (`mapfuse map`,
    `mapfuse localize`), on their argument groups ``rgbd`` and ``stereo`` (they may be the same)."""
    rgbd.add_argument("--intrinsics", nargs=4, type=float, metavar=("FX", "FY", "CX", "CY"), help="RGB-D camera")
    rgbd.add_argument("--depth-scale", type=float, help="depth units per metre (TUM 5000, millimetre PGM 1000)")
    stereo.add_argument("--left", help="stereo pairs: glob or folder of left images, in name order (then SCANS is "
                        "not given)")
    stereo.add_argument("--right", help="stereo pairs: glob or folder of right images (the same count)")
    stereo.add_argument("--calib", help="stereo calibration: EuRoC cam0 sensor.yaml, KITTI/ORB-SLAM yaml or mapfuse "
                        "calibration (a EuRoC folder: its cam0/sensor.yaml)")
    stereo.add_argument("--calib-right", help="right camera sensor.yaml (EuRoC) when not beside the left one")

