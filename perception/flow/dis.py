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

    def __init__(self, preset: str = DEFAULT_PRESET, variational_iterations: int | None = None,
                 patch_size: int | None = None, patch_stride: int | None = None):  # fmt: skip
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

    def __call__(self, rgb0: np.ndarray, rgb1: np.ndarray) -> np.ndarray:
        g0 = cv2.cvtColor(rgb0, cv2.COLOR_RGB2GRAY)
        g1 = cv2.cvtColor(rgb1, cv2.COLOR_RGB2GRAY)
        return self.dis.calc(g0, g1, None).astype(np.float32)
