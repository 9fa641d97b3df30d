"""Ground truth computed from geometry (no MuJoCo here): optical flow, IMU, COCO annotations.

Optical flow is computed, not rendered: each pixel's 3D point (from the stored depth, so flow,
depth and poses agree exactly) moves with the rigid motion of the body it belongs to (static
world or a target part) and is projected by the camera at t+1. It is valid where the point lands
inside the image, in front of the camera, and is not hidden at t+1 (depth test).
"""

from __future__ import annotations

import functools

import cv2
import numpy as np
from scipy import ndimage

from sim.geometry import GRAVITY_W, inv_T

OCCLUSION_REL_TOL = 0.02  # a point is hidden when it lies this much (relative) behind t+1's depth
OCCLUSION_ABS_TOL_M = 0.05


@functools.lru_cache(maxsize=4)
def _rays(W: int, H: int, fx: float, fy: float, cx: float, cy: float):
    """Flattened pixel coordinates and normalised rays (x/z, y/z) of a W x H image, float32."""
    u = np.tile(np.arange(W, dtype=np.float32), H)
    v = np.repeat(np.arange(H, dtype=np.float32), W)
    return u, v, (u - np.float32(cx)) / np.float32(fx), (v - np.float32(cy)) / np.float32(fy)


def optical_flow(
    depth_m: np.ndarray,
    body: np.ndarray,
    K: np.ndarray,
    T_world_cam_t: np.ndarray,
    T_world_cam_t1: np.ndarray,
    body_T_t: np.ndarray,
    body_T_t1: np.ndarray,
    depth_t1_m: np.ndarray,
    surface_depth_m: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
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
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    u, v, rx, ry = _rays(W, H, float(fx), float(fy), float(cx), float(cy))
    z = depth_m.reshape(-1).astype(np.float32)
    b = body.reshape(-1)
    known = z > 0
    if surface_depth_m is not None:
        sd = surface_depth_m.reshape(-1)
        extra = (~known) & (b >= 0) & np.isfinite(sd) & (sd > 0)
        z = np.where(extra, sd, z).astype(np.float32)
        has_point = known | extra
    else:
        has_point = known
    flow = np.zeros((H * W, 2), np.float32)
    valid = np.zeros(H * W, bool)
    d1 = depth_t1_m.reshape(-1)
    d1 = np.where(d1 > 0, d1, np.inf).astype(np.float32)
    T_c1_w = inv_T(T_world_cam_t1)

    def moved(idx: np.ndarray, A: np.ndarray, zz: np.ndarray | None) -> None:
        """Flow of pixels idx under the camera-t -> camera-t+1 map A (points at infinity if zz is None)."""
        R, t = A[:3, :3].astype(np.float32), A[:3, 3].astype(np.float32)
        x, y = rx[idx], ry[idx]
        X = R[0, 0] * x + R[0, 1] * y + R[0, 2]
        Y = R[1, 0] * x + R[1, 1] * y + R[1, 2]
        Z = R[2, 0] * x + R[2, 1] * y + R[2, 2]
        if zz is not None:
            X, Y, Z = X * zz + t[0], Y * zz + t[1], Z * zz + t[2]
        ok = Z > 1e-6
        Zs = np.where(ok, Z, 1.0)
        u1 = fx * X / Zs + cx
        v1 = fy * Y / Zs + cy
        flow[idx, 0] = np.where(ok, u1 - u[idx], 0.0)
        flow[idx, 1] = np.where(ok, v1 - v[idx], 0.0)
        if zz is None:
            return
        inside = ok & (u1 > -0.5) & (u1 < W - 0.5) & (v1 > -0.5) & (v1 < H - 0.5)
        iu = np.clip(np.rint(u1), 0, W - 1).astype(np.int64)
        iv = np.clip(np.rint(v1), 0, H - 1).astype(np.int64)
        tol = d1[iv * W + iu] * np.float32(1 + OCCLUSION_REL_TOL) + np.float32(OCCLUSION_ABS_TOL_M)
        valid[idx] = inside & (Z <= tol) & known[idx]

    # points at infinity (sky): camera rotation only
    R_rel = np.eye(4)
    R_rel[:3, :3] = T_c1_w[:3, :3] @ T_world_cam_t[:3, :3]
    sky = np.flatnonzero(~has_point)
    if len(sky):
        moved(sky, R_rel, None)
    # points with depth: the rigid motion of their body (static world unless the body moved)
    bodies = np.where(has_point, np.maximum(b, 0), 0)
    present = np.unique(bodies[has_point])
    moving = [k for k in present if k > 0 and not np.array_equal(body_T_t[k], body_T_t1[k])]
    lut = np.zeros(len(body_T_t), np.int32)
    for g, k in enumerate(moving, 1):
        lut[k] = g
    group = np.where(has_point, lut[bodies], -1)
    for g in range(len(moving) + 1):
        idx = np.flatnonzero(group == g)
        if not len(idx):
            continue
        M = np.eye(4) if g == 0 else body_T_t1[moving[g - 1]] @ inv_T(body_T_t[moving[g - 1]])
        moved(idx, T_c1_w @ M @ T_world_cam_t, z[idx])
    return flow.reshape(H, W, 2), valid.reshape(H, W)


def imu_measurements(
    motion, t_s: np.ndarray, noise, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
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
        np.vstack([np.zeros(3), rng.normal(0.0, noise.gyro_bias_random_walk * np.sqrt(dt), (n - 1, 3))]), axis=0
    )
    ba = rng.normal(0.0, noise.accel_bias_init, 3) + np.cumsum(
        np.vstack([np.zeros(3), rng.normal(0.0, noise.accel_bias_random_walk * np.sqrt(dt), (n - 1, 3))]), axis=0
    )
    gyro = w + bg + rng.normal(0.0, noise.gyro_noise_density / np.sqrt(dt), (n, 3))
    acc = f + ba + rng.normal(0.0, noise.accel_noise_density / np.sqrt(dt), (n, 3))
    return gyro, acc, bg, ba


CONTOUR_UPSAMPLE = 4


def mask_polygons(mask: np.ndarray, x_off: int = 0, y_off: int = 0) -> list[list[float]]:
    """Contour polygons [x0, y0, x1, y1, ...] of a binary mask, in COCO coordinates.

    COCO coordinates put pixel (i, j) on the square [i, i+1] x [j, j+1] (pycocotools rasterises
    that way; OpenCV puts pixel centres at integers). The paper's steps (threshold,
    cv2.findContours, one polygon per contour) run on the mask upsampled 4x, so the polygon runs
    1/8 px inside the mask's outer pixel edges: pycocotools gives back the same pixels, where a
    contour through the centres of boundary pixels drops a row and a column (IoU ~0.92 on a
    30x30 vehicle). COCO polygons have no holes (the polygons of an object are united), so each
    hole (the gap under a helicopter's rotor, say) is spliced into its outer contour through a
    zero-width cut; pycocotools' even-odd fill leaves it open.
    """
    s = CONTOUR_UPSAMPLE
    _, binary = cv2.threshold(mask.astype(np.uint8), 0, 1, cv2.THRESH_BINARY)
    up = np.kron(np.pad(binary, 1), np.ones((s, s), np.uint8))  # a zero border: contours close
    contours, hier = cv2.findContours(up, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_SIMPLE)
    if not contours:
        return []
    hier = hier.reshape(-1, 4)  # next, previous, first child, parent
    polys = []
    for k, c in enumerate(contours):
        if hier[k, 3] != -1 or len(c) < 3:
            continue  # holes are handled with their outer contour
        poly = c.reshape(-1, 2)
        child = hier[k, 2]
        while child != -1:
            poly = _splice(poly, contours[child].reshape(-1, 2))
            child = hier[child, 0]
        xy = (poly.astype(float) + 0.5) / s - 1 + np.array([x_off, y_off])
        polys.append(np.round(xy, 3).reshape(-1).tolist())
    return polys


def _splice(outer: np.ndarray, hole: np.ndarray) -> np.ndarray:
    """One polygon: outer up to its vertex nearest the hole, round the hole, and back."""
    d = ((outer[:, None, :] - hole[None, :, :]) ** 2).sum(-1)
    k, j = np.unravel_index(int(np.argmin(d)), d.shape)
    return np.concatenate([outer[: k + 1], hole[j:], hole[: j + 1], outer[k:]])


def coco_annotations(
    instance: np.ndarray, frame: int, class_of: dict[int, int], start_id: int, min_pixels: int = 100
) -> list[dict]:
    """COCO annotations of one instance image by contours (paper 3.1): per instance of at least
    ``min_pixels`` visible pixels, binarise its mask, cv2.findContours, one polygon per outer
    contour (holes spliced in, see mask_polygons); bbox [x, y, w, h] and area (pixel count) from
    the mask."""
    out = []
    counts = np.bincount(instance.reshape(-1), minlength=1)
    boxes = ndimage.find_objects(instance)  # slice of label k at index k-1
    for iid in np.flatnonzero(counts[1:] >= min_pixels) + 1:
        iid, cnt = int(iid), int(counts[iid])
        ys, xs = boxes[iid - 1]
        y0, x0 = ys.start, xs.start
        mask = (instance[ys, xs] == iid).astype(np.uint8)
        polys = mask_polygons(mask, x0, y0)
        if not polys:
            continue
        out.append(
            {
                "id": start_id + len(out),
                "image_id": int(frame),
                "category_id": int(class_of[iid]),
                "segmentation": polys,
                "area": float(cnt),
                "bbox": [x0, y0, xs.stop - x0, ys.stop - y0],
                "iscrowd": 0,
                "instance_id": int(iid),
            }
        )
    return out
