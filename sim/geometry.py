"""Frames, rotations and the pinhole camera: the conventions every stage shares.

Conventions (DESIGN.md, fixed here once; everything else imports them):

- Units: metres, radians, seconds. Timestamps in files are int64 nanoseconds.
- World frame: MuJoCo's, z up. Camera frame: OpenCV (x right, y down, z forward).
  MuJoCo cameras look down -z with y up; ``R_MJCAM_CV`` converts at the simulator boundary.
- ``T_a_b`` is a 4x4 homogeneous matrix mapping coordinates in frame b into frame a.
- Quaternions are (w, x, y, z) in memory; (x, y, z, w) only inside TUM files.
- Pixel centres at integer coordinates. For a W x H image with vertical field of view fovy:
  fx = fy = 0.5 H / tan(fovy / 2), cx = (W - 1) / 2, cy = (H - 1) / 2.
- Depth is planar z in metres (not ray length).

This module has no MuJoCo import: perception code uses it on real data too.
"""

from __future__ import annotations

import numpy as np

GRAVITY_MPS2 = 9.81
#: gravity vector in the world frame (z up)
GRAVITY_W = np.array([0.0, 0.0, -GRAVITY_MPS2])

#: rotation taking OpenCV camera coordinates into MuJoCo camera coordinates (and back: it is
#: its own inverse). MuJoCo cameras: x right, y up, looking down -z.
R_MJCAM_CV = np.diag([1.0, -1.0, -1.0])


