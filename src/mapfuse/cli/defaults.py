"""`mapfuse defaults`: print every config with its default values as YAML (a starting file for --config)."""

from __future__ import annotations

import argparse

from mapfuse.cli.common import examples


# the config tree's branches (mapfuse.config.BRANCHES; named here so that the parser imports no pydantic)
SECTIONS = ("georef", "fine", "global", "vo", "mapping", "obstacles", "lod", "anchor", "pipeline")


def add_parser(sub) -> None:
    p = sub.add_parser("defaults", help="print the default config tree as YAML (every section, or one)",
                       epilog=examples("mapfuse defaults georef > georef.yaml", "mapfuse defaults all"))
    p.add_argument("which", nargs="?", choices=SECTIONS + ("all",), default="all",
                   help="which config to print (default: all)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import yaml

    from mapfuse.config import defaults

    print(yaml.safe_dump(defaults(args.which), sort_keys=False), end="")
    return 0
