"""Target scores: association of estimated tracks to GT instances, position and velocity RMSE,
moving/static accuracy, and multi-object tracking scores (MOTA, IDF1 via motmetrics).

Estimated positions and velocities are first mapped into the GT world with the alignment of the
agent trajectory (``T_gt_est``: the estimator's world frame is its own). `bfm eval` passes the
alignment from the agent's positions and orientations (eval.metrics.trajectory.pose_alignment):
with positions only, the rotation about a straight path is free and a degree of it moves a
target 60 m away by a metre, which is the evaluation's error, not the estimator's. Per frame, estimates are
matched to the GT targets visible in cam0 (``pixels`` >= ``min_pixels``) by the Hungarian
algorithm on 3D distance, gated at ``gate_m``. Each track is then associated with the GT instance
it was matched to most often; position / velocity errors of a track's rows are measured against
that instance, so identity switches cost accuracy as well as IDF1.

Given the cameras' positions (``cam_positions``, GT world, one per frame) each row's error is
also split along the ray from the camera to the GT target (+: the estimate is too far) and
across it, and ``error_budget`` sums the squared errors by where they arise: rows of targets the
GT has moving or parked, in a track's first ``START_ROWS`` rows (its start) or later. Stereo
ranges a target far worse than it places it across the view, and a track's start has the
fewest measurements, so this tells the depth's share of the error from the rest.
"""

from __future__ import annotations

from collections import Counter, defaultdict

import numpy as np
from scipy.optimize import linear_sum_assignment

#: a track's first rows, kept apart in the error budget (its filter has the fewest measurements there)
START_ROWS = 10


