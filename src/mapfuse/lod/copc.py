"""COPC output: a LAZ 1.4 file (point format 7) whose variable-size LAZ chunks are the octree nodes.

Layout per the COPC 1.0 spec: the 'copc' info VLR (record 1, 160 bytes: centre, half size, spacing,
root hierarchy page offset/size, GPS time range) is the first VLR, the laszip VLR declares variable
chunks, one chunk per node in the order written, and the EPT-style hierarchy (32-byte entries: voxel
key level/x/y/z as int32, chunk offset u64, chunk byte size i32, point count i32) is one EVLR
(user 'copc', record 1000) at the end.

COPC readers draw or return the points of every node together. The inner nodes' voxel averages are
not input points, so they carry the LAS 'synthetic' flag: selecting synthetic == 0 gives back exactly
the input points (PDAL: ``filters.expression`` "Synthetic == 0"); the full set is what viewers draw.
"""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np

from mapfuse.lod.octree import Cube, Node, Sink, node_ijk
from mapfuse.lod.quantize import offset_for, quantize, scale_for

_ENTRY = struct.Struct("<iiiiQii")  # 32 bytes
_INFO_SIZE = 160
BATCH_POINTS = 1_000_000  # nodes compressed together: enough chunks for every thread, ~36 MB held
POINT_FORMAT = 7  # xyz, intensity, returns, flags (synthetic), class, source id, gps time, rgb


class CopcSink(Sink):
    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.entries: list[tuple[int, int, int, int, int]] = []  # level, x, y, z, point count, in file order

    def begin(self, cube: Cube, lo: np.ndarray, hi: np.ndarray, spacing: float, count: int) -> None:
        import laspy
        import lazrs

        self.cube, self.spacing = cube, spacing
        self.scale = scale_for(cube)
        self.offset = offset_for(cube, self.scale)
        self.point_format = laspy.PointFormat(POINT_FORMAT)
        self.laz_vlr = lazrs.LazVlr.new_for_compression(POINT_FORMAT, 0, True)
        header = laspy.LasHeader(version="1.4", point_format=self.point_format)
        header.global_encoding.wkt = True  # required for point formats 6-10
        header.offsets, header.scales = self.offset, np.full(3, self.scale)
        header.mins, header.maxs = lo, hi
        header.generating_software = "mapfuse"
        header.vlrs.append(laspy.VLR("copc", 1, "copc info", bytes(_INFO_SIZE)))
        header.vlrs.append(laspy.vlrs.known.LasZipVlr(self.laz_vlr.record_data()))
        if self.crs_wkt:  # the input's CRS as the WKT VLR LAS 1.4 asks for (after the copc info VLR)
            header.vlrs.append(laspy.vlrs.known.WktCoordinateSystemVlr(self.crs_wkt))
        header.are_points_compressed = True
        self.header = header
        self.fh = open(self.path, "wb")
        header.write_to(self.fh)
        self.point_start = header.offset_to_point_data
        # one LAZ chunk per node, compressed in parallel batches (the single-threaded compressor was half the
        # build's time); the threads follow lazrs' own pool (RAYON_NUM_THREADS)
        self.compressor = lazrs.ParLasZipCompressor(self.fh, self.laz_vlr)
        self.pending: list[np.ndarray] = []
        self.pending_points = 0
        self.total = 0

    def node(self, node: Node, rec: np.ndarray) -> None:
        import laspy

        pts = laspy.PackedPointRecord.zeros(len(rec), self.point_format)
        for i, axis in enumerate("XYZ"):
            pts[axis] = quantize(rec[axis.lower()], self.offset[i], self.scale)
        pts["intensity"] = rec["intensity"]
        pts["classification"] = np.minimum(rec["classification"], 255)
        pts["point_source_id"] = rec["label"]
        one = np.ones(len(rec), dtype=np.uint8)
        pts["return_number"] = one
        pts["number_of_returns"] = one
        pts["red"], pts["green"], pts["blue"] = rec["red"], rec["green"], rec["blue"]
        if not node.leaf:
            pts["synthetic"] = one
        self.pending.append(np.frombuffer(pts.array, np.uint8).copy())
        self.pending_points += len(rec)
        if self.pending_points >= BATCH_POINTS:
            self._flush()
        ijk = node_ijk(node.level, node.prefix)
        self.entries.append((node.level, int(ijk[0]), int(ijk[1]), int(ijk[2]), len(rec)))
        self.total += len(rec)

    def _flush(self) -> None:
        if self.pending:
            self.compressor.compress_chunks(self.pending)
        self.pending, self.pending_points = [], 0

    def abort(self) -> None:
        fh = getattr(self, "fh", None)
        if fh is not None and not fh.closed:
            fh.close()

    def close(self, nodes: list[Node]) -> None:
        import lazrs

        self._flush()
        self.compressor.done()
        end = self.fh.tell()
        self.fh.flush()
        with open(self.path, "rb") as rf:
            rf.seek(self.point_start)
            table = lazrs.read_chunk_table(rf, self.laz_vlr)
        if len(table) != len(self.entries):
            raise RuntimeError(f"internal: {len(table)} LAZ chunks for {len(self.entries)} nodes")
        offset = self.point_start + 8  # the LAZ point data starts with the chunk table's offset
        page = bytearray()
        for (level, x, y, z, count), (chunk_points, chunk_bytes) in zip(self.entries, table):
            if chunk_points != count:
                raise RuntimeError("internal: chunk point count differs from its node")
            page += _ENTRY.pack(level, x, y, z, offset, chunk_bytes, count)
            offset += chunk_bytes
        self.fh.seek(end)
        evlr_start = end
        self.fh.write(struct.pack("<H16sHQ32s", 0, b"copc", 1000, len(page), b"EPT hierarchy"))
        self.fh.write(page)
        half = self.cube.size / 2.0
        centre = self.cube.origin + half
        info = struct.pack("<5d2Q2d", *centre, half, self.spacing, evlr_start + 60, len(page), 0.0, 0.0)
        info += bytes(_INFO_SIZE - len(info))
        import laspy

        h = self.header
        h.vlrs[0] = laspy.VLR("copc", 1, "copc info", info)
        h.point_count = self.total
        h.number_of_points_by_return[0] = self.total
        h.start_of_first_evlr, h.number_of_evlrs = evlr_start, 1
        self.fh.seek(0)
        h.write_to(self.fh, ensure_same_size=True)
        self.fh.close()
