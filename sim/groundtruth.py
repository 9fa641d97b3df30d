"""Ground truth computed from geometry (no MuJoCo here): optical flow, IMU, COCO annotations.

Optical flow is computed, not rendered: each pixel's 3D point (from the stored depth, so flow,
depth and poses agree exactly) moves with the rigid motion of the body it belongs to (static
world or a target part) and is projected by the camera at t+1. It is valid where the point lands
inside the image, in front of the camera, and is not hidden at t+1 (depth test).
"""

from __future__ import annotations

import cv2
import numpy as np

from sim.geometry import GRAVITY_W, inv_T

OCCLUSION_REL_TOL = 0.02  # a point is hidden when it lies this much (relative) behind t+1's depth
OCCLUSION_ABS_TOL_M = 0.05


def optical_flow(depth_m: np.ndarray, body: np.ndarray, K: np.ndarray, T_world_cam_t: np.ndarray,
                 T_world_cam_t1: np.ndarray, body_T_t: np.ndarray, body_T_t1: np.ndarray,
                 depth_t1_m: np.ndarray, surface_depth_m: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """Forward flow t -> t+1 of the left camera and its validity.

    depth_m:        (H, W) planar depth at t in metres, 0 where unknown (sky / beyond range).
    body:           (H, W) int body index per pixel at t, -1 where nothing was drawn (sky).
    K:              3x3 intrinsics; T_world_cam_*: 4x4 OpenCV camera poses at t and t+1.
    body_T_t/_t1:   (B, 4, 4) world poses of every body at t and t+1 (body 0 = static world).
    depth_t1_m:     (H, W) depth at t+1 for the occlusion test (0 or inf = nothing there).
    surface_depth_m: optional (H, W) unquantised depth, used for pixels whose stored depth is 0
                    but that show a surface (beyond range): their flow is filled, valid stays 0.
    Returns flow_uv float32 (H, W, 2) in pixels and valid bool (H, W). Sky pixels get the flow of
    points at infinity (camera rotation only) and are never valid.
    """
    H, W = depth_m.shape
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    z = depth_m.astype(np.float64)
    known = z > 0
    if surface_depth_m is not None:
        extra = (~known) & (body >= 0) & np.isfinite(surface_depth_m) & (surface_depth_m > 0)
        z = np.where(extra, surface_depth_m, z)
    else:
        extra = np.zeros_like(known)
    has_point = known | extra
    flow = np.zeros((H, W, 2), np.float64)
    valid = np.zeros((H, W), bool)
    T_c1_w = inv_T(T_world_cam_t1)
    # rays: (x, y, 1) in camera t
    rx, ry = (u - cx) / fx, (v - cy) / fy
    # points at infinity (sky): rotation only
    R_rel = T_c1_w[:3, :3] @ T_world_cam_t[:3, :3]
    d = np.stack([rx, ry, np.ones_like(rx)], -1) @ R_rel.T
    with np.errstate(divide="ignore", invalid="ignore"):
        flow[..., 0] = fx * d[..., 0] / d[..., 2] + cx - u
        flow[..., 1] = fy * d[..., 1] / d[..., 2] + cy - v
    bad = ~np.isfinite(flow).all(-1)
    flow[bad] = 0.0
    # points with depth: the rigid motion of their body
    b = np.where(has_point, np.maximum(body, 0), -1)
    moving_bodies = [k for k in np.unique(b[b > 0]) if not np.allclose(body_T_t[k], body_T_t1[k], atol=0, rtol=0)]
    groups = [(np.eye(4), has_point & ~np.isin(b, moving_bodies))]
    for k in moving_bodies:
        groups.append((body_T_t1[k] @ inv_T(body_T_t[k]), b == k))
    for M, sel in groups:
        if not sel.any():
            continue
        zs = z[sel]
        Pc = np.stack([rx[sel] * zs, ry[sel] * zs, zs], -1)
        A = T_c1_w @ M @ T_world_cam_t  # camera t -> camera t+1 for points on this body
        P1 = Pc @ A[:3, :3].T + A[:3, 3]
        z1 = P1[:, 2]
        ok = z1 > 1e-6
        with np.errstate(divide="ignore", invalid="ignore"):
            u1 = np.where(ok, fx * P1[:, 0] / z1 + cx, np.nan)
            v1 = np.where(ok, fy * P1[:, 1] / z1 + cy, np.nan)
        fu, fv = u1 - u[sel], v1 - v[sel]
        inside = ok & (u1 > -0.5) & (u1 < W - 0.5) & (v1 > -0.5) & (v1 < H - 0.5)
        iu = np.clip(np.rint(np.nan_to_num(u1)), 0, W - 1).astype(np.int64)
        iv = np.clip(np.rint(np.nan_to_num(v1)), 0, H - 1).astype(np.int64)
        d1 = depth_t1_m[iv, iu].astype(np.float64)
        d1 = np.where(d1 > 0, d1, np.inf)
        visible = inside & (z1 <= d1 * (1 + OCCLUSION_REL_TOL) + OCCLUSION_ABS_TOL_M)
        fu = np.where(ok, fu, 0.0)
        fv = np.where(ok, fv, 0.0)
        flow[sel, 0] = fu
        flow[sel, 1] = fv
        valid[sel] = visible & known[sel]
    return flow.astype(np.float32), valid


def imu_measurements(motion, t_s: np.ndarray, noise, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray,
                                                                                       np.ndarray, np.ndarray]:  # fmt: skip
    """Gyro (rad/s) and accelerometer (specific force, m/s^2) in the IMU (= body) frame at t_s.

    Truth: gyro = body angular rate; accel = R_world_body^T (a_world - g_world). Noise (sim
    config ImuConfig): white noise of density sigma -> per-sample std sigma / sqrt(dt); biases
    start at N(0, bias_init^2) and random-walk with std sigma_b * sqrt(dt) per sample.
    Returns (gyro (N, 3), accel (N, 3), gyro_bias (N, 3), accel_bias (N, 3)).
    """
    t_s = np.asarray(t_s, float)
    _, R = motion.pose(t_s)
    w = motion.angular_velocity_body(t_s)
    a = motion.acceleration(t_s)
    f = np.einsum("nji,nj->ni", R, a - GRAVITY_W)
    n = len(t_s)
    dt = float(np.median(np.diff(t_s))) if n > 1 else 1.0
    bg = rng.normal(0.0, noise.gyro_bias_init, 3) + np.cumsum(
        np.vstack([np.zeros(3), rng.normal(0.0, noise.gyro_bias_random_walk * np.sqrt(dt), (n - 1, 3))]), axis=0)
    ba = rng.normal(0.0, noise.accel_bias_init, 3) + np.cumsum(
        np.vstack([np.zeros(3), rng.normal(0.0, noise.accel_bias_random_walk * np.sqrt(dt), (n - 1, 3))]), axis=0)
    gyro = w + bg + rng.normal(0.0, noise.gyro_noise_density / np.sqrt(dt), (n, 3))
    acc = f + ba + rng.normal(0.0, noise.accel_noise_density / np.sqrt(dt), (n, 3))
    return gyro, acc, bg, ba


CONTOUR_UPSAMPLE = 4


def mask_polygons(mask: np.ndarray, x_off: int = 0, y_off: int = 0) -> list[list[float]]:
    """Outer contour polygons [x0, y0, x1, y1, ...] of a binary mask, in COCO coordinates.

    COCO coordinates put pixel (i, j) on the square [i, i+1] x [j, j+1] (pycocotools rasterises
    that way; OpenCV puts pixel centres at integers). The paper's steps (threshold,
    cv2.findContours, one polygon per contour) run on the mask upsampled 4x, so the polygon runs
    1/8 px inside the mask's outer pixel edges: pycocotools gives back the same pixels, where a
    contour through the centres of boundary pixels drops a row and a column (IoU ~0.92 on a
    30x30 vehicle).
    """
    s = CONTOUR_UPSAMPLE
    _, binary = cv2.threshold(mask.astype(np.uint8), 0, 1, cv2.THRESH_BINARY)
    up = np.kron(binary, np.ones((s, s), np.uint8))
    contours, _ = cv2.findContours(up, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    polys = []
    for c in contours:
        if len(c) < 3:
            continue
        xy = (c.reshape(-1, 2).astype(float) + 0.5) / s + [x_off, y_off]
        polys.append(np.round(xy, 3).reshape(-1).tolist())
    return polys


def coco_annotations(instance: np.ndarray, frame: int, class_of: dict[int, int], start_id: int,
                     min_pixels: int = 100) -> list[dict]:  # fmt: skip
    """COCO annotations of one instance image by contours (paper 3.1): per instance of at least
    ``min_pixels`` visible pixels, binarise its mask, cv2.findContours (outer contours), one
    polygon per contour with 3+ points; bbox [x, y, w, h] and area (pixel count) from the mask."""
    out = []
    ids, counts = np.unique(instance[instance > 0], return_counts=True)
    for iid, cnt in zip(ids.tolist(), counts.tolist(), strict=True):
        if cnt < min_pixels:
            continue
        mask = (instance == iid).astype(np.uint8)
        ys, xs = np.nonzero(mask)
        x0, y0 = int(xs.min()), int(ys.min())
        polys = mask_polygons(mask[max(y0 - 1, 0):ys.max() + 2, max(x0 - 1, 0):xs.max() + 2],
                              max(x0 - 1, 0), max(y0 - 1, 0))  # fmt: skip
        if not polys:
            continue
        out.append({
            "id": start_id + len(out), "image_id": int(frame), "category_id": int(class_of[iid]),
            "segmentation": polys, "area": float(cnt),
            "bbox": [x0, y0, int(xs.max()) - x0 + 1, int(ys.max()) - y0 + 1], "iscrowd": 0,
            "instance_id": int(iid),
        })  # fmt: skip
    return out
