"""YAML loaded safely: a size cap, a nesting-depth cap and an alias cap checked on the event stream before any
object is built (deep nesting would otherwise end in a RecursionError, aliases in an exponential expansion), and
duplicate keys refused (PyYAML keeps the last one without a word, so an edited copy of a setting silently wins)."""

from __future__ import annotations

import functools
import os
from pathlib import Path

from mapfuse.core.errors import FileFormatError, InputError
from mapfuse.io.limits import DEFAULT_LIMITS, ReaderLimits


def read_text_file(path: str | os.PathLike, what: str = "file", max_bytes: int | None = None) -> str:
    """The text of a file, or one FileFormatError line saying why not (missing, a folder, unreadable, binary)."""
    from mapfuse.io.paths import require_file

    path = require_file(path, what)
    try:
        if max_bytes is not None and path.stat().st_size > max_bytes:
            raise FileFormatError(f"{path}: {what} is {path.stat().st_size} bytes; the limit is {max_bytes}")
        data = path.read_bytes()
    except FileNotFoundError:
        raise FileFormatError(f"{path}: no such {what}") from None
    except IsADirectoryError:
        raise FileFormatError(f"{path}: is a folder, not a {what}") from None
    except PermissionError:
        raise FileFormatError(f"{path}: permission denied reading the {what}") from None
    except OSError as exc:
        raise FileFormatError(f"{path}: cannot read the {what} ({exc.strerror or exc})") from None
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise FileFormatError(f"{path}: not a UTF-8 text {what} (byte {exc.start})") from None


def check_yaml_structure(text: str, source: str, limits: ReaderLimits = DEFAULT_LIMITS) -> None:
    import yaml

    depth = aliases = 0
    try:
        for event in yaml.parse(text, Loader=yaml.SafeLoader):
            if isinstance(event, (yaml.MappingStartEvent, yaml.SequenceStartEvent)):
                depth += 1
                if depth > limits.max_yaml_depth:
                    raise FileFormatError(f"{source}: YAML nested deeper than {limits.max_yaml_depth} levels")
            elif isinstance(event, (yaml.MappingEndEvent, yaml.SequenceEndEvent)):
                depth -= 1
            elif isinstance(event, yaml.AliasEvent):
                aliases += 1
                if aliases > limits.max_yaml_aliases:
                    raise FileFormatError(f"{source}: YAML uses more than {limits.max_yaml_aliases} aliases")
    except yaml.YAMLError as exc:
        raise FileFormatError(f"{source}: invalid YAML ({str(exc).splitlines()[0]})") from None


class DuplicateKeyError(Exception):
    def __init__(self, key, line: int):
        super().__init__(key, line)
        self.key, self.line = key, line


@functools.lru_cache(maxsize=None)
def _unique_key_loader():
    import yaml

    class UniqueKeyLoader(yaml.SafeLoader):
        def construct_mapping(self, node, deep=False):
            seen = set()
            for key_node, _ in node.value:
                if key_node.tag == "tag:yaml.org,2002:merge":  # `<<: *base` entries may be overridden: allowed
                    continue
                key = self.construct_object(key_node, deep=True)
                try:
                    duplicate = key in seen
                except TypeError:  # an unhashable key: the base constructor names it
                    continue
                if duplicate:
                    raise DuplicateKeyError(key, key_node.start_mark.line + 1)
                seen.add(key)
            return super().construct_mapping(node, deep)

    return UniqueKeyLoader


def safe_load_yaml_text(text: str, source: str, limits: ReaderLimits = DEFAULT_LIMITS):
    import yaml

    if len(text) > limits.max_yaml_bytes:
        raise FileFormatError(f"{source}: YAML is {len(text)} characters; the limit is {limits.max_yaml_bytes}")
    check_yaml_structure(text, source, limits)
    try:
        return yaml.load(text, Loader=_unique_key_loader())  # noqa: S506 - a SafeLoader subclass
    except DuplicateKeyError as exc:
        raise FileFormatError(f"{source}:{exc.line}: duplicate key {exc.key!r} (YAML would keep only the last "
                              "one)") from None
    except yaml.YAMLError as exc:
        raise FileFormatError(f"{source}: invalid YAML ({str(exc).splitlines()[0]})") from None
    except (RecursionError, MemoryError, ValueError, OverflowError) as exc:
        raise FileFormatError(f"{source}: YAML cannot be loaded ({type(exc).__name__})") from None


def load_yaml_file(path: str | os.PathLike, limits: ReaderLimits = DEFAULT_LIMITS, what: str = "config file"):
    """A YAML file's content (any type) after the size, depth and alias checks."""
    text = read_text_file(path, what, limits.max_yaml_bytes)
    return safe_load_yaml_text(text, str(path), limits)


def load_config_file(path: str | os.PathLike | None) -> dict:
    """A YAML config as a dict ({} for no file or an empty one); anything but a mapping is refused."""
    if path is None:
        return {}
    data = load_yaml_file(path)
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise InputError(f"{path}: the config must be a mapping of keys to values")
    return data
