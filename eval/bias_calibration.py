"""How honest is the gyro-bias filter's measurement sigma? (SlamConfig.gyro_bias_rot_scale)

Loose mode estimates the gyro's bias from each frame's visual rotation (``DynamicSLAM.
_observe_gyro_bias``), weighing it by the rotation covariance the pose's Gauss-Newton information
gives (``DynamicSLAM.visual_rotation_cov``) times ``gyro_bias_rot_scale`` squared. This runs SLAM
over generated sequences and divides each frame's visual rotation error (against the ground
truth's relative rotation, body frame) by that sigma before the scale. For an honest sigma the
ratio's RMS per axis is 1; its median over the axes and sequences is the scale to use.

    python -m eval.bias_calibration runs/evalset/air-threat-s2 runs/holdout/air-threat-s14 [--priors gt] [--json OUT]

Session 19 (GT priors): RMS 2.4-4.5 per axis on air-threat seeds 2 and 14, convoy, default and
urban seed 10, hence the shipped scale 3.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from perception.slam.system import DynamicSLAM, SlamConfig, open_priors
from sim import format as fmt
from sim.geometry import inv_T, so3_log


class _Recording(DynamicSLAM):
    """DynamicSLAM that keeps, per bias observation, the frame, the visual rotation and its sigma."""

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.observed: list[tuple[int, np.ndarray, np.ndarray]] = []

    def _observe_gyro_bias(self, k, T_vision, P, uv):
        cov = self.visual_rotation_cov(T_vision, P, uv) if len(P) >= self.cfg.min_inliers else None
        if cov is not None:
            self.observed.append((k, T_vision[:3, :3].copy(), cov))
        super()._observe_gyro_bias(k, T_vision, P, uv)


def measure(seq_dir: str | Path, priors: str = "gt", cfg: SlamConfig | None = None) -> dict:
    """Per-axis (body x, y, z) RMS and median |z| of the visual rotation's error over its sigma."""
    cfg = (cfg or SlamConfig()).resolved()
    if cfg.imu != "loose" or not cfg.gyro_bias:
        raise ValueError("the gyro-bias filter runs in loose mode with gyro_bias on (the defaults)")
    seq = fmt.Sequence(seq_dir)
    src = open_priors(seq, priors)
    slam = _Recording(seq.meta, cfg, imu=seq.imu())
    try:
        slam.run(seq, src, progress=False)
    finally:
        if src is not None:
            src.close()
    R_cb = slam.T_cam_body[:3, :3]
    z, err = [], []
    for k, R_vis, cov in slam.observed:
        G = inv_T(seq.T_world_cam0[k]) @ seq.T_world_cam0[k - 1]  # the true camera k-1 -> k motion
        e = R_cb.T @ so3_log(R_vis @ G[:3, :3].T)
        sigma = np.sqrt(np.diag(R_cb.T @ cov @ R_cb))
        err.append(e)
        z.append(e / sigma)
    if not z:
        raise ValueError(f"{seq_dir}: the filter observed no frame (too few static points?)")
    z, err = np.array(z), np.array(err)
    return {
        "sequence": str(seq_dir),
        "frames": len(z),
        "error_rms_mrad": (1e3 * np.sqrt((err**2).mean(0))).tolist(),
        "z_rms": np.sqrt((z**2).mean(0)).tolist(),
        "z_median_abs": np.median(np.abs(z), 0).tolist(),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m eval.bias_calibration", description=__doc__.split("\n\n")[0])
    ap.add_argument("seqs", nargs="+", help="generated sequences (ground truth needed)")
    ap.add_argument("--priors", default="gt")
    ap.add_argument("--json", help="write the figures here")
    a = ap.parse_args(argv)
    try:
        rows = [measure(s, a.priors) for s in a.seqs]
    except (ValueError, OSError, fmt.FormatError) as e:
        print(f"eval.bias_calibration: error: {e}", file=sys.stderr)
        return 2
    for r in rows:
        print(
            f"{Path(r['sequence']).name}: {r['frames']} frames, visual rotation error RMS (body x, y, z) "
            + " ".join(f"{v:.3f}" for v in r["error_rms_mrad"])
            + " mrad; over its sigma: RMS "
            + " ".join(f"{v:.2f}" for v in r["z_rms"])
            + ", median |z| "
            + " ".join(f"{v:.2f}" for v in r["z_median_abs"])
        )
    scale = float(np.median([v for r in rows for v in r["z_rms"]]))
    print(f"median RMS over the axes and sequences: {scale:.2f} (SlamConfig.gyro_bias_rot_scale)")
    if a.json:
        Path(a.json).write_text(fmt.dumps_json({"sequences": rows, "suggested_scale": scale}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
