"""Compile the numba kernels ahead of their first use, or load them from their cache.

    python -m perception.warm          # `make setup` runs it after installing

numba compiles a kernel the first time it is called and caches it in the package's __pycache__.
The first SLAM run after an install, or after a kernel changed, would otherwise stall for about
30 s on its first frames. This runs each compiled path once, on small made-up inputs of the
dtypes SLAM hands them:

- the pose's Levenberg-Marquardt, with and without the IMU prior;
- the flow-guided association, the warped Lucas-Kanade and the keypoints' stereo match;
- a body fit: screened headings, a swept envelope, the outline's cost, and a planar depth.

When the kernels are already cached it takes about a second.
"""

from __future__ import annotations

import sys
import time

import cv2
import numpy as np


def warm() -> float:
    """Run every compiled path once; returns the seconds it took."""
    from perception.slam import frontend as fe
    from perception.slam.bodies import BodyTemplate, HeadingSearch, fit_body
    from perception.stereo.refine import refine_point_depth

    t0 = time.perf_counter()
    rng = np.random.default_rng(0)
    K = np.array([[380.0, 0.0, 159.5], [0.0, 380.0, 119.5], [0.0, 0.0, 1.0]])
    # the pose
    P = np.column_stack([rng.uniform(-5, 5, 60), rng.uniform(-2, 2, 60), rng.uniform(5, 30, 60)])
    uv = np.column_stack([K[0, 0] * P[:, 0] / P[:, 2] + K[0, 2], K[1, 1] * P[:, 1] / P[:, 2] + K[1, 2]])
    fe.refine_lm(K, P, uv + 0.1, np.eye(4))
    fe.refine_lm(K, P, uv + 0.1, np.eye(4), prior=(np.eye(4), np.eye(6)))
    # the tracking's and the keypoints' stereo matches, on a texture
    tex = cv2.GaussianBlur(rng.uniform(0, 255, (240, 320)).astype(np.float32), (0, 0), 1.5).astype(np.uint8)
    uv0 = rng.uniform(30, [290, 210], (40, 2))
    fe.klt_refine(tex, tex, uv0, uv0 + 0.3, warp=np.tile(np.eye(2), (40, 1, 1)))
    desc = rng.integers(0, 256, (40, 32), dtype=np.uint8)
    feats = fe.Features(uv0, desc, np.full(40, 20.0), np.zeros(40, np.int64))
    fe.flow_matches(feats, feats, np.zeros((240, 320, 2), np.float32))
    depth = np.full(tex.shape, 20.0, np.float32)
    refine_point_depth(tex, tex, uv0, np.full(40, 20.0), depth, 40.0)
    # a body fit: a box's surface voxels (and a few swept ones) seen from 20 m
    n = np.array([30, 12, 10])
    idx = np.stack(np.meshgrid(*[np.arange(k) for k in n], indexing="ij"), -1).reshape(-1, 3)
    surface = idx[(idx == 0).any(1) | (idx == n - 1).any(1)]
    half = n * 0.05
    tpl = BodyTemplate(1, 0.1, (surface + 0.5) * 0.1 - half, swept=np.array([[1.8, 0.0, 1.1], [2.0, 0.0, 1.1]]))
    T = np.eye(4)  # the camera at the origin looking along +z; the box 20 m ahead
    mask = np.zeros((240, 320), bool)
    mask[100:140, 110:210] = True
    box_depth = np.where(mask, 20.0, 80.0).astype(np.float32)
    centre = np.array([0.0, 0.0, 20.5])
    for planar in (False, True):
        fit_body(tpl, mask, box_depth, K, T, centre, (), search=HeadingSearch(12), planar=planar, shape=True)
        fit_body(tpl, mask, box_depth, K, T, centre, (0.3,), planar=planar)
    return time.perf_counter() - t0


def main() -> int:
    print(f"numba kernels ready in {warm():.1f} s (compiled, or loaded from their cache)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
