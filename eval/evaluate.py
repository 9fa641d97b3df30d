"""`bfm eval`: score priors and / or a SLAM run against a sequence's ground truth.

``evaluate(seq, run=None, priors=None)`` returns the report dict; the CLI prints it as a table
and writes it as JSON. Keys (later issues may add keys, never rename)::

    {"agent": {"ate_rmse_m", "rpe_trans_m_per_m", "frames_lost", "path_length_m", ...},
     "segmentation": {"class_accuracy", "miou", "iou_min", "iou_max", "map", "map50", "per_class", ...},
     "flow": {"epe_px", "fl_all"}, "depth": {"abs_rel", ...},
     "targets": {"rmse_m", "velocity_rmse_mps", "moving_accuracy", "mota", "idf1", ...},
     "timing": {"slam_fps", "priors_ms_per_frame"}}

Sections that were not asked for (no run, no priors) are absent.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from eval.metrics.dense import DepthScore, FlowScore
from eval.metrics.segmentation import FramePrediction, coco_map, segmentation_scores
from eval.metrics.targets import target_scores
from eval.metrics.trajectory import agent_scores
from sim import format as fmt


class EvalError(ValueError):
    pass


def load_predictions(priors: fmt.Priors, n: int) -> dict[int, FramePrediction]:
    out = {}
    for i in range(n):
        p = priors.root / "instance" / fmt.frame_name(i, "png")
        if not p.exists():
            continue
        dets = priors.detections(i)
        out[i] = FramePrediction(
            priors.instance(i),
            {int(d["id"]): int(d["class_id"]) for d in dets},
            {int(d["id"]): float(d["score"]) for d in dets},
        )
    return out


def score_priors(seq: fmt.Sequence, priors: fmt.Priors) -> dict:
    out: dict = {}
    if priors.has("instance"):
        preds = load_predictions(priors, seq.n)
        if not preds:
            raise EvalError(f"{priors.root / 'instance'}: no frames of this sequence")
        frames = sorted(preds)
        seg = segmentation_scores(((i, seq.instance(i)) for i in frames), preds, seq.meta.class_of)
        seg.update(coco_map(seq.coco(), preds, frames))
        seg["frames_scored"] = len(frames)
        out["segmentation"] = seg
    if priors.has("flow"):
        fs = FlowScore()
        for i in range(seq.n - 1):
            p = priors.root / "flow" / fmt.frame_name(i, "flo")
            if p.exists():
                fs.add(priors.flow(i), seq.flow(i), seq.flow_valid(i))
        out["flow"] = fs.result()
    if priors.has("depth"):
        ds = DepthScore(max_m=float(seq.meta.raw.get("max_range_m", 200.0)))
        for i in range(seq.n):
            p = priors.root / "depth" / fmt.frame_name(i, "png")
            if p.exists():
                ds.add(priors.depth_m(i, seq.meta.depth_scale_m), seq.depth_m(i))
        out["depth"] = ds.result()
    return out


def score_run(seq: fmt.Sequence, run: fmt.Run) -> dict:
    foreign = ~np.isin(run.t_ns, seq.t_ns)
    if foreign.any():
        raise EvalError(
            f"{run.root / 'trajectory.tum'}: {int(foreign.sum())} of {len(run.t_ns)} pose times (first "
            f"{run.t_ns[foreign][:3].tolist()} ns) are not frames of {seq.root} ({seq.n} frames): "
            "the run and the sequence do not belong together"
        )
    lost_frames = set(int(f) for f in run.meta.get("lost", []))
    frame_of = {int(t): i for i, t in enumerate(seq.t_ns)}
    lost = np.array([frame_of[int(t)] in lost_frames for t in run.t_ns])
    agent = agent_scores(seq.t_ns, seq.T_world_cam0, run.t_ns, run.T_world_cam0, lost)
    T_gt_est = agent.pop("T_gt_est")
    T_targets = agent.pop("T_gt_est_pose")  # targets: the alignment that also uses the orientations
    errors = agent.pop("errors_m")
    agent.pop("t_ns")
    agent["ate_errors_m"] = errors.tolist()
    est = run.targets()
    if len(est["frame"]) and (est["frame"].max() >= seq.n or est["frame"].min() < 0):
        raise EvalError(f"{run.root / 'targets.csv'}: frames outside 0..{seq.n - 1}")
    targets = target_scores(seq.objects(), est, T_targets, cam_positions=seq.T_world_cam0[:, :3, 3])
    return {"agent": agent, "targets": targets, "T_gt_est": T_gt_est.tolist(), "T_gt_est_targets": T_targets.tolist()}


def evaluate(seq_dir: str | Path, run_dir: str | Path | None = None, priors: str | None = None) -> dict:
    seq = fmt.Sequence(seq_dir)
    out: dict = {"sequence": str(seq_dir)}
    timing: dict = {}
    if priors is not None:
        p = fmt.Priors(seq_dir, priors)
        out.update(score_priors(seq, p))
        out["priors"] = priors
        timing["priors_ms_per_frame"] = p.meta.get("timing_ms_per_frame")
    if run_dir is not None:
        run = fmt.Run(run_dir)
        out.update(score_run(seq, run))
        out["run"] = str(run_dir)
        timing["slam_fps"] = run.meta.get("timing", {}).get("slam_fps")
    out["timing"] = timing
    return out


def _f(x, spec=".3f") -> str:
    return "-" if x is None else format(x, spec)


def format_report(r: dict) -> str:
    """A readable table of the report."""
    head = f"sequence {r['sequence']}" + (f", run {r['run']}" if "run" in r else "")
    rows: list[tuple[str, str]] = []
    if "priors" in r:
        head += f", priors {r['priors']}"
    if "agent" in r:
        a = r["agent"]
        rows += [
            ("agent ATE RMSE", f"{_f(a['ate_rmse_m'])} m (max {_f(a['ate_max_m'])} m)"),
            (
                "agent RPE",
                f"{_f(a['rpe_trans_m_per_m'], '.4f')} m/m; per frame "
                f"{_f(a['rpe_trans_m_per_frame'], '.4f')} m, {_f(a['rpe_rot_deg_per_frame'])} deg",
            ),
            ("frames lost", f"{a['frames_lost']} (scored {a['frames_scored']})"),
            ("path length", f"{_f(a['path_length_m'], '.1f')} m"),
        ]
    if "targets" in r:
        t = r["targets"]
        rows += [
            ("target position RMSE", f"{_f(t['rmse_m'])} m"),
            ("  along / across the ray", f"{_f(t.get('along_rmse_m'))} / {_f(t.get('across_rmse_m'))} m"),
            ("target velocity RMSE", f"{_f(t['velocity_rmse_mps'])} m/s"),
            ("moving/static accuracy", _f(t["moving_accuracy"])),
            (
                "MOTA / IDF1",
                f"{_f(t['mota'])} / {_f(t['idf1'])} ({t['id_switches']} id switches, {len(t['tracks'])} tracks)",
            ),
        ]
    if "segmentation" in r:
        s = r["segmentation"]
        per = ", ".join(f"{k} {_f(v['iou'], '.2f')}" for k, v in s["per_class"].items())
        rows += [
            ("class accuracy", f"{_f(s['class_accuracy'])} over {s['matched']} matches"),
            ("mask IoU", f"mean {_f(s['miou'])}, min {_f(s['iou_min'])}, max {_f(s['iou_max'])}"),
            ("recall / precision", f"{_f(s['recall'])} / {_f(s['precision'])}"),
            ("COCO segm mAP", f"{_f(s['map'])} (@.5 {_f(s['map50'])})"),
            ("COCO bbox mAP", f"{_f(s['bbox_map'])} (@.5 {_f(s['bbox_map50'])})"),
            ("IoU per class", per),
        ]
    if "flow" in r:
        rows += [("flow EPE / Fl-all", f"{_f(r['flow']['epe_px'])} px / {_f(r['flow']['fl_all'])}")]
    if "depth" in r:
        d = r["depth"]
        rows += [
            ("depth abs-rel / RMSE", f"{_f(d['abs_rel'], '.4f')} / {_f(d['rmse_m'])} m"),
            ("depth within 5 % / coverage", f"{_f(d['within_5pct'])} / {_f(d['coverage'])}"),
        ]
    tm = r.get("timing", {})
    if tm.get("slam_fps") is not None:
        rows.append(("SLAM speed", f"{_f(tm['slam_fps'], '.1f')} frames/s"))
    if tm.get("priors_ms_per_frame"):
        rows.append(("priors ms/frame", ", ".join(f"{k} {v:.0f}" for k, v in tm["priors_ms_per_frame"].items())))
    width = max((len(k) for k, _ in rows), default=0)
    return "\n".join([head] + [f"  {k:<{width}}  {v}" for k, v in rows])


def score_segmenter(predict, sequences: list[Path], max_frames: int = 60, keep_ious: bool = False) -> dict:
    """Segmentation scores and COCO mAP of ``predict`` (rgb -> (labels, detections)) on frames
    spread evenly over the given sequences (at most ``max_frames`` in all). COCO image ids are
    made unique across sequences (sequence k, frame i -> k * 1_000_000 + i)."""
    seqs = [fmt.Sequence(s) for s in sequences]
    total = sum(s.n for s in seqs)
    step = max(1, total // max(max_frames, 1))
    preds: dict[int, FramePrediction] = {}
    gts: list[tuple[int, np.ndarray]] = []
    class_of: dict[int, int] = {}
    coco = {"images": [], "annotations": [], "categories": []}
    k_offset = 1_000_000
    for k, seq in enumerate(seqs):
        c = seq.coco()
        coco["categories"] = c["categories"]
        frames = list(range(0, seq.n, step))
        keep = set(frames)
        coco["images"] += [dict(im, id=k * k_offset + im["id"]) for im in c["images"] if im["id"] in keep]
        coco["annotations"] += [
            dict(a, id=k * k_offset + a["id"], image_id=k * k_offset + a["image_id"])
            for a in c["annotations"]
            if a["image_id"] in keep
        ]
        for i in frames:
            labels, dets = predict(seq.rgb(i))
            key = k * k_offset + i
            preds[key] = FramePrediction(
                labels, {d["id"]: d["class_id"] for d in dets}, {d["id"]: d["score"] for d in dets}
            )
            # instance ids are per sequence: make them unique too
            inst = seq.instance(i).astype(np.int64)
            gts.append((key, np.where(inst > 0, inst + k * 1000, 0)))
        class_of.update({iid + k * 1000: c for iid, c in seq.meta.class_of.items()})
    seg = segmentation_scores(gts, preds, class_of)
    seg.update(coco_map(coco, preds, sorted(preds)))
    seg["frames_scored"] = len(preds)
    if not keep_ious:
        seg.pop("ious")
    return seg