# --------------------------------------------------------------------------- rotations
def skew(v: np.ndarray) -> np.ndarray:
    """3x3 cross-product matrix of a 3-vector."""
    x, y, z = v
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def quat_to_rot(q_wxyz: np.ndarray) -> np.ndarray:
    """Rotation matrices from quaternions (w, x, y, z); (..., 4) -> (..., 3, 3). Normalises."""
    q = np.asarray(q_wxyz, dtype=float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    R = np.empty(q.shape[:-1] + (3, 3))
    R[..., 0, 0] = 1 - 2 * (y * y + z * z)
    R[..., 0, 1] = 2 * (x * y - z * w)
    R[..., 0, 2] = 2 * (x * z + y * w)
    R[..., 1, 0] = 2 * (x * y + z * w)
    R[..., 1, 1] = 1 - 2 * (x * x + z * z)
    R[..., 1, 2] = 2 * (y * z - x * w)
    R[..., 2, 0] = 2 * (x * z - y * w)
    R[..., 2, 1] = 2 * (y * z + x * w)
    R[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def rot_to_quat(R: np.ndarray) -> np.ndarray:
    """Quaternions (w, x, y, z), w >= 0, from rotation matrices; (..., 3, 3) -> (..., 4)."""
    R = np.asarray(R, dtype=float)
    flat = R.reshape(-1, 3, 3)
    out = np.empty((len(flat), 4))
    for i, M in enumerate(flat):
        tr = M[0, 0] + M[1, 1] + M[2, 2]
        if tr > 0:
            s = 2.0 * np.sqrt(tr + 1.0)
            q = [0.25 * s, (M[2, 1] - M[1, 2]) / s, (M[0, 2] - M[2, 0]) / s, (M[1, 0] - M[0, 1]) / s]
        elif M[0, 0] > M[1, 1] and M[0, 0] > M[2, 2]:
            s = 2.0 * np.sqrt(1.0 + M[0, 0] - M[1, 1] - M[2, 2])
            q = [(M[2, 1] - M[1, 2]) / s, 0.25 * s, (M[0, 1] + M[1, 0]) / s, (M[0, 2] + M[2, 0]) / s]
        elif M[1, 1] > M[2, 2]:
            s = 2.0 * np.sqrt(1.0 + M[1, 1] - M[0, 0] - M[2, 2])
            q = [(M[0, 2] - M[2, 0]) / s, (M[0, 1] + M[1, 0]) / s, 0.25 * s, (M[1, 2] + M[2, 1]) / s]
        else:
            s = 2.0 * np.sqrt(1.0 + M[2, 2] - M[0, 0] - M[1, 1])
            q = [(M[1, 0] - M[0, 1]) / s, (M[0, 2] + M[2, 0]) / s, (M[1, 2] + M[2, 1]) / s, 0.25 * s]
        q = np.asarray(q)
        q /= np.linalg.norm(q)
        out[i] = q if q[0] >= 0 else -q
    return out.reshape(R.shape[:-2] + (4,))


def so3_exp(phi: np.ndarray) -> np.ndarray:
    """Rotation matrix of a rotation vector (rad), Rodrigues; (3,) -> (3, 3)."""
    phi = np.asarray(phi, dtype=float)
    th = np.linalg.norm(phi)
    if th < 1e-12:
        return np.eye(3) + skew(phi)
    A = skew(phi / th)
    return np.eye(3) + np.sin(th) * A + (1 - np.cos(th)) * (A @ A)


def so3_log(R: np.ndarray) -> np.ndarray:
    """Rotation vector (rad) of a rotation matrix; robust near 0 and pi; (..., 3, 3) -> (..., 3)."""
    R = np.asarray(R, dtype=float)
    v = 0.5 * np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    s = np.linalg.norm(v, axis=-1)
    c = 0.5 * (R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2] - 1.0)
    th = np.arctan2(s, c)
    scale = np.where(s > 1e-12, th / np.maximum(s, 1e-300), 1.0)
    out = v * scale[..., None]
    # near pi the antisymmetric part (sin(th) * axis) is tiny and imprecise: take the axis from
    # the symmetric part, sym(R) = cos(th) I + (1 - cos(th)) a a^T, and its sign from the
    # antisymmetric part
    near_pi = (s < 1e-2) & (c < 0)
    if np.any(near_pi):
        flat_R = R.reshape(-1, 3, 3)
        flat_out = out.reshape(-1, 3)
        flat_v = v.reshape(-1, 3)
        flat_th = np.broadcast_to(th, near_pi.shape).reshape(-1)
        flat_c = np.broadcast_to(c, near_pi.shape).reshape(-1)
        for i in np.flatnonzero(near_pi.reshape(-1)):
            A = (0.5 * (flat_R[i] + flat_R[i].T) - flat_c[i] * np.eye(3)) / (1.0 - flat_c[i])  # a a^T
            k = int(np.argmax(np.diag(A)))
            axis = A[:, k] / np.sqrt(max(A[k, k], 1e-300))
            axis /= np.linalg.norm(axis)
            if axis @ flat_v[i] < 0:
                axis = -axis
            flat_out[i] = flat_th[i] * axis
        out = flat_out.reshape(out.shape)
    return out


def rot_angle_deg(R: np.ndarray) -> np.ndarray:
    """Angle (deg) of rotation matrices, accurate near identity."""
    return np.degrees(np.linalg.norm(so3_log(R), axis=-1))


def rpy_to_rot(roll: np.ndarray, pitch: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """R = Rz(yaw) Ry(pitch) Rx(roll), vectorised: arrays of shape (...) -> (..., 3, 3)."""
    roll, pitch, yaw = np.broadcast_arrays(*(np.asarray(a, dtype=float) for a in (roll, pitch, yaw)))
    cr, sr, cp, sp, cy, sy = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch), np.cos(yaw), np.sin(yaw)
    R = np.empty(roll.shape + (3, 3))
    R[..., 0, 0] = cy * cp
    R[..., 0, 1] = cy * sp * sr - sy * cr
    R[..., 0, 2] = cy * sp * cr + sy * sr
    R[..., 1, 0] = sy * cp
    R[..., 1, 1] = sy * sp * sr + cy * cr
    R[..., 1, 2] = sy * sp * cr - cy * sr
    R[..., 2, 0] = -sp
    R[..., 2, 1] = cp * sr
    R[..., 2, 2] = cp * cr
    return R


# --------------------------------------------------------------------------- SE(3)
def make_T(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """4x4 (or (..., 4, 4)) homogeneous transforms from rotations and translations."""
    R = np.asarray(R, dtype=float)
    t = np.asarray(t, dtype=float)
    T = np.zeros(R.shape[:-2] + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def inv_T(T: np.ndarray) -> np.ndarray:
    """Inverse of rigid transforms (..., 4, 4)."""
    T = np.asarray(T, dtype=float)
    R = T[..., :3, :3]
    Rt = np.swapaxes(R, -1, -2)
    t = T[..., :3, 3]
    return make_T(Rt, -np.einsum("...ij,...j->...i", Rt, t))


def transform_points(T: np.ndarray, X: np.ndarray) -> np.ndarray:
    """Apply a 4x4 transform to points X of shape (N, 3)."""
    return X @ T[:3, :3].T + T[:3, 3]


def pose_from_quat(t: np.ndarray, q_wxyz: np.ndarray) -> np.ndarray:
    return make_T(quat_to_rot(q_wxyz), t)


# --------------------------------------------------------------------------- camera
def intrinsics_from_fovy(width: int, height: int, fovy_rad: float) -> np.ndarray:
    """K of a MuJoCo camera (symmetric frustum) with pixel centres at integers.

    fx = fy = 0.5 H / tan(fovy/2); cx = (W-1)/2; cy = (H-1)/2.
    """
    f = 0.5 * height / np.tan(0.5 * fovy_rad)
    return np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])


def fovy_from_fovx(width: int, height: int, fovx_rad: float) -> float:
    """Vertical field of view of a W x H image with square pixels and horizontal fov fovx."""
    return 2.0 * np.arctan(np.tan(0.5 * fovx_rad) * height / width)


def project(K: np.ndarray, X_cam: np.ndarray) -> np.ndarray:
    """Pixel coordinates (N, 2) of camera-frame points (N, 3) (OpenCV frame, z forward)."""
    z = X_cam[:, 2]
    return np.stack([K[0, 0] * X_cam[:, 0] / z + K[0, 2], K[1, 1] * X_cam[:, 1] / z + K[1, 2]], -1)


def backproject(K: np.ndarray, u: np.ndarray, v: np.ndarray, depth_m: np.ndarray) -> np.ndarray:
    """Camera-frame points (N, 3) of pixels (u, v) with planar depth z (metres)."""
    z = np.asarray(depth_m, dtype=float)
    return np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], -1)


def pixel_grid(width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """(u, v) coordinate images of shape (H, W), float64, pixel centres at integers."""
    u, v = np.meshgrid(np.arange(width, dtype=float), np.arange(height, dtype=float))
    return u, v
