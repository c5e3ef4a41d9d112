"""The configuration reference, generated from the config tree itself (``mapfuse.config.MapfuseConfig``).

Run by the mkdocs hook (``docs/hooks.py``) on every build, so the page cannot go stale: each section's keys,
types and defaults come from the models (the same values ``mapfuse defaults`` prints), and each key's note is
the comment written beside it (or just above it) in the model's source.

    PYTHONPATH=src python docs/gen_config.py > /tmp/configuration.md     # the page body, to read it alone
"""

from __future__ import annotations

import dataclasses
import inspect
import json
import io
import re
import tokenize
import typing
from typing import Any

from pydantic import BaseModel

_FIELD_LINE = re.compile(r"^(\s+)([A-Za-z_][A-Za-z0-9_]*)\s*:")


def _field_comments(cls: type) -> dict[str, str]:
    """Each field's comment: the full-line comments just above it, then the one at the end of its line."""
    try:
        source = inspect.getsource(cls)
    except (OSError, TypeError):
        return {}
    lines = source.splitlines()
    start = next(i for i, line in enumerate(lines) if line.lstrip().startswith("class "))
    trailing: dict[int, str] = {}
    for tok in tokenize.generate_tokens(io.StringIO(source).readline):
        if tok.type == tokenize.COMMENT and lines[tok.start[0] - 1][: tok.start[1]].strip():
            trailing[tok.start[0] - 1] = tok.string.lstrip("#").strip()
    body_indent = None
    notes: dict[str, str] = {}
    above: list[str] = []
    for i, line in enumerate(lines[start + 1:], start=start + 1):
        stripped = line.strip()
        indent = len(line) - len(line.lstrip())
        if body_indent is None and stripped and not stripped.startswith(("@", '"""')):
            body_indent = indent
        if stripped.startswith("#") and indent == body_indent:
            above.append(stripped.lstrip("#").strip())
            continue
        match = _FIELD_LINE.match(line)
        if match and len(match.group(1)) == body_indent:
            parts = above + ([trailing[i]] if i in trailing else [])
            notes[match.group(2)] = " ".join(parts)
        if stripped and not stripped.startswith("#"):
            above = []
    return notes


def _fields(cls: type) -> list[tuple[str, str, Any]]:
    """(YAML key, attribute name, annotation) of a pydantic model or a (pydantic) dataclass."""
    hints = typing.get_type_hints(cls, include_extras=False)
    if isinstance(cls, type) and issubclass(cls, BaseModel):
        return [(f.alias or name, name, hints.get(name, f.annotation)) for name, f in cls.model_fields.items()]
    return [(f.name, f.name, hints.get(f.name, f.type)) for f in dataclasses.fields(cls)]


def _nested(annotation: Any) -> type | None:
    """The config class a field holds, when it holds one (a nested section)."""
    if isinstance(annotation, type) and (issubclass(annotation, BaseModel) or dataclasses.is_dataclass(annotation)):
        return annotation
    return None


def _type_name(annotation: Any) -> str:
    text = getattr(annotation, "__name__", None) if isinstance(annotation, type) else None
    text = text or str(annotation).replace("typing.", "")
    return re.sub(r"\bNoneType\b", "None", text)


def _value(value: Any) -> str:
    text = json.dumps(value)
    return text.replace("|", "\\|")


def _section(path: str, cls: type, values: dict, out: list[str]) -> None:
    notes = _field_comments(cls)
    rows, children = [], []
    for key, attr, annotation in _fields(cls):
        nested = _nested(annotation)
        if nested is not None and isinstance(values.get(key), dict):
            children.append((f"{path}.{key}", nested, values[key]))
            continue
        note = notes.get(attr, "").replace("|", "\\|")
        rows.append(f"| `{key}` | `{_value(values.get(key))}` | `{_type_name(annotation)}` | {note} |")
    out.append(f"{'##' if '.' not in path else '###'} `{path}`\n")
    doc = inspect.getdoc(cls)
    if doc and not doc.startswith(cls.__name__ + "("):  # a dataclass without a docstring gets its signature
        out.append(doc.split("\n\n")[0] + "\n")
    out.append(f"Defined by `{cls.__module__}.{cls.__qualname__}`.\n")
    if rows:
        out += ["| key | default | type | note |", "|---|---|---|---|", *rows, ""]
    for child in children:
        _section(*child, out)


def reference_markdown() -> str:
    """Every section of the tree with its keys, defaults, types and the source's notes, as Markdown."""
    from mapfuse.config import MapfuseConfig, defaults

    values = defaults("all")
    out: list[str] = []
    for key, _attr, annotation in _fields(MapfuseConfig):
        _section(key, _nested(annotation), values[key], out)
    return "\n".join(out)


if __name__ == "__main__":
    print(reference_markdown())
