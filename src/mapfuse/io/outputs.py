"""Whole output sets: a command's files appear in their folder all together, or the folder keeps what it held.

The files are written into a temporary folder beside the target (same file system), a manifest (names,
sizes, SHA-256, command, version) is written last, and the folder is swapped into place in one step
(``renameat2(RENAME_EXCHANGE)`` where the kernel has it, two renames otherwise, repaired on the next run).
Temporary folders left by killed runs are removed by the next run into the same target. Paths are checked
before any work starts: a folder is needed, it is writable, it is not an input, and it holds no earlier run
unless ``overwrite`` (a non-empty folder without a manifest, which mapfuse did not write, is never replaced).
"""

from __future__ import annotations

import contextlib
import ctypes
import hashlib
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

from mapfuse.core.errors import InputError
from mapfuse.io.atomic import file_mode, pid_alive

MANIFEST = "manifest.json"
_TMP_TAG = ".mapfuse-tmp-"
_OLD_TAG = ".mapfuse-old-"
_RENAME_EXCHANGE = 2
_AT_FDCWD = -100


def _resolved(p: str | os.PathLike) -> Path:
    return Path(p).expanduser().resolve()


def check_output_file(path: str | os.PathLike, inputs=(), flag: str = "output") -> Path:
    """A single output file: not a folder, not one of the inputs, in a folder that can be written."""
    path = Path(path)
    if path.is_dir():
        raise InputError(f"{flag} {path}: is a folder; a file name is needed")
    target = _resolved(path)
    for inp in inputs:
        if inp is not None and _resolved(inp) == target:
            raise InputError(f"{flag} {path}: is also an input; choose another output name")
    _check_parent_writable(path, flag)
    return path


def check_output_folder(target: str | os.PathLike, inputs=(), overwrite: bool = False,
                        flag: str = "-o/--output", written_by_mapfuse=None) -> Path:
    """The one check every command's output folder passes before any work.

    Refused: a file where the folder should be; a place that cannot be written; a folder that is, holds or
    lies inside an input; a non-empty folder without a mapfuse manifest (never replaced, ``overwrite`` or
    not); an earlier mapfuse set unless ``overwrite``. Temporary folders of killed runs are swept first.
    ``written_by_mapfuse(folder)`` tells an earlier run of this command (default: the set's manifest).
    """
    ours = written_by_mapfuse or is_output_set
    t = Path(target)
    if t.exists() and not t.is_dir():
        raise InputError(f"{flag} {t}: is a file; an output folder is needed")
    _check_parent_writable(t / "x", flag) if t.is_dir() else _check_parent_writable(t, flag)
    resolved = _resolved(t)
    for inp in inputs:
        if inp is None:
            continue
        r = _resolved(inp)
        if r == resolved or resolved in r.parents:
            raise InputError(f"{flag} {t}: holds the input {inp}; replacing the folder would delete it")
        if r in resolved.parents:
            raise InputError(f"{flag} {t}: lies inside the input {inp}; choose a folder outside it")
    remove_stale(t)
    if t.is_dir() and any(t.iterdir()):
        if not ours(t):  # never replace a folder mapfuse did not write, --overwrite or not
            raise InputError(f"{flag} {t}: was not written by mapfuse (not a mapfuse output set); "
                             "choose another folder")
        if not overwrite:
            raise InputError(f"{flag} {t}: holds an earlier mapfuse run; pass --overwrite to replace it")
    return t


def is_output_set(folder: str | os.PathLike) -> bool:
    """Whether ``folder`` carries the manifest mapfuse writes last into every output set."""
    return (Path(folder) / MANIFEST).is_file()


def _check_parent_writable(path: Path, flag: str) -> None:
    parent = _resolved(path).parent
    probe = parent
    while not probe.exists():
        probe = probe.parent
    if not probe.is_dir():
        raise InputError(f"{flag} {path}: {probe} is a file, not a folder")
    if not os.access(probe, os.W_OK | os.X_OK):
        raise InputError(f"{flag} {path}: {probe} is not writable")


def _siblings(target: Path, tag: str) -> list[tuple[Path, int]]:
    out = []
    if not target.parent.is_dir():
        return out
    prefix = f".{target.name}{tag}"
    for p in target.parent.iterdir():
        if p.name.startswith(prefix):
            try:
                pid = int(p.name[len(prefix):].split("-")[0])
            except ValueError:
                pid = -1
            out.append((p, pid))
    return out


def remove_stale(target: str | os.PathLike) -> list[Path]:
    """Remove temporary folders of dead runs into ``target``; restore a previous set a killed swap left aside."""
    target = Path(target)
    removed = []
    olds = [(p, pid) for p, pid in _siblings(target, _OLD_TAG) if not pid_alive(pid)]
    if not target.exists() and olds:  # killed between the two renames of the fallback swap
        newest = max(olds, key=lambda x: x[0].stat().st_mtime)[0]
        os.rename(newest, target)
        olds = [o for o in olds if o[0] != newest]
    for p, pid in _siblings(target, _TMP_TAG) + olds:
        if p.exists() and not pid_alive(pid):
            shutil.rmtree(p, ignore_errors=True)
            removed.append(p)
    return removed


