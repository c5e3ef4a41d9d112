"""The one check every reader makes before it opens a file: a missing path, a folder or an unreadable file is
one FileFormatError line (exit 2), never a raw FileNotFoundError / IsADirectoryError from deep inside a
parser (on main `georef --reference missing.las` ended as "internal error: FileNotFoundError")."""

from __future__ import annotations

import os
from pathlib import Path

from mapfuse.core.errors import FileFormatError


def require_file(path: str | os.PathLike, what: str = "file") -> Path:
    """``path`` as a Path when it is an existing regular file this process may read."""
    path = Path(path)
    if not path.exists():
        raise FileFormatError(f"{path}: no such {what}")
    if path.is_dir():
        raise FileFormatError(f"{path}: is a folder, not a {what}")
    if not os.access(path, os.R_OK):
        raise FileFormatError(f"{path}: permission denied reading the {what}")
    return path
