"""YAML lists of named entries (batch jobs, fusion sessions): every problem names the entry and the key
before anything runs; file paths are relative to the YAML file and must exist."""

from __future__ import annotations

from pathlib import Path

from mapfuse.core.errors import InputError


def load_entries(path: str | Path, key: str, known: tuple[str, ...], path_keys: tuple[str, ...],
                 required: tuple[str, ...], min_entries: int = 1) -> list[tuple[str, dict]]:
    """[(where, entry)] with path keys resolved to absolute paths; ``where`` names the entry for errors."""
    import yaml

    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text())
    except FileNotFoundError:
        raise InputError(f"{path}: no such file") from None
    except yaml.YAMLError as exc:
        raise InputError(f"{path}: invalid YAML ({str(exc).splitlines()[0]})") from None
    if not isinstance(data, dict) or not isinstance(data.get(key), list) or len(data[key]) < min_entries:
        raise InputError(f"{path}: expected a mapping with a {key!r} list of at least {min_entries} entries")
    extra = set(data) - {key}
    if extra:
        raise InputError(f"{path}: unknown top-level key {sorted(extra)[0]!r} (only {key!r})")
    base = path.resolve().parent
    out, names = [], set()
    for i, entry in enumerate(data[key]):
        where = f"{path}: {key}[{i}]"
        if not isinstance(entry, dict):
            raise InputError(f"{where}: must be a mapping of {', '.join(known)}")
        unknown = set(entry) - set(known)
        if unknown:
            raise InputError(f"{where}: unknown key {sorted(unknown)[0]!r}; known: {', '.join(known)}")
        for k in required:
            if entry.get(k) in (None, ""):
                raise InputError(f"{where}: missing {k!r}")
        name = str(entry["name"])
        if name in names:
            raise InputError(f"{where}: duplicate name {name!r}")
        names.add(name)
        where = f"{where} ({name})"
        resolved = dict(entry, name=name)
        for k in path_keys:
            if entry.get(k) is None:
                continue
            p = (base / str(entry[k])).resolve()
            if not p.is_file():
                raise InputError(f"{where}: {k} file {p} does not exist")
            resolved[k] = str(p)
        out.append((where, resolved))
    return out
