"""Priors benchmark: accuracy on held-out generated data and ms/frame of each prior.

    python -m eval.priors_bench --data DATASET --weights W.pt [--typer T.pt|none] [--refiner R.pt|none]
        [--single-pass] [--seqs SEQ ...] [--out DIR]

Segmentation on the dataset's test split (disjoint seeds): class accuracy over matched instances,
mean / min / max mask IoU, per-class table, COCO segm mAP (and by object size) through
pycocotools, and the IoU curve (paper Fig. 7) as a PNG. Flow EPE / Fl-all and depth abs-rel on
the full-modality sequences given with --seqs. Speed: median ms per 640x480 frame of each prior on
this machine. Writes DIR/priors_bench.json and DIR/iou_curve.png.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np

from eval.evaluate import score_segmenter
from eval.metrics.dense import DepthScore, FlowScore
from eval.report import iou_curve_png
from sim import format as fmt

PAPER = {"class_accuracy": 0.918, "miou": 0.808, "map": 0.606}
TARGET = {"class_accuracy": 0.95, "miou": 0.85, "map": 0.70}


def run(
    data: Path | None,
    weights: Path | None,
    seqs: list[Path],
    out: Path,
    max_frames: int = 400,
    typer="default",
    refiner="default",
    mirror: bool = True,
) -> dict:
    """typer, refiner: the type classifier's and the mask refiner's weights, "default" (the shipped
    ones, where present) or None (the detector's own classes and masks). mirror: False for the
    detector's single pass at class score 0.5 (the Segmenter before its mirror pass)."""
    res: dict = {"machine": f"{platform.machine()}, {__import__('os').cpu_count()} cores", "timing_ms_per_frame": {}}
    if data is not None and weights is not None:
        from perception.segmentation.infer import SINGLE_PASS, Segmenter
        from sim.dataset import sequences_of

        kw = {} if mirror else SINGLE_PASS
        seg = Segmenter(weights, typer=typer, refiner=refiner, **kw)
        times = []

        def timed(rgb):
            t = time.perf_counter()
            r = seg(rgb)
            times.append(1000 * (time.perf_counter() - t))
            return r

        s = score_segmenter(timed, sequences_of(data, "test"), max_frames=max_frames, keep_ious=True)
        ious = s.pop("ious")
        res["segmentation"] = s
        res["timing_ms_per_frame"]["segmentation"] = float(np.median(times))
        res["weights"] = str(weights)
        res["typer"] = seg.info.get("typer")
        res["refiner"] = seg.info.get("refiner")
        res["detector"] = {k: seg.info[k] for k in ("mirror", "proposals", "score_floor", "score_thresh")}
        out.mkdir(parents=True, exist_ok=True)
        iou_curve_png(ious, out / "iou_curve.png", f"instance segmentation IoU, {len(ious)} matched test instances")
    if seqs:
        from perception.flow.dis import DISFlow
        from perception.priors import gyro_rotations
        from perception.stereo.sgm import SGMStereo

        flow, fs, ds, tf, ts = DISFlow(), FlowScore(), DepthScore(200.0), [], []
        for sp in seqs:
            sq = fmt.Sequence(sp)
            st = SGMStereo(sq.meta.K[0, 0], sq.meta.baseline_m)
            rots = gyro_rotations(sq)  # the flow prior is DIS on the gyro-de-rotated pair
            for i in range(sq.n - 1):
                a, b, r = sq.rgb(i), sq.rgb(i + 1), sq.rgb(i, 1)
                t = time.perf_counter()
                f = flow(a, b, sq.meta.K, rots[i])
                tf.append(1000 * (time.perf_counter() - t))
                t = time.perf_counter()
                d = st(a, r)
                ts.append(1000 * (time.perf_counter() - t))
                fs.add(f, sq.flow(i), sq.flow_valid(i))
                ds.add(d, sq.depth_m(i))
        res["flow"], res["depth"] = fs.result(), ds.result()
        res["timing_ms_per_frame"].update(flow=float(np.median(tf)), stereo=float(np.median(ts)))
    out.mkdir(parents=True, exist_ok=True)
    (out / "priors_bench.json").write_text(json.dumps(res, indent=1) + "\n")
    return res


def print_report(r: dict) -> None:
    s = r.get("segmentation")
    if s:
        print(f"segmentation on the test split ({s['frames_scored']} frames, {s['gt_instances']} GT instances)")
        print(f"  {'':24s} {'this':>7s} {'paper':>7s} {'target':>7s}")
        for k, label in (("class_accuracy", "type accuracy"), ("miou", "mean mask IoU"), ("map", "COCO segm mAP")):
            print(f"  {label:24s} {s[k]:7.3f} {PAPER[k]:7.3f} {TARGET[k]:7.3f}")
        print(
            f"  IoU min / max {s['iou_min']:.3f} / {s['iou_max']:.3f}; mAP@.5 {s['map50']:.3f};"
            f" recall {s['recall']:.3f},"
            f" precision {s['precision']:.3f}; mAP small / medium / large "
            + " / ".join("-" if s.get(k) is None else f"{s[k]:.3f}" for k in ("map_small", "map_medium", "map_large"))
        )
        d = r.get("detector")
        if d:
            print(
                f"  detector: {'mirror pass, ' if d['mirror'] else ''}{d['proposals']} proposals,"
                f" class score >= {d['score_thresh']:g} kept"
            )
        print(f"  {'class':20s} {'GT':>5s} {'recall':>7s} {'IoU':>6s} {'type acc':>8s}")
        for c, v in s["per_class"].items():
            f = lambda x, w=6: f"{x:{w}.3f}" if x is not None else " " * (w - 1) + "-"  # noqa: E731
            print(f"  {c:20s} {v['gt_instances']:5d} {f(v['recall'], 7)} {f(v['iou'])} {f(v['class_accuracy'], 8)}")
    if "flow" in r:
        print(f"flow (DIS): EPE {r['flow']['epe_px']:.3f} px, Fl-all {r['flow']['fl_all']:.3f}")
        print(
            f"stereo (SGBM): abs-rel {r['depth']['abs_rel']:.4f}, within 5 % {r['depth']['within_5pct']:.3f}, "
            f"coverage {r['depth']['coverage']:.3f}"
        )
    print(
        "ms/frame (640x480, "
        + r["machine"]
        + "): "
        + ", ".join(f"{k} {v:.1f}" for k, v in r["timing_ms_per_frame"].items())
    )


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, help="dataset of `bfm dataset` (its test split is scored)")
    ap.add_argument("--weights", type=Path, help="segmentation weights")
    ap.add_argument("--seqs", nargs="*", type=Path, default=[], help="full-modality sequences for flow and stereo")
    ap.add_argument(
        "--typer", default="default", help="type classifier weights (default: the shipped one; 'none': off)"
    )
    ap.add_argument("--refiner", default="default", help="mask refiner weights (default: the shipped one; 'none': off)")
    ap.add_argument(
        "--single-pass",
        action="store_true",
        help="no mirror pass: the detector once, detections of class score >= 0.5",
    )
    ap.add_argument("--max-frames", type=int, default=400)
    ap.add_argument("--out", type=Path, default=Path("runs/bench"))
    a = ap.parse_args(argv)
    typer = None if a.typer == "none" else a.typer
    refiner = None if a.refiner == "none" else a.refiner
    print_report(run(a.data, a.weights, a.seqs, a.out, a.max_frames, typer, refiner, not a.single_pass))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
