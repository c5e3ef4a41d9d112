"""The coordinate reference system of a georef run and the outputs that carry it.

The CRS comes from the reference LAS/LAZ (WKT or GeoTIFF keys) or from ``--crs``; its horizontal unit gives
the units per metre (US survey feet 3.2808333, international feet 3.2808399, metres 1). Outputs: LAS maps
on the reference's integer grid with its CRS records, the trajectory as GeoJSON (WGS 84 longitude,
latitude; RFC 7946) and as CSV with latitude, longitude and height.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mapfuse.core.errors import InputError


@dataclass
class GeoContext:
    crs: object  # pyproj.CRS, projected
    source: str  # where the CRS came from
    las: object | None = None  # mapfuse.io.las.LasGeoInfo of the reference (its grid and CRS records)

    @property
    def units_per_metre(self) -> float:
        return units_per_metre(self.crs)

    def describe(self) -> dict:
        epsg = self.crs.to_epsg()
        axis = self.crs.axis_info[0]
        return {"name": self.crs.name, "epsg": epsg, "unit": axis.unit_name,
                "units_per_metre": self.units_per_metre, "source": self.source, "wkt": self.crs.to_wkt()}


def parse_crs(text: str, flag: str = "--crs"):
    import pyproj

    try:
        return pyproj.CRS.from_user_input(text)
    except pyproj.exceptions.CRSError as exc:
        raise InputError(f"{flag} {text!r}: not a CRS pyproj knows ({str(exc)[:120]})") from None


def units_per_metre(crs) -> float:
    """Reference units per metre from the CRS's first (easting) axis; a geographic CRS is refused."""
    if not crs.is_projected:
        raise InputError(f"CRS {crs.name!r} is not projected (its axes are {crs.axis_info[0].unit_name}); "
                         "georef needs metric or feet coordinates")
    metres_per_unit = crs.axis_info[0].unit_conversion_factor
    if not metres_per_unit > 0:
        raise InputError(f"CRS {crs.name!r} has no usable axis unit")
    return 1.0 / metres_per_unit


def resolve_geo(reference: str | Path, crs_text: str | None) -> GeoContext | None:
    """``--crs`` wins; otherwise a LAS/LAZ reference's own CRS; None when neither names one."""
    ref = Path(reference)
    las = None
    if ref.suffix.lower() in (".las", ".laz"):
        from mapfuse.io.las import read_las_geo

        las = read_las_geo(ref)
    if crs_text:
        crs = parse_crs(crs_text)
        if las is not None and las.crs is not None and not las.crs.equals(crs, ignore_axis_order=True):
            raise InputError(f"--crs {crs_text} differs from the CRS in {ref} ({las.crs.name}); drop one")
        units_per_metre(crs)
        if las is not None:
            las.crs_vlrs = []  # written from the given CRS instead
            las.crs = crs
        return GeoContext(crs, f"--crs {crs_text}", las)
    if las is not None and las.crs is not None:
        units_per_metre(las.crs)
        return GeoContext(las.crs, f"{ref.name} (LAS CRS records)", las)
    return None


def to_wgs84(geo: GeoContext, xyz: np.ndarray) -> np.ndarray:
    """(N, 3) longitude, latitude [deg] and height [m] (the reference's z converted to metres)."""
    import pyproj

    tr = pyproj.Transformer.from_crs(geo.crs, "EPSG:4326", always_xy=True)
    lon, lat = tr.transform(xyz[:, 0], xyz[:, 1])
    out = np.column_stack([lon, lat, xyz[:, 2] / geo.units_per_metre])
    if not np.all(np.isfinite(out)):
        raise InputError(f"the trajectory lies outside the area of {geo.crs.name}: no WGS 84 position")
    return out


def write_geo_outputs(folder: Path, geo: GeoContext, trajectory, moving, fused) -> None:
    from mapfuse.io import write_cloud
    from mapfuse.io.atomic import write_text
    from mapfuse.io.las import LasGeoInfo

    las = geo.las if geo.las is not None else LasGeoInfo(geo.crs, np.full(3, 0.001 * geo.units_per_metre),
                                                         np.floor(trajectory.positions.mean(axis=0)))
    write_cloud(folder / "moving_georeferenced.las", moving, geo=las)
    write_cloud(folder / "fused_map.las", fused, geo=las)
    llh = to_wgs84(geo, trajectory.positions)
    feature = {"type": "Feature",
               "geometry": {"type": "LineString", "coordinates": [[round(float(v), 9) for v in p[:2]] +
                                                                  [round(float(p[2]), 4)] for p in llh]},
               "properties": {"name": "trajectory_georeferenced", "timestamps_s": trajectory.timestamps.tolist(),
                              "source_crs": geo.crs.name, "height": "reference z in metres"}}
    write_text(folder / "trajectory_georeferenced.geojson",
               json.dumps({"type": "FeatureCollection", "features": [feature]}) + "\n")
    rows = ["timestamp_s,latitude_deg,longitude_deg,height_m"]
    rows += [f"{t!r},{p[1]:.9f},{p[0]:.9f},{p[2]:.4f}" for t, p in zip(trajectory.timestamps.tolist(), llh)]
    write_text(folder / "trajectory_georeferenced_wgs84.csv", "\n".join(rows) + "\n")
