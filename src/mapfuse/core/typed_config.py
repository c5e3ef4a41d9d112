"""Typed configs, validated at construction (pydantic dataclasses): the one mechanism every section uses.

Types, ranges and choices are checked when a config is made (also by ``dataclasses.replace``), and a
bad value raises :class:`InputError` with one line naming the key. ``None`` means "derive from the
data": the stage that derives it says so in its result, and never overrides a value the user set."""

from __future__ import annotations

import math
from dataclasses import fields
from typing import Annotated, Any, Optional

import numpy as np
from pydantic import BeforeValidator, ConfigDict, Field, ValidationError
from pydantic.dataclasses import dataclass

from mapfuse.core.errors import InputError


def _number(v: Any) -> Any:
    # YAML "20" or "abc" is a typo to report, not a value to coerce
    if isinstance(v, (str, bytes, bool, np.bool_)):
        raise ValueError(f"expected a number, got {type(v).__name__} {v!r}")
    return v


def _integer(v: Any) -> Any:
    if isinstance(v, (str, bytes, bool, np.bool_)):
        raise ValueError(f"expected an integer, got {type(v).__name__} {v!r}")
    if isinstance(v, np.integer):
        return int(v)
    if isinstance(v, (float, np.floating)) and float(v).is_integer():
        return int(v)
    if not isinstance(v, int):
        raise ValueError(f"expected an integer, got {type(v).__name__} {v!r}")
    return v


def _boolean(v: Any) -> Any:
    if isinstance(v, (bool, np.bool_)):
        return bool(v)
    raise ValueError(f"expected true or false, got {type(v).__name__} {v!r}")


def _viewpoint(v: Any) -> Any:
    if v is None:
        return None
    try:
        t = tuple(float(_number(x)) for x in v)
    except (TypeError, ValueError):
        raise ValueError(f"viewpoint must be 3 finite numbers, got {v!r}") from None
    if len(t) != 3 or not all(math.isfinite(x) for x in t):
        raise ValueError(f"viewpoint must be 3 finite numbers, got {v!r}")
    return t


Int = Annotated[int, BeforeValidator(_integer)]
Bool = Annotated[bool, BeforeValidator(_boolean)]
Num = Annotated[float, BeforeValidator(_number), Field(allow_inf_nan=False)]
Pos = Annotated[float, BeforeValidator(_number), Field(gt=0, allow_inf_nan=False)]
NonNeg = Annotated[float, BeforeValidator(_number), Field(ge=0, allow_inf_nan=False)]
Fraction = Annotated[float, BeforeValidator(_number), Field(ge=0, le=1)]
Viewpoint = Annotated[Optional[tuple[float, float, float]], BeforeValidator(_viewpoint)]
CONFIG = ConfigDict(extra="forbid")


def error_line(exc: ValidationError, prefix: str) -> str:
    """One line for the first problem, naming the key (dotted for nested configs)."""
    err = exc.errors()[0]
    loc = ".".join(str(x) for x in err["loc"] if not isinstance(x, int))
    key = loc.split(".")[-1] if loc else ""
    where = f"{prefix}.{loc}" if loc else prefix
    if err["type"] in ("unexpected_keyword_argument", "extra_forbidden"):
        parent = loc.rpartition(".")[0]  # the branch that holds the bad key (lod, obstacles, ...)
        return f"{prefix}.{parent}: unknown key {key!r}" if parent else f"{prefix}: unknown key {key!r}"
    if err["type"] == "literal_error":
        expected = err.get("ctx", {}).get("expected", "")
        return f"{where}: unknown {key} {err.get('input')!r}; use one of {expected}"
    if err["type"] == "value_error":  # our own validators name the value already
        return f"{where}: {err['msg'].removeprefix('Value error, ')}"
    return f"{where}: {err['msg']} (got {err.get('input')!r})"


def typed_config(cls):
    """A pydantic dataclass whose construction errors are one-line InputErrors."""
    cls = dataclass(config=CONFIG)(cls)
    init = cls.__init__

    def __init__(self, *args, **kwargs):
        try:
            init(self, *args, **kwargs)
        except ValidationError as exc:
            raise InputError(error_line(exc, cls.__name__)) from None

    __init__.__doc__ = init.__doc__
    cls.__init__ = __init__
    return cls


def config_from_dict(cls, data: dict | None, prefix: str | None = None, overrides: dict | None = None):
    """Build a config from a YAML/JSON dict; a bad key or value raises one InputError line naming it.

    ``overrides``: values that replace the file's (CLI flags); None entries are flags not given."""
    name = prefix or cls.__name__
    if data is None and not overrides:
        return cls()
    data = {} if data is None else data
    if not isinstance(data, dict):
        raise InputError(f"{name}: expected a mapping, got {type(data).__name__}")
    if overrides:
        data = {**data, **{k: v for k, v in overrides.items() if v is not None}}
    known = {f.name for f in fields(cls)}
    for key in data:
        if key not in known:
            raise InputError(f"{name}: unknown key {key!r}; known: {', '.join(sorted(known))}")
    try:
        return cls(**data)
    except InputError as exc:
        msg = str(exc)
        raise InputError(msg.replace(cls.__name__, name, 1) if prefix else msg) from None
