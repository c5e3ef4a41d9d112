"""A cloud made ready for registration once and reused: centred points, k-d tree, lazy normals and
covariances (small_gicp's ``preprocess_points -> (cloud, tree)``).

Odometry, loop checks and global verification register one cloud against many; each of those calls
would otherwise rebuild the tree and re-estimate the surface. Everything here is computed at most once
per cloud and per setting, on points centred on their mean so projected coordinates keep precision.
"""

from __future__ import annotations

import numpy as np

from mapfuse.core.cloud import PointCloud, as_points
from mapfuse.core.errors import InputError
from mapfuse.geometry.compiled import point_mean
from mapfuse.geometry.neighbors import local_covariances, orient_normals
from mapfuse.registration import compiled as ck
from mapfuse.registration.downsample import voxel_downsample
from mapfuse.registration.kdtree import KdTree
from mapfuse.registration.pool import resolve_threads


class PreparedCloud:
    """Points (centred: ``points + offset`` is the original frame), their tree and cached surface.

    ``viewpoint`` is the sensor position in the original frame (orients normals); ``k_neighbors`` /
    ``normal_radius`` define the neighbourhood of normals and covariances (k = 10 by default: the
    default method's, GICP with plane covariances; the normal-based methods derive 20 in ``register``)."""

    def __init__(self, points: PointCloud | np.ndarray, k_neighbors: int = 10, normal_radius: float | None = None,
                 viewpoint=None, num_threads: int = 2, voxel_size: float = 0.0, raw: np.ndarray | None = None,
                 anchor: str = "mean"):
        pts = np.asarray(as_points(points), dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0:
            raise InputError(f"a prepared cloud needs N x 3 points, got shape {pts.shape}")
        if not np.all(np.isfinite(pts)):
            raise InputError("cloud contains NaN/inf points; drop them first")
        self.offset = point_mean(pts)
        self.points = np.ascontiguousarray(pts - self.offset)
        self.k_neighbors = int(k_neighbors)
        self.normal_radius = normal_radius
        self.viewpoint = None if viewpoint is None else np.asarray(viewpoint, float) - self.offset
        self.num_threads = resolve_threads(num_threads)
        self.voxel_size = float(voxel_size)
        self._raw = raw  # the points before downsampling, from which coarser levels are made
        self.anchor = anchor  # of the voxel grids of its levels (geometry.voxel.grid_offset)
        self._tree: KdTree | None = None
        self._spacing: float | None = None
        self._covs: np.ndarray | None = None
        self._eig: np.ndarray | None = None
        self._normals: np.ndarray | None = None
        self._oriented: np.ndarray | None = None
        self._regularised: dict[tuple, np.ndarray] = {}
        self._levels: dict[float, PreparedCloud] = {}

    @classmethod
    def prepare(cls, points: PointCloud | np.ndarray, voxel_size: float = 0.0, anchor: str = "mean",
                **kwargs) -> PreparedCloud:
        """Downsample to ``voxel_size`` (0: keep every point) on a grid anchored at ``anchor`` ("mean" or
        "lattice", ``geometry.voxel.grid_offset``), then prepare."""
        pts = as_points(points)
        if voxel_size <= 0:
            return cls(pts, voxel_size=0.0, anchor=anchor, **kwargs)
        return cls(voxel_downsample(pts, voxel_size, anchor), voxel_size=voxel_size, raw=pts, anchor=anchor, **kwargs)

    def __len__(self) -> int:
        return len(self.points)

    @property
    def original_points(self) -> np.ndarray:
        return self.points + self.offset

    @property
    def tree(self) -> KdTree:
        if self._tree is None:
            self._tree = KdTree(self.points, self.num_threads)
        return self._tree

    @property
    def spacing(self) -> float:
        """Mean nearest-neighbour distance (the cloud's resolution), on up to 5000 sampled points."""
        if self._spacing is None:
            if len(self) < 2:
                raise InputError("resolution needs at least 2 points")
            q = self.points if len(self) <= 5000 else self.points[
                np.random.default_rng(0).choice(len(self), 5000, replace=False)]
            _, d2 = self.tree.knn(q, 2)
            self._spacing = float(np.sqrt(d2[:, 1]).mean())
        return self._spacing

    @property
    def covariances(self) -> np.ndarray:
        if self._covs is None:
            need = 3 if self.normal_radius is not None else max(self.k_neighbors, 3)
            if len(self) < need:
                raise InputError(f"cloud has {len(self)} points; normals/covariances need at least {need} (k_neighbors)")
            if self.normal_radius is None:
                self._covs = ck.covariances(self.num_threads, self.points, self.k_neighbors, self.tree)
            else:
                self._covs = local_covariances(self.points, radius=self.normal_radius)
        return self._covs

    def set_covariances(self, covs: np.ndarray) -> None:
        """Covariances computed elsewhere (an incrementally kept map's), one 3x3 per point, in place of the
        k-NN estimate; everything derived from them is recomputed on demand."""
        covs = np.asarray(covs, dtype=np.float64)
        if covs.shape != (len(self), 3, 3):
            raise InputError(f"covariances must be ({len(self)}, 3, 3), got {covs.shape}")
        self._covs = np.ascontiguousarray(covs)
        self._eig = self._normals = self._oriented = None
        self._regularised = {}
        self._levels = {}

    def _eigen(self) -> None:
        covs = self.covariances
        self._eig, normals, weak = ck.eigen_normals(covs)
        if weak.any():  # a repeated smallest eigenvalue: the cross products vanish
            normals[weak] = np.linalg.eigh(covs[weak])[1][:, :, 0]
        self._normals = normals

    @property
    def eigenvalues(self) -> np.ndarray:
        if self._eig is None:
            self._eigen()
        return self._eig

    @property
    def raw_normals(self) -> np.ndarray:
        """Unit normals with the sign the eigen-solver gave."""
        if self._normals is None:
            self._eigen()
        return self._normals

    @property
    def normals(self) -> np.ndarray:
        """Unit normals toward the sensor when one is known, else away from the centroid."""
        if self._oriented is None:
            self._oriented = np.ascontiguousarray(orient_normals(self.points, self.raw_normals, self.viewpoint))
        return self._oriented

    def gicp_covariances(self, min_eigen_ratio: float) -> np.ndarray:
        """GICP: the PCA covariance scaled so its largest eigenvalue is 1, the smallest floored at the
        minimum ratio (only the normal direction needs lifting unless the patch is a line)."""
        key = ("gicp", float(min_eigen_ratio))
        if key not in self._regularised:
            covs, eps = self.covariances, float(min_eigen_ratio)
            out, line = ck.gicp_regularise(covs, self.eigenvalues, self.raw_normals, eps)
            if line.any():
                lw, lv = np.linalg.eigh(covs[line])
                diag = np.maximum(lw / np.maximum(lw[:, 2:3], 1e-300), eps)
                out[line] = np.einsum("nij,nj,nkj->nik", lv, diag, lv)
            self._regularised[key] = np.ascontiguousarray(out)
        return self._regularised[key]

    def fgicp_covariances(self, epsilon: float) -> np.ndarray:
        """FGICP (digital-twin Eq. 6): Q diag(1, 1, e) Q^T = I - (1 - e) n n^T."""
        key = ("fgicp", float(epsilon))
        if key not in self._regularised:
            n = self.raw_normals
            self._regularised[key] = np.ascontiguousarray(np.eye(3) - (1.0 - epsilon) * n[:, :, None] * n[:, None, :])
        return self._regularised[key]

    def level(self, voxel: float) -> PreparedCloud:
        """This cloud downsampled to ``voxel`` (in its own units), prepared with the same settings and
        cached: a pyramid built once per cloud. 0 (or the cloud's own voxel) returns the cloud itself."""
        if voxel <= 0 or (self._raw is None and voxel <= self.voxel_size) or voxel == self.voxel_size:
            return self
        key = float(voxel)
        if key not in self._levels:
            vp = None if self.viewpoint is None else self.viewpoint + self.offset
            base = self.original_points if self._raw is None else self._raw
            self._levels[key] = PreparedCloud(voxel_downsample(base, voxel, self.anchor), self.k_neighbors,
                                              self.normal_radius, vp, self.num_threads, voxel_size=voxel,
                                              raw=self._raw, anchor=self.anchor)
        return self._levels[key]


def prepare(points: PointCloud | np.ndarray | PreparedCloud, voxel_size: float = 0.0, **kwargs) -> PreparedCloud:
    """``PreparedCloud.prepare``, passing an already prepared cloud through unchanged."""
    if isinstance(points, PreparedCloud):
        return points
    return PreparedCloud.prepare(points, voxel_size, **kwargs)