def _exchange(a: Path, b: Path) -> bool:
    """Atomically swap two paths (Linux renameat2); False where the kernel or file system cannot."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        fn = libc.renameat2
    except (OSError, AttributeError):
        return False
    fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    return fn(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) == 0


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def verify_manifest(folder: str | os.PathLike) -> dict:
    """The manifest of a complete output set, checked against the files; InputError when anything differs."""
    folder = Path(folder)
    try:
        manifest = json.loads((folder / MANIFEST).read_text())
    except (OSError, ValueError) as exc:
        raise InputError(f"{folder}: no readable {MANIFEST} ({exc})") from None
    names = {f["name"] for f in manifest["files"]}
    present = {p.relative_to(folder).as_posix() for p in folder.rglob("*") if not p.is_dir()} - {MANIFEST}
    if names != present:
        raise InputError(f"{folder}: files {sorted(names ^ present)} differ from the manifest")
    for f in manifest["files"]:
        p = folder / f["name"]
        if p.stat().st_size != f["bytes"] or _sha256(p) != f["sha256"]:
            raise InputError(f"{folder}: {f['name']} does not match the manifest")
    return manifest


class OutputSet:
    """``with OutputSet(target, inputs=..., overwrite=...) as folder:`` write files into ``folder``."""

    def __init__(self, target: str | os.PathLike, inputs=(), overwrite: bool = False, command=None,
                 flag: str = "-o/--output"):
        self.target = Path(target)
        self.inputs = [i for i in inputs if i is not None]
        self.overwrite = overwrite
        self.command = list(command) if command is not None else list(sys.argv)
        self.flag = flag
        self.tmp: Path | None = None

    def check(self) -> OutputSet:
        """Before the work: raise InputError naming the flag if the set could not be written as asked."""
        check_output_folder(self.target, self.inputs, self.overwrite, self.flag)
        return self

    def __enter__(self) -> Path:
        self.check()
        self.target.parent.mkdir(parents=True, exist_ok=True)
        self.tmp = Path(tempfile.mkdtemp(prefix=f".{self.target.name}{_TMP_TAG}{os.getpid()}-",
                                         dir=self.target.parent))
        return self.tmp

    def __exit__(self, exc_type, exc, tb) -> None:
        tmp = self.tmp
        if exc_type is not None:
            shutil.rmtree(tmp, ignore_errors=True)
            return
        try:
            self._finish(tmp)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise

    def _finish(self, tmp: Path) -> None:
        from mapfuse import __version__

        mode = file_mode()
        files = []
        for p in sorted(tmp.rglob("*")):  # subfolders (a viewer, a VO run) belong to the set, by relative path
            if p.is_symlink():  # a linked folder (the served viewer's octree) is not part of the set
                continue
            if p.is_dir():
                os.chmod(p, mode | (mode & 0o444) >> 2)
                continue
            os.chmod(p, mode)
            files.append({"name": p.relative_to(tmp).as_posix(), "bytes": p.stat().st_size, "sha256": _sha256(p)})
        manifest = {"mapfuse_version": __version__, "command": self.command,
                    "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "files": files}
        with open(tmp / MANIFEST, "w") as fh:  # last: its presence marks the set complete
            json.dump(manifest, fh, indent=2)
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp / MANIFEST, mode)
        os.chmod(tmp, mode | (mode & 0o444) >> 2)  # 0755: readable folders are searchable
        self._swap(tmp)

    def _swap(self, tmp: Path) -> None:
        t = self.target
        if t.exists() and any(t.iterdir()) and not (self.overwrite and (t / MANIFEST).is_file()):
            raise InputError(f"{self.flag} {t}: another process wrote into it meanwhile; nothing replaced")
        replace_folder(tmp, t)


def replace_folder(staged: str | os.PathLike, target: str | os.PathLike) -> None:
    """Put a finished folder in place of ``target`` (which may not exist): one atomic exchange where the
    kernel offers it, else the old folder steps aside under a name the next run's stale-folder sweep knows."""
    staged, target = Path(staged), Path(target)
    if target.is_dir() and any(target.iterdir()) and not is_output_set(target):  # the last line of defence
        raise InputError(f"{target}: was not written by mapfuse (not a mapfuse output set); nothing replaced")
    if not target.exists():
        os.rename(staged, target)
        return
    if _exchange(staged, target):
        shutil.rmtree(staged, ignore_errors=True)  # now holds the previous folder
        return
    old = target.parent / f".{target.name}{_OLD_TAG}{os.getpid()}-{os.urandom(4).hex()}"
    os.rename(target, old)
    os.rename(staged, target)
    with contextlib.suppress(OSError):
        shutil.rmtree(old)
