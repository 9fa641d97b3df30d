"""Agent trajectory scores: ATE after SE(3) Umeyama alignment (no scale), RPE, path length.

Poses are T_world_x (N, 4, 4) with int64 ns timestamps. Estimates are associated to ground truth
by timestamp (exact to ``max_dt_ns``); a frame the estimator lost is simply absent from (or
flagged in) the estimate and counted in ``frames_lost`` by the caller.
"""

from __future__ import annotations

import numpy as np

from sim.geometry import inv_T, rot_angle_deg


def umeyama(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """R, t minimising sum |dst - (R src + t)|^2 over rotations (no scale). src, dst: (N, 3)."""
    if len(src) < 3:
        raise ValueError(f"alignment needs at least 3 positions, got {len(src)}")
    mu_s, mu_d = src.mean(0), dst.mean(0)
    C = (dst - mu_d).T @ (src - mu_s) / len(src)
    U, _, Vt = np.linalg.svd(C)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R = U @ D @ Vt
    return R, mu_d - R @ mu_s


def associate(t_gt: np.ndarray, t_est: np.ndarray, max_dt_ns: int = 1_000_000) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (i_gt, i_est) of the nearest GT time to each estimate within max_dt_ns."""
    j = np.searchsorted(t_gt, t_est).clip(1, len(t_gt) - 1)
    j = np.where(np.abs(t_gt[j - 1] - t_est) <= np.abs(t_gt[j] - t_est), j - 1, j)
    ok = np.abs(t_gt[j] - t_est) <= max_dt_ns
    return j[ok], np.flatnonzero(ok)


def path_length(T: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1).sum())


def ate(T_gt: np.ndarray, T_est: np.ndarray) -> dict:
    """ATE of associated pose pairs (same length): RMSE, mean, median, max of the position error
    after aligning the estimate to GT, plus the alignment T_gtworld_estworld (4x4)."""
    p_gt, p_est = T_gt[:, :3, 3], T_est[:, :3, 3]
    R, t = umeyama(p_est, p_gt)
    err = np.linalg.norm(p_gt - (p_est @ R.T + t), axis=1)
    A = np.eye(4)
    A[:3, :3], A[:3, 3] = R, t
    return {
        "ate_rmse_m": float(np.sqrt(np.mean(err**2))),
        "ate_mean_m": float(err.mean()),
        "ate_median_m": float(np.median(err)),
        "ate_max_m": float(err.max()),
        "errors_m": err,
        "T_gt_est": A,
    }


def pose_alignment(T_gt: np.ndarray, T_est: np.ndarray, lever_m: float = 10.0) -> np.ndarray:
    """T_gtworld_estworld (4x4) from positions *and* orientations: Umeyama on each camera centre
    plus three points ``lever_m`` along its axes. Position-only alignment (``ate``) leaves the
    rotation about a straight path free (the positions are collinear), and a 1 deg error there
    moves a target 60 m away by a metre; the camera axes pin it. Used to map targets into the GT
    world; the ATE keeps the standard position-only alignment."""
    pts_gt, pts_est = [T_gt[:, :3, 3]], [T_est[:, :3, 3]]
    for axis in range(3):
        pts_gt.append(T_gt[:, :3, 3] + lever_m * T_gt[:, :3, axis])
        pts_est.append(T_est[:, :3, 3] + lever_m * T_est[:, :3, axis])
    R, t = umeyama(np.concatenate(pts_est), np.concatenate(pts_gt))
    A = np.eye(4)
    A[:3, :3], A[:3, 3] = R, t
    return A


def rpe(T_gt: np.ndarray, T_est: np.ndarray, delta: int = 1) -> dict:
    """Relative pose error over steps of ``delta`` frames: RMSE of the translation (m) and
    rotation (deg) of (dT_gt^-1 dT_est) per step, and the drift per metre travelled (sum of the
    translation errors over the sum of GT step lengths)."""
    if len(T_gt) <= delta:
        return {"rpe_trans_m_per_frame": None, "rpe_rot_deg_per_frame": None, "rpe_trans_m_per_m": None}
    dg = inv_T(T_gt[:-delta]) @ T_gt[delta:]
    de = inv_T(T_est[:-delta]) @ T_est[delta:]
    E = inv_T(dg) @ de
    et = np.linalg.norm(E[:, :3, 3], axis=1)
    er = rot_angle_deg(E[:, :3, :3])
    travelled = np.linalg.norm(dg[:, :3, 3], axis=1).sum()
    return {
        "rpe_trans_m_per_frame": float(np.sqrt(np.mean(et**2))),
        "rpe_rot_deg_per_frame": float(np.sqrt(np.mean(er**2))),
        "rpe_trans_m_per_m": float(et.sum() / travelled) if travelled > 0 else None,
    }


def agent_scores(
    t_gt: np.ndarray, T_gt: np.ndarray, t_est: np.ndarray, T_est: np.ndarray, lost: np.ndarray | None = None
) -> dict:
    """ATE / RPE of an estimated trajectory against GT; ``lost`` (bool per estimate) marks frames
    the estimator reported lost: they stay in the ATE (the pose it output is what a user gets)."""
    ig, ie = associate(t_gt, t_est)
    if len(ig) < 3:
        raise ValueError(
            f"only {len(ig)} estimated poses have a ground-truth time; the run and the sequence do not belong together"
        )
    a = ate(T_gt[ig], T_est[ie])
    r = rpe(T_gt[ig], T_est[ie])
    A_pose = pose_alignment(T_gt[ig], T_est[ie])
    rot_err = rot_angle_deg(np.swapaxes(T_gt[ig][:, :3, :3], 1, 2) @ A_pose[:3, :3] @ T_est[ie][:, :3, :3])
    frames_lost = int(len(t_gt) - len(ig)) + (int(np.sum(lost[ie])) if lost is not None else 0)
    return {
        "ate_rmse_m": a["ate_rmse_m"],
        "ate_mean_m": a["ate_mean_m"],
        "ate_max_m": a["ate_max_m"],
        **r,
        # the camera's orientation error per frame after the alignment that uses the orientations
        # (the one the targets are scored through): a rotation drift of 0.2 deg moves a target 100
        # m away by 0.35 m
        "rot_error_median_deg": float(np.median(rot_err)),
        "rot_error_max_deg": float(np.max(rot_err)),
        "frames_lost": frames_lost,
        "frames_scored": int(len(ig)),
        "path_length_m": path_length(T_gt),
        "T_gt_est": a["T_gt_est"],
        "T_gt_est_pose": A_pose,
        "errors_m": a["errors_m"],
        "t_ns": t_gt[ig],
    }
