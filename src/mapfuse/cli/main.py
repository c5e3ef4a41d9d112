"""Entry point of the `mapfuse` command: one subcommand per job; errors become one line and an exit code."""

from __future__ import annotations

import argparse
import sys

from mapfuse import __version__
from mapfuse.cli import (
    anchor,
    batch,
    colorize,
    defaults,
    demo,
    fuse,
    georef,
    index,
    localize,
    lod,
    obstacles,
    pipeline,
    posegraph,
    register,
    relpose,
    stereo,
    tiled,
    view,
    vo,
)
from mapfuse.cli import evaluate as eval_
from mapfuse.cli import filter as filter_
from mapfuse.cli import map as map_
from mapfuse.cli.common import (
    EXIT_CODES_HELP,
    EXIT_INTERNAL,
    EXIT_INTERRUPTED,
    EXIT_USAGE,
    CliParser,
    setup_logging,
    status,
)
from mapfuse.core.errors import MapfuseError


def build_parser() -> argparse.ArgumentParser:
    p = CliParser(prog="mapfuse", description="Fuse point clouds and trajectories from different "
                  "robots into one geo-referenced map.", epilog=EXIT_CODES_HELP)
    p.add_argument("--version", action="version", version=f"mapfuse {__version__}")
    p.add_argument("-v", "--verbose", action="count", default=0, help="more logging on stderr (-vv for debug)")
    p.add_argument("-q", "--quiet", action="store_true", help="only errors on stderr (no progress or timings)")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    for module in (demo, georef, anchor, register, eval_, filter_, stereo, map_, posegraph, localize, vo, relpose, obstacles,
                   lod, view, index, batch, fuse, tiled, pipeline, colorize, defaults):
        module.add_parser(sub)
    for command in _leaf_parsers(sub):
        if "--no-progress" not in command._option_string_actions:
            command.add_argument("--no-progress", action="store_true", help="no progress bars (they are shown only on "
                                 "a terminal anyway)")
    return p


def _leaf_parsers(sub: argparse._SubParsersAction):
    """Every command's parser, the steps of two-level commands (tiled filter, batch georef) included."""
    for parser in sub.choices.values():
        nested = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
        if nested:
            yield from _leaf_parsers(nested[0])
        else:
            yield parser


def kernels_cached() -> bool:
    """Whether numba has cached compiled kernels of this install (index files beside the modules, or in
    NUMBA_CACHE_DIR): without them the first command spends most of its time compiling, which is said."""
    import os
    from pathlib import Path

    import mapfuse

    roots = [Path(mapfuse.__file__).parent]
    if os.environ.get("NUMBA_CACHE_DIR"):
        roots.append(Path(os.environ["NUMBA_CACHE_DIR"]))
    return any(next(root.rglob("*.nbi"), None) is not None for root in roots if root.is_dir())


def on_terminal() -> bool:
    """The compile notice is for a person watching: piped or captured stderr keeps its one-line errors."""
    return sys.stderr.isatty()


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # --help, --version (0) or a usage error (EXIT_USAGE, one line on stderr)
        return int(exc.code or 0)
    setup_logging(args.verbose, args.quiet, getattr(args, "no_progress", False))
    if not getattr(args, "func", None):
        parser.print_help()
        return EXIT_USAGE
    if args.command != "defaults" and on_terminal() and not kernels_cached():
        status("first run: compiling mapfuse's numba kernels as they are needed (cached: later runs skip this)")
    try:
        return int(args.func(args) or 0)
    except MapfuseError as exc:
        print(f"mapfuse {args.command}: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print("mapfuse: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except Exception as exc:  # a bug, not the user's input: say so in one line, the traceback with -v
        if args.verbose:
            import traceback

            traceback.print_exc()
        print(f"mapfuse {args.command}: internal error: {type(exc).__name__}: {exc} "
              "(please report it; -v shows the traceback)", file=sys.stderr)
        return EXIT_INTERNAL


if __name__ == "__main__":
    sys.exit(main())