def target_scores(
    gt: dict[str, np.ndarray],
    est: dict[str, np.ndarray],
    T_gt_est: np.ndarray | None = None,
    gate_m: float = 5.0,
    min_pixels: int = 1,
    cam_positions: np.ndarray | None = None,
) -> dict:
    """gt: columns of objects.csv; est: columns of targets.csv (sim.format.TARGET_COLUMNS);
    cam_positions: (frames, 3) the camera's GT positions, for the along / across-ray split."""
    import motmetrics as mm

    A = np.eye(4) if T_gt_est is None else T_gt_est
    R, t = A[:3, :3], A[:3, 3]
    p_est = np.stack([est["x"], est["y"], est["z"]], 1) @ R.T + t if len(est["frame"]) else np.zeros((0, 3))
    v_est = np.stack([est["vx"], est["vy"], est["vz"]], 1) @ R.T if len(est["frame"]) else np.zeros((0, 3))
    p_gt = np.stack([gt["x"], gt["y"], gt["z"]], 1)
    v_gt = np.stack([gt["vx"], gt["vy"], gt["vz"]], 1)
    gt_row = {(int(f), int(i)): k for k, (f, i) in enumerate(zip(gt["frame"], gt["instance_id"], strict=True))}
    frames = sorted(set(gt["frame"].tolist()))
    acc = mm.MOTAccumulator(auto_id=False)
    votes: dict[int, Counter] = defaultdict(Counter)
    moving_ok, moving_n = 0, 0
    est_by_frame = defaultdict(list)
    for k, f in enumerate(est["frame"]):
        est_by_frame[int(f)].append(k)
    for f in frames:
        g_rows = [k for k in np.flatnonzero(gt["frame"] == f) if gt["pixels"][k] >= min_pixels]
        e_rows = est_by_frame.get(f, [])
        D = np.full((len(g_rows), len(e_rows)), np.nan)
        if g_rows and e_rows:
            d = np.linalg.norm(p_gt[g_rows][:, None] - p_est[e_rows][None], axis=2)
            D = np.where(d <= gate_m, d, np.nan)
            ra, rb = linear_sum_assignment(np.where(np.isnan(D), 1e9, D))
            for a, b in zip(ra, rb, strict=True):
                if np.isnan(D[a, b]):
                    continue
                ge, ee = g_rows[a], e_rows[b]
                votes[int(est["track_id"][ee])][int(gt["instance_id"][ge])] += 1
                moving_n += 1
                moving_ok += int(est["moving"][ee]) == int(gt["moving"][ge])
        acc.update([int(gt["instance_id"][k]) for k in g_rows], [int(est["track_id"][k]) for k in e_rows], D, frameid=f)
    track_gt = {tr: c.most_common(1)[0][0] for tr, c in votes.items()}
    per_track = []
    pos_err, vel_err = [], []
    budget = {f"{m}_{p}": [0, 0.0, 0.0] for m in ("moving", "parked") for p in ("start", "later")}
    along_all, across_all = [], []
    for tr in sorted(set(est["track_id"].tolist())):
        rows = np.flatnonzero(est["track_id"] == tr)
        g = track_gt.get(int(tr))
        entry = {"track_id": int(tr), "gt_instance": g, "rows": int(len(rows)), "rmse_m": None}
        if g is not None:
            pairs = [(k, gt_row[(int(est["frame"][k]), g)]) for k in rows if (int(est["frame"][k]), g) in gt_row]
            if pairs:
                ke, kg = np.array(pairs).T
                e = np.linalg.norm(p_est[ke] - p_gt[kg], axis=1)
                pos_err.append(e)
                vel_err.append(np.linalg.norm(v_est[ke] - v_gt[kg], axis=1))
                entry["rmse_m"] = float(np.sqrt(np.mean(e**2)))
                entry["length_m"] = float(np.linalg.norm(np.diff(p_gt[kg], axis=0), axis=1).sum())
                if cam_positions is not None:
                    along, across = _along_across(p_est[ke] - p_gt[kg], p_gt[kg] - cam_positions[est["frame"][ke]])
                    along_all.append(along)
                    across_all.append(across)
                    entry["along_mean_m"] = float(np.mean(along))
                    entry["along_rmse_m"] = float(np.sqrt(np.mean(along**2)))
                    entry["across_rmse_m"] = float(np.sqrt(np.mean(across**2)))
                    start = np.isin(ke, rows[:START_ROWS])
                    for j in range(len(ke)):
                        kind = "moving" if gt["moving"][kg[j]] else "parked"
                        b = budget[f"{kind}_{'start' if start[j] else 'later'}"]
                        b[0] += 1
                        b[1] += float(along[j] ** 2)
                        b[2] += float(across[j] ** 2)
        per_track.append(entry)
    mh = mm.metrics.create()
    summ = mh.compute(
        acc,
        metrics=["mota", "motp", "idf1", "num_switches", "num_false_positives", "num_misses", "num_objects"],
        name="run",
    )
    row = summ.loc["run"]

    def _num(x):
        x = float(x)
        return x if np.isfinite(x) else None

    pe = np.concatenate(pos_err) if pos_err else np.zeros(0)
    ve = np.concatenate(vel_err) if vel_err else np.zeros(0)
    return {
        "rmse_m": float(np.sqrt(np.mean(pe**2))) if len(pe) else None,
        "velocity_rmse_mps": float(np.sqrt(np.mean(ve**2))) if len(ve) else None,
        "moving_accuracy": moving_ok / moving_n if moving_n else None,
        "mota": _num(row["mota"]),
        "idf1": _num(row["idf1"]),
        "id_switches": int(row["num_switches"]),
        "false_positives": int(row["num_false_positives"]),
        "misses": int(row["num_misses"]),
        "gt_observations": int(row["num_objects"]),
        "along_rmse_m": _rms(along_all),
        "across_rmse_m": _rms(across_all),
        "error_budget": {k: {"rows": n, "sq_along_m2": a, "sq_across_m2": c} for k, (n, a, c) in budget.items()}
        if cam_positions is not None
        else None,
        "tracks": per_track,
    }


def _along_across(err: np.ndarray, ray: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each error (N, 3) along its ray (N, 3; +: beyond the target) and its size across it."""
    u = ray / np.maximum(np.linalg.norm(ray, axis=1, keepdims=True), 1e-9)
    along = np.sum(err * u, axis=1)
    across = np.linalg.norm(err - along[:, None] * u, axis=1)
    return along, across


def _rms(parts: list[np.ndarray]) -> float | None:
    v = np.concatenate(parts) if parts else np.zeros(0)
    return float(np.sqrt(np.mean(v**2))) if len(v) else None
