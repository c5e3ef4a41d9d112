"""mkdocs hook: pages that are generated from the code on every build, so they cannot drift from it.

- ``<!-- config-reference -->``: the whole config tree (docs/gen_config.py).
- ``<!-- help: COMMAND [STEP] -->``: that command's ``--help`` text, from the CLI's own parser
  (``<!-- help -->``: ``mapfuse --help``).
"""

from __future__ import annotations

import argparse
import os
import re
import sys
from pathlib import Path

DOCS = Path(__file__).resolve().parent

_HELP = re.compile(r"<!-- help(?:: ([a-z0-9 _-]+?))? -->")
_CONFIG = "<!-- config-reference -->"


def _subparser(parser: argparse.ArgumentParser, names: list[str]) -> argparse.ArgumentParser:
    for name in names:
        actions = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
        if not actions or name not in actions[0].choices:
            raise ValueError(f"docs: no command 'mapfuse {' '.join(names)}' (<!-- help: ... --> marker)")
        parser = actions[0].choices[name]
    return parser


def command_help(command: str) -> str:
    """``mapfuse COMMAND --help`` as the terminal shows it at 100 columns."""
    os.environ["COLUMNS"] = "100"  # argparse wraps to the terminal; the page should not depend on it
    from mapfuse.cli.main import build_parser

    return _subparser(build_parser(), command.split()).format_help()


def _help_block(command: str | None) -> str:
    command = command or ""
    shown = " ".join(["mapfuse", *command.split(), "--help"])
    return f"```text\n$ {shown}\n{command_help(command)}```"


def on_startup(command, dirty) -> None:
    # document this checkout, not whatever mapfuse is installed (mkdocs restores sys.path after loading hooks)
    for folder in (DOCS, DOCS.parent / "src"):
        if str(folder) not in sys.path:
            sys.path.insert(0, str(folder))


def on_page_markdown(markdown: str, page, config, files) -> str:
    if _CONFIG in markdown:
        from gen_config import reference_markdown

        markdown = markdown.replace(_CONFIG, reference_markdown())
    return _HELP.sub(lambda m: _help_block(m.group(1)), markdown)
