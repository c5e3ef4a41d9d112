"""E57 (ASTM E2807) survey scans via pye57 (libE57Format): every scan moved by its pose into the file's
frame and stacked; intensity and colour kept when every scan has them. libE57Format checks each page's
CRC, so a corrupt file raises (mapped to FileFormatError by read_cloud)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mapfuse.core.cloud import PointCloud
from mapfuse.core.errors import FileFormatError


def read_e57(path: Path) -> PointCloud:
    import pye57

    e57 = pye57.E57(str(path), mode="r")
    try:
        n_scans = e57.scan_count
        if n_scans == 0:
            raise FileFormatError(f"{path}: the E57 file holds no scans")
        clouds = []
        for i in range(n_scans):
            fields = set(e57.get_header(i).point_fields)
            data = e57.read_scan(i, intensity="intensity" in fields,
                                 colors={"colorRed", "colorGreen", "colorBlue"} <= fields,
                                 transform=True, ignore_missing_fields=True)
            pts = np.column_stack([data["cartesianX"], data["cartesianY"], data["cartesianZ"]]).astype(np.float64)
            kwargs = {}
            if "intensity" in data:
                kwargs["intensity"] = np.asarray(data["intensity"], dtype=np.float64)
            if "colorRed" in data:
                rgb = np.column_stack([data["colorRed"], data["colorGreen"], data["colorBlue"]]).astype(np.float64)
                kwargs["colors"] = rgb / 255.0 if rgb.max(initial=0) > 1.0 else rgb
            clouds.append(PointCloud(pts, **kwargs))
    finally:
        e57.close()
    return PointCloud.concatenate(clouds)


def write_e57(path: Path, cloud: PointCloud) -> None:
    import pye57

    data = {"cartesianX": cloud.points[:, 0], "cartesianY": cloud.points[:, 1], "cartesianZ": cloud.points[:, 2]}
    if cloud.intensity is not None:
        data["intensity"] = cloud.intensity.astype(np.float64)
    if cloud.colors is not None:
        c = np.clip(np.round(cloud.colors * 255.0), 0, 255).astype(np.uint8)
        data.update(colorRed=c[:, 0], colorGreen=c[:, 1], colorBlue=c[:, 2])
    e57 = pye57.E57(str(path), mode="w")
    try:
        e57.write_scan_raw(data, name="mapfuse")
    finally:
        e57.close()
