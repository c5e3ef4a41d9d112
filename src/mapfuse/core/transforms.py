"""SE(3) / Sim(3) helpers on plain 4x4 arrays.

Convention: ``T_target_source`` maps source points into the target frame, ``p_t = T @ p_s``.
A similarity is stored as ``[[s R, t], [0, 1]]``; :func:`sim3_decompose` splits it again.
Quaternion order is always named: ``"xyzw"`` (TUM, scipy) or ``"wxyz"`` (EuRoC, Eigen print order).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from mapfuse.core.errors import InputError

QUAT_ORDERS = ("xyzw", "wxyz")


def hat(v: np.ndarray) -> np.ndarray:
    """Skew-symmetric matrices of one (3,) or many (N, 3) vectors."""
    v = np.asarray(v, dtype=float)
    out = np.zeros(v.shape[:-1] + (3, 3))
    out[..., 0, 1] = -v[..., 2]
    out[..., 0, 2] = v[..., 1]
    out[..., 1, 0] = v[..., 2]
    out[..., 1, 2] = -v[..., 0]
    out[..., 2, 0] = -v[..., 1]
    out[..., 2, 1] = v[..., 0]
    return out


def so3_exp(w: np.ndarray) -> np.ndarray:
    """Rotation matrix of a rotation vector (axis * angle, radians)."""
    return Rotation.from_rotvec(np.asarray(w, dtype=float)).as_matrix()


def so3_log(R: np.ndarray) -> np.ndarray:
    """Rotation vector of a rotation matrix."""
    return Rotation.from_matrix(np.asarray(R, dtype=float)).as_rotvec()


def axis_rotations(ax: float, ay: float, az: float) -> tuple[np.ndarray, ...]:
    """(Rx, Ry, Rz) and their derivatives (dRx/dax, dRy/day, dRz/daz)."""
    cx, sx, cy, sy, cz, sz = np.cos(ax), np.sin(ax), np.cos(ay), np.sin(ay), np.cos(az), np.sin(az)
    Rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    Rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    dRx = np.array([[0, 0, 0], [0, -sx, -cx], [0, cx, -sx]])
    dRy = np.array([[-sy, 0, cy], [0, 0, 0], [-cy, 0, -sy]])
    dRz = np.array([[-sz, -cz, 0], [cz, -sz, 0], [0, 0, 0]])
    return Rx, Ry, Rz, dRx, dRy, dRz


def euler_zyx_to_matrix(ax: float, ay: float, az: float) -> np.ndarray:
    """R = Rz(az) @ Ry(ay) @ Rx(ax) (the digital-twin study's Eq. 8, docs/references.md)."""
    Rx, Ry, Rz = axis_rotations(ax, ay, az)[:3]
    return Rz @ Ry @ Rx


def matrix_to_euler_zyx(R: np.ndarray) -> np.ndarray:
    """Inverse of :func:`euler_zyx_to_matrix`: returns (ax, ay, az)."""
    az, ay, ax = Rotation.from_matrix(R).as_euler("ZYX")
    return np.array([ax, ay, az])


def _check_order(order: str) -> None:
    if order not in QUAT_ORDERS:
        raise InputError(f"unknown quaternion order {order!r}; use one of {QUAT_ORDERS}")


def quat_to_matrix(q: np.ndarray, order: str) -> np.ndarray:
    """Rotation matrices of (4,) or (N, 4) quaternions in the named ``order``."""
    _check_order(order)
    q = np.asarray(q, dtype=float)
    if order == "wxyz":
        q = q[..., [1, 2, 3, 0]]
    norm = np.linalg.norm(q, axis=-1)
    if np.any(norm < 1e-9) or not np.all(np.isfinite(q)):
        raise InputError("quaternion with zero norm or non-finite values")
    return Rotation.from_quat(q).as_matrix()


def matrix_to_quat(R: np.ndarray, order: str) -> np.ndarray:
    """Quaternions (4,) or (N, 4) in the named ``order`` of rotation matrices."""
    _check_order(order)
    q = Rotation.from_matrix(np.asarray(R, dtype=float)).as_quat()
    return q[..., [3, 0, 1, 2]] if order == "wxyz" else q


def convert_quat(q: np.ndarray, from_order: str, to_order: str) -> np.ndarray:
    """Reorder quaternion components between named orders."""
    _check_order(from_order)
    _check_order(to_order)
    q = np.asarray(q, dtype=float)
    if from_order == to_order:
        return q.copy()
    return q[..., [1, 2, 3, 0]] if from_order == "wxyz" else q[..., [3, 0, 1, 2]]


def make_transform(R: np.ndarray | None = None, t: np.ndarray | None = None, scale: float = 1.0) -> np.ndarray:
    """4x4 similarity ``[[s R, t], [0, 1]]`` (SE(3) when ``scale == 1``)."""
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = scale * np.asarray(R, dtype=float)
    elif scale != 1.0:
        T[:3, :3] = scale * np.eye(3)
    if t is not None:
        T[:3, 3] = np.asarray(t, dtype=float)
    return T


def sim3_decompose(T: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Split a similarity into (scale, R, t)."""
    T = np.asarray(T, dtype=float)
    sR = T[:3, :3]
    scale = float(np.cbrt(np.linalg.det(sR)))
    if not np.isfinite(scale) or scale <= 0:
        raise InputError("transform has a non-positive determinant: not a similarity")
    return scale, sR / scale, T[:3, 3].copy()


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of an SE(3) or Sim(3) transform, exact for both."""
    s, R, t = sim3_decompose(T)
    Ri = R.T / s
    return _from_sr(Ri, -Ri @ t)


def _from_sr(sR: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = sR
    T[:3, 3] = t
    return T


def compose(*Ts: np.ndarray) -> np.ndarray:
    """Left-to-right product ``Ts[0] @ Ts[1] @ ...``."""
    out = np.eye(4)
    for T in Ts:
        out = out @ np.asarray(T, dtype=float)
    return out


def apply(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4x4 transform to (N, 3) points."""
    T = np.asarray(T, dtype=float)
    return np.asarray(points, dtype=float) @ T[:3, :3].T + T[:3, 3]


def translation_matrix(t: np.ndarray) -> np.ndarray:
    return make_transform(None, t)


def is_valid_transform(T: np.ndarray, tol: float = 1e-6) -> bool:
    """True for a finite 4x4 similarity with last row [0 0 0 1] and orthogonal rotation."""
    T = np.asarray(T, dtype=float)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        return False
    if not np.allclose(T[3], [0, 0, 0, 1], atol=tol):
        return False
    try:
        s, R, _ = sim3_decompose(T)
    except InputError:
        return False
    return bool(np.allclose(R @ R.T, np.eye(3), atol=1e-4))


def rotation_error_deg(R_est: np.ndarray, R_true: np.ndarray) -> float:
    """Angle of R_est R_true^-1 in degrees: acos((trace - 1) / 2) (digital-twin study, Table I)."""
    c = (np.trace(np.asarray(R_est) @ np.asarray(R_true).T) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def transform_errors(T_est: np.ndarray, T_true: np.ndarray) -> dict[str, float]:
    """Rotation error (deg), translation error |t - t*| and relative scale error of two similarities."""
    s_e, R_e, t_e = sim3_decompose(T_est)
    s_t, R_t, t_t = sim3_decompose(T_true)
    return {
        "rotation_error_deg": rotation_error_deg(R_e, R_t),
        "translation_error": float(np.linalg.norm(t_e - t_t)),
        "scale_error": float(abs(s_e / s_t - 1.0)),
    }
