"""Plots of the benchmark report (matplotlib, written as PNG files).

- trajectory_<s>.png   agent trajectory vs GT on the ground plane and the per-axis error over time
                       (paper Fig. 15), for every SLAM variant
- target_<s>.png       one target's estimated trajectory vs GT with the error as a heat colour,
                       and its three axes over time (Fig. 16)
- map_<s>.png          the live-style map: agent path and every target track on the ground plane
                       with type labels (Fig. 14d)
- overlay_<s>.png      segmentation overlay of a frame (Fig. 6 / 8) and its flow in the colour
                       wheel (Fig. 9)
- iou_curve_<s>.png    mask IoU of every matched instance (Fig. 7), with learned priors
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sim import format as fmt

PAPER_MIOU = 0.808


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def iou_curve_png(ious: list[float], path: Path, title: str) -> None:
    plt = _plt()

    fig, ax = plt.subplots(figsize=(7, 3.5), dpi=100)
    if ious:
        ax.plot(np.arange(1, len(ious) + 1), ious, ".", ms=3, label="matched test instances")
        ax.axhline(float(np.mean(ious)), color="C1", label=f"mean {np.mean(ious):.3f}")
    ax.axhline(PAPER_MIOU, color="C2", ls="--", label=f"paper mean {PAPER_MIOU}")
    ax.set_ylim(0, 1)
    ax.set_xlabel("test instance (in test order)")
    ax.set_ylabel("mask IoU")
    ax.set_title(title)
    ax.legend(fontsize=8, loc="lower right")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def aligned(run: fmt.Run, T_gt_est: np.ndarray) -> np.ndarray:
    return np.asarray(T_gt_est) @ run.T_world_cam0


def trajectory_plot(seq: fmt.Sequence, runs: dict[str, tuple[fmt.Run, np.ndarray]], path: Path) -> None:
    plt = _plt()
    gt = seq.T_world_cam0[:, :3, 3]
    t = (seq.t_ns - seq.t_ns[0]) * 1e-9
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5), dpi=100)
    ax = axes[0]
    ax.plot(gt[:, 0], gt[:, 1], "k-", lw=2, label="ground truth")
    for name, (run, A) in runs.items():
        p = aligned(run, A)[:, :3, 3]
        ax.plot(p[:, 0], p[:, 1], "-", lw=1.2, label=name)
    ax.set_aspect("equal", "datalim")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title("agent trajectory, ground plane (aligned, SE(3))")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    ax = axes[1]
    for name, (run, A) in runs.items():
        idx = np.searchsorted(seq.t_ns, run.t_ns)
        e = aligned(run, A)[:, :3, 3] - gt[idx]
        for j, (c, ls) in enumerate(zip("xyz", ("-", "--", ":"), strict=True)):
            ax.plot(
                t[idx],
                e[:, j],
                ls,
                lw=1,
                label=f"{name} {c}" if j == 0 or len(runs) == 1 else None,
                color=f"C{list(runs).index(name)}",
            )
    ax.set_xlabel("time (s)")
    ax.set_ylabel("position error (m): x solid, y dashed, z dotted")
    ax.set_title("per-axis error over time")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def target_plot(seq: fmt.Sequence, run: fmt.Run, A: np.ndarray, track: dict, path: Path) -> None:
    plt = _plt()
    est = run.targets()
    rows = np.flatnonzero(est["track_id"] == track["track_id"])
    gt = seq.objects()
    g = track["gt_instance"]
    R, tr = np.asarray(A)[:3, :3], np.asarray(A)[:3, 3]
    P = np.column_stack([est["x"][rows], est["y"][rows], est["z"][rows]]) @ R.T + tr
    frames = est["frame"][rows]
    gsel = {int(f): k for k, f in enumerate(gt["frame"]) if gt["instance_id"][k] == g}
    G = np.array([[gt["x"][gsel[f]], gt["y"][gsel[f]], gt["z"][gsel[f]]] for f in frames])
    err = np.linalg.norm(P - G, axis=1)
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5), dpi=100)
    ax = axes[0]
    allg = np.array([[gt["x"][k], gt["y"][k]] for k in sorted(gsel.values())])
    ax.plot(allg[:, 0], allg[:, 1], "k--", lw=1, label="ground truth")
    sc = ax.scatter(P[:, 0], P[:, 1], c=err, cmap="RdYlGn_r", s=18, label="estimate")
    fig.colorbar(sc, ax=ax, label="error (m)")
    ax.set_aspect("equal", "datalim")
    ax.set_title(f"track {track['track_id']} (GT instance {g}), RMSE {track['rmse_m']:.2f} m")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    ax = axes[1]
    t = (est["t_ns"][rows] - seq.t_ns[0]) * 1e-9
    for j, c in enumerate("xyz"):
        ax.plot(t, P[:, j], "-", color=f"C{j}", label=f"{c} estimate")
        ax.plot(t, G[:, j], "--", color=f"C{j}", label=f"{c} ground truth")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("position (m)")
    ax.legend(fontsize=7, ncol=3)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def map_plot(seq: fmt.Sequence, run: fmt.Run, A: np.ndarray, path: Path) -> None:
    plt = _plt()
    R, tr = np.asarray(A)[:3, :3], np.asarray(A)[:3, 3]
    p = aligned(run, A)[:, :3, 3]
    est = run.targets()
    fig, ax = plt.subplots(figsize=(7, 6), dpi=100)
    ax.plot(p[:, 0], p[:, 1], "r-", lw=2, label="agent")
    for tid in np.unique(est["track_id"]):
        rows = np.flatnonzero(est["track_id"] == tid)
        P = np.column_stack([est["x"][rows], est["y"][rows], est["z"][rows]]) @ R.T + tr
        cls = fmt.CLASSES.get(int(np.bincount(est["class_id"][rows]).argmax()), "?")
        ax.plot(P[:, 0], P[:, 1], ".", ms=4)
        ax.annotate(f"{tid}: {cls}", P[-1, :2], fontsize=7)
    ax.set_aspect("equal", "datalim")
    ax.set_title("map: agent (red) and targets, ground plane")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def overlay_png(
    seq: fmt.Sequence, i: int, labels: np.ndarray, dets: list[dict], flow: np.ndarray | None, path: Path
) -> None:
    import cv2

    from sim.viz import flow_to_rgb, label, overlay_instances

    rgb = seq.rgb(i)
    ov = overlay_instances(rgb, labels)
    for d in dets:
        x0, y0, x1, y1 = (int(round(v)) for v in d["box_xyxy"])
        cv2.rectangle(ov, (x0, y0), (x1, y1), (255, 255, 0), 1)
        cv2.putText(
            ov,
            f"{fmt.CLASSES[d['class_id']]} {d['score']:.2f}",
            (x0, max(y0 - 3, 10)),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.4,
            (255, 255, 0),
            1,
            cv2.LINE_AA,
        )
    tiles = [label(ov, f"frame {i}: segmentation")]
    if flow is not None:
        tiles.append(label(flow_to_rgb(flow), "optical flow (colour wheel)"))
    fmt.write_png(path, np.hstack(tiles), compression=3)
