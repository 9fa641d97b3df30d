"""Dense optical flow on the CPU: OpenCV's DIS (Dense Inverse Search, Kroeger et al. 2016).

DIS minimises the paper's flow energy (a data term on brightness constancy plus a smoothness
term) by patch-wise inverse search over a coarse-to-fine pyramid followed by variational
refinement. Presets trade accuracy for speed; the default was chosen by measurement on generated
sequences (`python -m perception.flow.tune SEQ`, numbers in the README).
"""

from __future__ import annotations

import cv2
import numpy as np

PRESETS = {
    "ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST,
    "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
    "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM,
}
DEFAULT_PRESET = "medium"


class DISFlow:
    """Callable: (rgb_t uint8 (H, W, 3), rgb_t1) -> forward flow float32 (H, W, 2), pixels."""

    def __init__(
        self,
        preset: str = DEFAULT_PRESET,
        variational_iterations: int | None = None,
        patch_size: int | None = None,
        patch_stride: int | None = None,
    ):
        if preset not in PRESETS:
            raise ValueError(f"unknown DIS preset '{preset}'; choose one of {', '.join(PRESETS)}")
        self.preset = preset
        self.dis = cv2.DISOpticalFlow_create(PRESETS[preset])
        if variational_iterations is not None:
            self.dis.setVariationalRefinementIterations(variational_iterations)
        if patch_size is not None:
            self.dis.setPatchSize(patch_size)
        if patch_stride is not None:
            self.dis.setPatchStride(patch_stride)

    def __call__(
        self, rgb0: np.ndarray, rgb1: np.ndarray, K: np.ndarray | None = None, R_c1_c0: np.ndarray | None = None
    ) -> np.ndarray:
        """Flow t -> t+1. With the camera's rotation between the frames (R_c1_c0 maps directions of
        camera t into camera t+1, e.g. from the gyro) the image t+1 is first de-rotated, DIS
        estimates only the small residual, and the rotation is put back: fast turns then no longer
        need displacements of tens of pixels from DIS."""
        g0 = cv2.cvtColor(rgb0, cv2.COLOR_RGB2GRAY)
        g1 = cv2.cvtColor(rgb1, cv2.COLOR_RGB2GRAY)
        if K is None or R_c1_c0 is None:
            return self.dis.calc(g0, g1, None).astype(np.float32)
        H = K @ R_c1_c0 @ np.linalg.inv(K)  # pixel of a point at infinity: t -> t+1
        h, w = g0.shape
        g1r = cv2.warpPerspective(
            g1, H, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REPLICATE
        )
        res = self.dis.calc(g0, g1r, None).astype(np.float64)
        u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        x, y = u + res[..., 0], v + res[..., 1]
        d = H[2, 0] * x + H[2, 1] * y + H[2, 2]
        fu = (H[0, 0] * x + H[0, 1] * y + H[0, 2]) / d - u
        fv = (H[1, 0] * x + H[1, 1] * y + H[1, 2]) / d - v
        return np.stack([fu, fv], -1).astype(np.float32)
