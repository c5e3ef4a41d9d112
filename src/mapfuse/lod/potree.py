"""Potree 2.0 output (PotreeConverter 2's layout) and a reader for it.

metadata.json describes the cube, scale/offset and the attributes; octree.bin holds each node's points
(DEFAULT encoding: one interleaved record per point, int32 positions relative to ``offset``);
hierarchy.bin holds one 22-byte record per node (type u8: 0 inner / 1 leaf, child mask u8, point count
u32, byte offset u64, byte size u64) in breadth-first order, children in index order (x<<2 | y<<1 | z),
all in one chunk so no proxy records are needed. mapfuse adds gapfill.bin (same encoding, the inner
nodes' coarse cells at their centres) described in mapfuse-lod.json; Potree loaders ignore both.
"""

from __future__ import annotations

import json
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mapfuse.core.errors import FileFormatError
from mapfuse.lod.octree import Cube, Node, Sink
from mapfuse.lod.quantize import offset_for, scale_for

POTREE_RECORD = np.dtype([
    ("X", "<i4"), ("Y", "<i4"), ("Z", "<i4"), ("intensity", "<u2"), ("classification", "u1"),
    ("red", "<u2"), ("green", "<u2"), ("blue", "<u2"), ("label", "<u2"),
])
_HIER = struct.Struct("<BBIqq")  # 22 bytes
_ATTRIBUTES = [  # (Potree name, record field(s), type, element size, elements)
    ("position", ("X", "Y", "Z"), "int32", 4, 3),
    ("intensity", ("intensity",), "uint16", 2, 1),
    ("classification", ("classification",), "uint8", 1, 1),
    ("rgb", ("red", "green", "blue"), "uint16", 2, 3),
    ("point source id", ("label",), "uint16", 2, 1),
]


def encode(rec: np.ndarray, offset: np.ndarray, scale: float) -> bytes:
    from mapfuse.lod.kernels import encode_potree

    out = np.empty(len(rec) * POTREE_RECORD.itemsize, dtype=np.uint8)
    encode_potree(rec["x"], rec["y"], rec["z"], rec["intensity"], rec["classification"], rec["red"], rec["green"],
                  rec["blue"], rec["label"], offset[0], offset[1], offset[2], scale, out)
    return out.tobytes()


class PotreeSink(Sink):
    def __init__(self, folder: str | Path, name: str = "map") -> None:
        self.folder, self.name = Path(folder), name
        self.folder.mkdir(parents=True, exist_ok=True)
        self.where: dict[tuple[int, int], tuple[int, int]] = {}
        self.gap_where: dict[str, tuple[int, int]] = {}
        self.attr_lo: dict[str, np.ndarray] = {}
        self.attr_hi: dict[str, np.ndarray] = {}

    def begin(self, cube: Cube, lo: np.ndarray, hi: np.ndarray, spacing: float, count: int) -> None:
        self.cube, self.lo, self.hi, self.spacing, self.count = cube, lo, hi, spacing, count
        self.scale = scale_for(cube)
        self.offset = offset_for(cube, self.scale)
        self.octree = open(self.folder / "octree.bin", "wb")
        self.gapfile = open(self.folder / "gapfill.bin", "wb")

    def node(self, node: Node, rec: np.ndarray) -> None:
        data = encode(rec, self.offset, self.scale)
        self.where[(node.level, node.prefix)] = (self.octree.tell(), len(data))
        self.octree.write(data)
        # inner nodes hold averages, inside the leaves' value ranges
        for name, cols, *_ in _ATTRIBUTES[1:] if node.leaf else ():
            v = np.array([[rec[c].min(), rec[c].max()] for c in cols], dtype=np.float64)
            self.attr_lo[name] = np.minimum(self.attr_lo.get(name, v[:, 0]), v[:, 0])
            self.attr_hi[name] = np.maximum(self.attr_hi.get(name, v[:, 1]), v[:, 1])
        if node.gapfill is not None and len(node.gapfill):
            g = encode(node.gapfill, self.offset, self.scale)
            self.gap_where[node.name] = (self.gapfile.tell(), len(node.gapfill), node.gap_cell)
            self.gapfile.write(g)

    def abort(self) -> None:
        for fh in (getattr(self, "octree", None), getattr(self, "gapfile", None)):
            if fh is not None:
                fh.close()

    def close(self, nodes: list[Node]) -> None:
        self.abort()
        by_key = {(n.level, n.prefix): n for n in nodes}
        order, i = [by_key[(0, 0)]], 0
        while i < len(order):
            n = order[i]
            i += 1
            for c in range(8):
                if n.child_mask >> c & 1:
                    order.append(by_key[(n.level + 1, (n.prefix << 3) | c)])
        with open(self.folder / "hierarchy.bin", "wb") as fh:
            for n in order:
                off, size = self.where[(n.level, n.prefix)]
                fh.write(_HIER.pack(1 if n.leaf else 0, n.child_mask, n.count, off, size))
        cube_hi = self.cube.origin + self.cube.size
        attributes = []
        for name, cols, typ, esize, count in _ATTRIBUTES:
            if name == "position":
                lo, hi = self.lo.tolist(), self.hi.tolist()
            else:
                lo, hi = self.attr_lo[name].tolist(), self.attr_hi[name].tolist()
            attributes.append({"name": name, "description": "", "size": esize * count, "numElements": count,
                               "elementSize": esize, "type": typ, "min": lo, "max": hi})
        meta = {
            "version": "2.0", "name": self.name, "description": "written by mapfuse", "points": int(sum(n.count for n in nodes)),
            "projection": self.crs_wkt, "hierarchy": {"firstChunkSize": len(order) * _HIER.size, "stepSize": 4,
                                            "depth": int(max(n.level for n in nodes))},
            "offset": self.offset.tolist(), "scale": [self.scale] * 3, "spacing": self.spacing,
            "boundingBox": {"min": self.cube.origin.tolist(), "max": cube_hi.tolist()},
            "encoding": "DEFAULT", "attributes": attributes,
        }
        (self.folder / "metadata.json").write_text(json.dumps(meta, indent=1) + "\n")
        extra = {
            "format": "mapfuse-lod 1", "input_points": self.count,
            "gapfill": {"file": "gapfill.bin", "encoding": "same records as octree.bin",
                        "nodes": "name -> [byte offset, point count, cell edge]",
                        "index": {k: list(v) for k, v in self.gap_where.items()}},
        }
        (self.folder / "mapfuse-lod.json").write_text(json.dumps(extra, indent=1) + "\n")


