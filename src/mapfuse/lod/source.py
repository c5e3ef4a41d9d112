"""Chunked point input for the out-of-core build: LAS/LAZ and NPY are streamed, other formats read whole.

A source is read several times (bounds, counts, partitioning); each pass yields record arrays of at most
``read_points`` points with non-finite points already removed.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mapfuse.core.cloud import PointCloud
from mapfuse.core.errors import FileFormatError, InputError
from mapfuse.lod.records import DEFAULT_GREY, RECORD, from_cloud

log = logging.getLogger(__name__)


@dataclass
class Bounds:
    lo: np.ndarray
    hi: np.ndarray
    count: int  # finite points
    dropped: int  # points with NaN/inf coordinates, left out


class RecordSource:
    """Base: subclasses implement ``_raw_chunks``; finite filtering and bounds are shared."""

    name = "points"

    crs_wkt = ""  # coordinate reference system of the coordinates (WKT); "" when the input has none

    def __init__(self, read_points: int) -> None:
        self.read_points = read_points
        self._bounds: Bounds | None = None

    def _raw_chunks(self) -> Iterator[np.ndarray]:
        raise NotImplementedError

    def _observe(self, rec: np.ndarray) -> None:
        """Hook for per-source statistics gathered on the bounds pass."""

    def chunks(self) -> Iterator[np.ndarray]:
        for rec in self._raw_chunks():
            ok = np.isfinite(rec["x"]) & np.isfinite(rec["y"]) & np.isfinite(rec["z"])
            yield rec if ok.all() else rec[ok]

    def bounds(self) -> Bounds:
        if self._bounds is None:
            lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
            count = total = 0
            for rec in self._raw_chunks():
                total += len(rec)
                ok = np.isfinite(rec["x"]) & np.isfinite(rec["y"]) & np.isfinite(rec["z"])
                if not ok.any():
                    continue
                self._observe(rec)
                p = np.column_stack([rec["x"][ok], rec["y"][ok], rec["z"][ok]])
                lo, hi = np.minimum(lo, p.min(axis=0)), np.maximum(hi, p.max(axis=0))
                count += int(ok.sum())
            if count == 0:
                raise InputError(f"{self.name}: no points with finite coordinates")
            if total > count:
                log.warning("%s: left out %d points with NaN/inf coordinates", self.name, total - count)
            self._bounds = Bounds(lo, hi, count, total - count)
        return self._bounds


class ArraySource(RecordSource):
    def __init__(self, records: np.ndarray, read_points: int, name: str = "points") -> None:
        super().__init__(read_points)
        if records.dtype != RECORD:
            raise InputError("records must have the mapfuse.lod RECORD dtype")
        self.records, self.name = records, name

    def _raw_chunks(self) -> Iterator[np.ndarray]:
        for s in range(0, len(self.records), self.read_points):
            yield self.records[s:s + self.read_points]


class LasSource(RecordSource):
    """LAS/LAZ streamed with laspy: classification -> classification, point_source_id -> label (robot)."""

    def __init__(self, path: Path, read_points: int) -> None:
        super().__init__(read_points)
        self.path, self.name = path, str(path)
        import laspy

        try:
            with laspy.open(str(path)) as fh:
                dims = set(fh.header.point_format.dimension_names)
                crs = fh.header.parse_crs()
        except Exception as exc:  # laspy raises many types for corrupt files
            raise FileFormatError(f"{path}: cannot read as LAS ({type(exc).__name__}: {exc})") from None
        self.crs_wkt = crs.to_wkt() if crs is not None else ""
        self.has_rgb = {"red", "green", "blue"} <= dims
        self._rgb_peak = 0  # 8-bit colours stored in 16-bit fields are stretched; seen on the bounds pass

    def _raw_chunks(self) -> Iterator[np.ndarray]:
        import laspy

        with laspy.open(str(self.path)) as fh:
            for pts in fh.chunk_iterator(self.read_points):
                rec = np.zeros(len(pts), dtype=RECORD)
                rec["x"], rec["y"], rec["z"] = np.asarray(pts.x), np.asarray(pts.y), np.asarray(pts.z)
                rec["intensity"] = pts.intensity
                rec["classification"] = pts.classification
                rec["label"] = pts.point_source_id
                rec["weight"] = 1
                if self.has_rgb:
                    for c in ("red", "green", "blue"):
                        rec[c] = pts[c]
                else:
                    rec["red"] = rec["green"] = rec["blue"] = DEFAULT_GREY
                yield rec

    def _observe(self, rec: np.ndarray) -> None:
        if self.has_rgb and len(rec):
            self._rgb_peak = max(self._rgb_peak, int(rec["red"].max()), int(rec["green"].max()),
                                 int(rec["blue"].max()))

    def chunks(self) -> Iterator[np.ndarray]:
        self.bounds()
        stretch = self.has_rgb and 0 < self._rgb_peak <= 255
        for rec in super().chunks():
            if stretch:
                for c in ("red", "green", "blue"):
                    rec[c] = rec[c] * 257
            yield rec


class NpySource(RecordSource):
    """N x (3|4) .npy read in blocks from the file (column 4 is intensity).

    Plain reads, not a memory map: mapped pages of a 3 GB input would count as the process's memory.
    """

    def __init__(self, path: Path, read_points: int) -> None:
        super().__init__(read_points)
        self.path, self.name = path, str(path)
        try:
            with open(path, "rb") as fh:
                version = np.lib.format.read_magic(fh)
                read_header = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                               else np.lib.format.read_array_header_2_0)
                shape, fortran, dtype = read_header(fh)
                self.data_offset = fh.tell()
        except Exception as exc:
            raise FileFormatError(f"{path}: cannot read as NPY ({type(exc).__name__}: {exc})") from None
        if len(shape) != 2 or shape[1] < 3 or fortran or dtype.hasobject:
            raise FileFormatError(f"{path}: NPY array has shape {shape}; expected a C-ordered N x 3 or more columns")
        self.shape, self.dtype = shape, dtype

    def _raw_chunks(self) -> Iterator[np.ndarray]:
        rows, cols = self.shape
        with open(self.path, "rb") as fh:
            fh.seek(self.data_offset)
            for s in range(0, rows, self.read_points):
                n = min(self.read_points, rows - s)
                block = np.fromfile(fh, dtype=self.dtype, count=n * cols).reshape(n, cols).astype(np.float64, copy=False)
                rec = np.zeros(n, dtype=RECORD)
                rec["x"], rec["y"], rec["z"] = block[:, 0], block[:, 1], block[:, 2]
                if cols >= 4:
                    rec["intensity"] = np.clip(np.nan_to_num(np.round(block[:, 3])), 0, 65535)
                rec["red"] = rec["green"] = rec["blue"] = DEFAULT_GREY
                rec["weight"] = 1
                yield rec


def open_source(data: str | Path | PointCloud | np.ndarray, read_points: int) -> RecordSource:
    """A source for a file path, a PointCloud, or an array of RECORD."""
    if isinstance(data, PointCloud):
        return ArraySource(from_cloud(data), read_points)
    if isinstance(data, np.ndarray):
        return ArraySource(data, read_points)
    path = Path(data)
    if not path.is_file():
        raise FileFormatError(f"{path}: no such file")
    suffix = path.suffix.lower()
    if suffix in (".las", ".laz"):
        return LasSource(path, read_points)
    if suffix == ".npy":
        return NpySource(path, read_points)
    from mapfuse.io import read_cloud

    return ArraySource(from_cloud(read_cloud(path)), read_points, name=str(path))
