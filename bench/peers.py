"""Peer implementations, imported lazily; a missing peer is reported as missing, never faked."""

from __future__ import annotations

import importlib

import numpy as np


def available(module: str) -> bool:
    try:
        importlib.import_module(module)
        return True
    except Exception:
        return False


# ---------------------------------------------------------------- small_gicp
def small_gicp_align(kind: str, voxel: float, max_dist: float, threads: int):
    import small_gicp

    def run(src: np.ndarray, tgt: np.ndarray, init: np.ndarray) -> np.ndarray:
        r = small_gicp.align(tgt, src, init, registration_type=kind, downsampling_resolution=voxel,
                             voxel_resolution=max_dist, max_correspondence_distance=max_dist, num_threads=threads,
                             max_iterations=50)
        return np.asarray(r.T_target_source)

    return run


# ---------------------------------------------------------------- Open3D
def _o3d_cloud(points: np.ndarray):
    import open3d as o3d

    pc = o3d.geometry.PointCloud()
    pc.points = o3d.utility.Vector3dVector(points)
    return pc


def open3d_icp(kind: str, voxel: float, max_dist: float):
    import open3d as o3d

    reg = o3d.pipelines.registration

    def run(src: np.ndarray, tgt: np.ndarray, init: np.ndarray) -> np.ndarray:
        s = _o3d_cloud(src).voxel_down_sample(voxel)
        t = _o3d_cloud(tgt).voxel_down_sample(voxel)
        param = o3d.geometry.KDTreeSearchParamKNN(20)
        crit = reg.ICPConvergenceCriteria(max_iteration=50)
        if kind == "p2p":
            est = reg.TransformationEstimationPointToPoint()
        elif kind == "p2plane":
            t.estimate_normals(param)
            est = reg.TransformationEstimationPointToPlane()
        elif kind == "symmetric":
            s.estimate_normals(param)
            t.estimate_normals(param)
            est = reg.TransformationEstimationSymmetric() if hasattr(reg, "TransformationEstimationSymmetric") \
                else None
            if est is None:
                raise RuntimeError("this Open3D has no symmetric ICP")
        elif kind == "gicp":
            return np.asarray(reg.registration_generalized_icp(
                s, t, max_dist, init, reg.TransformationEstimationForGeneralizedICP(), crit).transformation)
        else:
            raise ValueError(kind)
        return np.asarray(reg.registration_icp(s, t, max_dist, init, est, crit).transformation)

    return run


def open3d_global(kind: str, voxel: float):
    import open3d as o3d

    reg = o3d.pipelines.registration

    def prep(points):
        pc = _o3d_cloud(points).voxel_down_sample(voxel)
        pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * voxel, max_nn=30))
        f = reg.compute_fpfh_feature(pc, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * voxel, max_nn=100))
        return pc, f

    def run(src: np.ndarray, tgt: np.ndarray) -> np.ndarray:
        s, fs = prep(src)
        t, ft = prep(tgt)
        d = 1.5 * voxel
        if kind == "ransac":
            r = reg.registration_ransac_based_on_feature_matching(
                s, t, fs, ft, True, d, reg.TransformationEstimationPointToPoint(False), 3,
                [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(d)],
                reg.RANSACConvergenceCriteria(100000, 0.999))
        else:
            r = reg.registration_fgr_based_on_feature_matching(
                s, t, fs, ft, reg.FastGlobalRegistrationOption(maximum_correspondence_distance=d))
        return np.asarray(r.transformation)

    return run


# ---------------------------------------------------------------- KISS-Matcher
def kiss_matcher_global(voxel: float):
    import kiss_matcher

    # KISS-Matcher refuses voxels below a few centimetres (it is tuned for metric LiDAR scans): small
    # objects are magnified before the call and the translation scaled back, which changes nothing else
    gain = max(1.0, 0.05 / voxel)

    def run(src: np.ndarray, tgt: np.ndarray) -> np.ndarray:
        params = kiss_matcher.KISSMatcherConfig(voxel * gain)
        matcher = kiss_matcher.KISSMatcher(params)
        sol = matcher.estimate((src * gain).astype(np.float64), (tgt * gain).astype(np.float64))
        T = np.eye(4)
        T[:3, :3] = np.asarray(sol.rotation)
        T[:3, 3] = np.asarray(sol.translation) / gain
        return T

    return run