# ---------------------------------------------------------------- reading back
@dataclass
class PotreeNode:
    name: str
    level: int
    leaf: bool
    child_mask: int
    count: int
    byte_offset: int
    byte_size: int
    box_min: np.ndarray
    box_max: np.ndarray


class PotreeReader:
    """Parses metadata.json and hierarchy.bin the way Potree's OctreeLoader does."""

    def __init__(self, folder: str | Path) -> None:
        self.folder = Path(folder)
        try:
            self.meta = json.loads((self.folder / "metadata.json").read_text())
            raw = (self.folder / "hierarchy.bin").read_bytes()
        except (OSError, ValueError) as exc:
            raise FileFormatError(f"{self.folder}: not a Potree 2.0 folder ({exc})") from None
        if self.meta.get("version") != "2.0" or self.meta.get("encoding") != "DEFAULT":
            raise FileFormatError(f"{self.folder}: only Potree 2.0 DEFAULT encoding is read")
        self.offset = np.array(self.meta["offset"])
        self.scale = np.array(self.meta["scale"])
        root_min = np.array(self.meta["boundingBox"]["min"])
        root_max = np.array(self.meta["boundingBox"]["max"])
        if len(raw) % _HIER.size:
            raise FileFormatError(f"{self.folder}/hierarchy.bin: size {len(raw)} is not a multiple of 22")
        pending = [("r", 0, root_min, root_max)]
        self.nodes: list[PotreeNode] = []
        for i in range(len(raw) // _HIER.size):
            typ, mask, count, off, size = _HIER.unpack_from(raw, i * _HIER.size)
            name, level, lo, hi = pending[i]
            self.nodes.append(PotreeNode(name, level, typ == 1, mask, count, off, size, lo, hi))
            half = (hi - lo) / 2
            for c in range(8):
                if mask >> c & 1:
                    step = np.array([c >> 2 & 1, c >> 1 & 1, c & 1])
                    clo = lo + step * half
                    pending.append((name + str(c), level + 1, clo, clo + half))
        self.by_name = {n.name: n for n in self.nodes}

    def decode(self, data: bytes) -> dict[str, np.ndarray]:
        arr = np.frombuffer(data, dtype=POTREE_RECORD)
        xyz = np.column_stack([arr["X"], arr["Y"], arr["Z"]]) * self.scale + self.offset
        return {"xyz": xyz, "rgb": np.column_stack([arr["red"], arr["green"], arr["blue"]]),
                "intensity": arr["intensity"].copy(), "classification": arr["classification"].copy(),
                "label": arr["label"].copy()}

    def points(self, node: PotreeNode) -> dict[str, np.ndarray]:
        with open(self.folder / "octree.bin", "rb") as fh:
            fh.seek(node.byte_offset)
            return self.decode(fh.read(node.byte_size))

    def gapfill(self, node: PotreeNode) -> dict[str, np.ndarray] | None:
        extra = json.loads((self.folder / "mapfuse-lod.json").read_text())
        where = extra["gapfill"]["index"].get(node.name)
        if where is None:
            return None
        with open(self.folder / "gapfill.bin", "rb") as fh:
            fh.seek(where[0])
            return self.decode(fh.read(where[1] * POTREE_RECORD.itemsize))
