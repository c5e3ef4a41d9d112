"""`mapfuse defaults`: print every config with its default values as YAML (a starting file for --config)."""

from __future__ import annotations

import argparse

from mapfuse.cli.common import examples


def add_parser(sub) -> None:
    p = sub.add_parser("defaults", help="print the default config tree as YAML (every section, or one)",
                       epilog=examples("mapfuse defaults georef > georef.yaml", "mapfuse defaults all"))
    p.add_argument("which", nargs="?", choices=("georef", "fine", "global", "vo", "obstacles", "lod", "all"), default="all",
                   help="which config to print (default: all)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import yaml

    from mapfuse.config import defaults

    print(yaml.safe_dump(defaults(args.which), sort_keys=False), end="")
    return 0
