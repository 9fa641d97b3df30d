"""Dense prior scores: optical flow (EPE, Fl-all) and depth (abs-rel, RMSE, share within 5 %).

Scores are pixel-weighted over all frames: accumulate with :class:`FlowScore` / :class:`DepthScore`
and read the result at the end.
"""

from __future__ import annotations

import numpy as np


class FlowScore:
    """EPE (px) and Fl-all (share of pixels with error > 3 px and > 5 % of the GT magnitude, the
    KITTI outlier rule) on the GT-valid pixels."""

    def __init__(self):
        self.err_sum = 0.0
        self.outliers = 0
        self.n = 0

    def add(self, flow: np.ndarray, gt: np.ndarray, valid: np.ndarray) -> None:
        if flow.shape != gt.shape:
            raise ValueError(f"flow is {flow.shape}, ground truth {gt.shape}")
        # a non-finite estimate scores as zero flow there (an estimator cannot skip pixels)
        f = np.where(np.isfinite(flow), flow, 0.0)[valid].astype(np.float64)
        g = gt[valid].astype(np.float64)
        e = np.linalg.norm(f - g, axis=-1)
        mag = np.linalg.norm(g, axis=-1)
        self.err_sum += float(e.sum())
        self.outliers += int(((e > 3.0) & (e > 0.05 * mag)).sum())
        self.n += int(valid.sum())

    def result(self) -> dict:
        if not self.n:
            return {"epe_px": None, "fl_all": None, "pixels": 0}
        return {"epe_px": self.err_sum / self.n, "fl_all": self.outliers / self.n, "pixels": self.n}


class DepthScore:
    """abs-rel = mean |d - d_gt| / d_gt, RMSE (m), share with |d - d_gt| < 5 % of d_gt, over pixels
    where both depths are known (> 0) and the GT is at most ``max_m``; coverage = share of the GT
    pixels that have an estimate."""

    def __init__(self, max_m: float = 200.0):
        self.max_m = max_m
        self.abs_rel = 0.0
        self.sq = 0.0
        self.within = 0
        self.n = 0
        self.n_gt = 0

    def add(self, depth_m: np.ndarray, gt_m: np.ndarray) -> None:
        if depth_m.shape != gt_m.shape:
            raise ValueError(f"depth is {depth_m.shape}, ground truth {gt_m.shape}")
        g = (gt_m > 0) & (gt_m <= self.max_m)
        m = g & (depth_m > 0) & np.isfinite(depth_m)
        d, t = depth_m[m].astype(np.float64), gt_m[m].astype(np.float64)
        r = np.abs(d - t) / t
        self.abs_rel += float(r.sum())
        self.sq += float(((d - t) ** 2).sum())
        self.within += int((r < 0.05).sum())
        self.n += int(m.sum())
        self.n_gt += int(g.sum())

    def result(self) -> dict:
        if not self.n:
            return {"abs_rel": None, "rmse_m": None, "within_5pct": None, "coverage": 0.0}
        return {
            "abs_rel": self.abs_rel / self.n,
            "rmse_m": float(np.sqrt(self.sq / self.n)),
            "within_5pct": self.within / self.n,
            "coverage": self.n / max(self.n_gt, 1),
        }
