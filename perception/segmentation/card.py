"""Model card of shipped segmentation weights, from the training run and the test-split scores.

    python -m perception.segmentation.card --run runs/train/seg-cpu-small \\
        --scores runs/bench/priors_bench.json --out assets/models/seg-cpu-small.md

Everything in the card is read from files those commands wrote (config.json, log.jsonl,
val.jsonl of `bfm train-seg`; priors_bench.json of `python -m eval.priors_bench`).
"""

from __future__ import annotations

import argparse
import json
import platform
from pathlib import Path

from perception.segmentation.infer import MASK_RESCORE, OVERLAP_IOU


def _dataset_command(data: Path | None, fallback: str) -> str:
    """The `bfm dataset` command that made ``data`` (from its dataset.json), or ``fallback``."""
    if data is None or not (data / "dataset.json").exists():
        return fallback
    d = json.loads((data / "dataset.json").read_text())
    n = {k: len(v) for k, v in d["splits"].items()}
    total = sum(n.values())
    cmd = f"bfm dataset --scenarios {' '.join(d.get('scenarios', {})) or 'train'} --sequences {total}"
    if total and (n.get("val"), n.get("test")) != (max(1, round(0.1 * total)),) * 2:  # not the defaults
        cmd += f" --val {n.get('val', 0) / total:g} --test {n.get('test', 0) / total:g}"
    return cmd + f" --out {data}"


def _earlier(previous: Path) -> list[str]:
    """The training bullets (command, data, steps, wall time) of the card of the weights a run
    started from (``--init``), so that the lineage stays whole."""
    keep = ("- Command:", "- Data:", "- Steps:", "- Wall time")
    return [x for x in previous.read_text().splitlines() if x.startswith(keep)]


def card(run: Path, scores: Path, weights: Path, data: Path | None = None, previous: Path | None = None) -> str:
    cfg = json.loads((run / "config.json").read_text())
    log = [json.loads(x) for x in (run / "log.jsonl").read_text().splitlines() if x.strip()]
    val = [json.loads(x) for x in (run / "val.jsonl").read_text().splitlines()] if (run / "val.jsonl").exists() else []
    sc = json.loads(scores.read_text())
    seg = sc.get("segmentation", {})
    prev = 0
    secs = 0.0
    for r in log:  # each row covers the steps since the previous one
        secs += (r["step"] - prev) * cfg["batch"] / max(r["images_per_s"], 1e-9)
        prev = r["step"]
    steps = log[-1]["step"] if log else 0
    # a resume with more --steps stretches the cosine schedule: the learning rate jumps back up
    restarts = [
        b["step"] for a, b in zip(log, log[1:], strict=False) if b["step"] > cfg["warmup"] and b["lr"] > a["lr"] * 1.5
    ]
    seeds = ""
    if data is not None and (data / "dataset.json").exists():
        d = json.loads((data / "dataset.json").read_text())
        seeds = "; ".join(
            f"{k}: {len(v)} sequences, seeds {v[0]['seed']}-{v[-1]['seed']}" for k, v in d["splits"].items()
        )
    init = cfg.get("init") or ""
    extra = f" --lr {cfg['lr']:g}" + (f" --init {init}" if init else "")
    L = [
        f"# {weights.name}: Mask R-CNN, preset {cfg['preset']}, trained from scratch on generated data",
        "",
        f"- Command: `{_dataset_command(data, 'bfm dataset --scenarios train --sequences 200 --out ' + cfg['data'])}` "
        f"then `bfm train-seg --data {cfg['data']} --preset {cfg['preset']} --out {run} --steps {cfg['steps']} "
        f"--batch {cfg['batch']}{extra}` (with `--resume` after any interruption; the last `--steps` is what counts)",
        f"- Data: {seeds or cfg['data']} (scenario `train`: random units of Table 1, the four sampling strategies)",
        f"- Steps: {steps} of batch {cfg['batch']} ({steps * cfg['batch']} images seen), AdamW lr {cfg['lr']}, "
        f"warm-up {cfg['warmup']}, cosine decay"
        + (f" (warm restarts at steps {', '.join(map(str, restarts))}: resumed with more --steps)" if restarts else "")
        + f"; last logged loss {log[-1]['loss'] if log else float('nan'):.3f}",
        f"- Wall time of the training steps: {secs / 60:.0f} min on {platform.machine()}, "
        f"{__import__('os').cpu_count()} CPU cores, no GPU (shared with other work)",
        "- Weights: fp16 state dict with the preset (`perception.segmentation.infer.load_weights`)",
        "",
        *(
            [f"Started from `{init}` (`--init`, a fresh optimiser), which was trained so:", "", *_earlier(previous), ""]
            if init and previous is not None and previous.exists()
            else []
        ),
        "## Test split (held-out seeds), `python -m eval.priors_bench`",
        "",
        "| metric | this model | paper | target |",
        "|---|---|---|---|",
        f"| combat-unit type accuracy (matched) | {seg.get('class_accuracy', 0):.3f} | 0.918 | 0.95 |",
        f"| mean mask IoU (matched) | {seg.get('miou', 0):.3f} | 0.808 | 0.85 |",
        f"| COCO segm mAP@[.5:.95] | {seg.get('map', 0):.3f} | 0.606 | 0.70 |",
        f"| COCO segm mAP@.5 | {seg.get('map50', 0):.3f} | | |",
        f"| recall / precision (IoU >= 0.5) | {seg.get('recall', 0):.3f} / {seg.get('precision', 0):.3f} | | |",
        "",
        f"Frames scored: {seg.get('frames_scored')}, GT instances: {seg.get('gt_instances')}; "
        f"inference {sc.get('timing_ms_per_frame', {}).get('segmentation', float('nan')):.0f} ms per 640x480 frame "
        f"({sc.get('machine')}). Scored as `bfm priors` runs the model: detections of class score >= 0.5"
        + (", ranked by their class score times their mask's mean probability" if MASK_RESCORE else "")
        + f", and one whose mask overlaps a more confident one's by more than IoU {OVERLAP_IOU} dropped "
        "(any class).",
        "",
        "Per class: "
        + ", ".join(
            f"{k} IoU {v['iou']:.2f}" if v.get("iou") is not None else f"{k} -"
            for k, v in seg.get("per_class", {}).items()
        ),
        "",
        "Validation during training (40 val frames): "
        + "; ".join(
            f"step {v['step']}: mAP {v['map']:.3f}, mIoU {v['miou']:.3f}, type acc. {v['class_accuracy']:.3f}"
            for v in val
        ),
        "",
        "An early model, far from the targets. Continue from it with `bfm train-seg --data DIR --out NEW "
        f"--init {weights}` (the optimiser checkpoint is not shipped), or train a larger preset on a GPU.",
        "Wall time is summed from the logged images/s of each step (steps redone after a restart count twice).",
        "",
    ]
    return "\n".join(L)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", type=Path, required=True)
    ap.add_argument("--scores", type=Path, required=True)
    ap.add_argument("--weights", type=Path, default=Path("assets/models/seg-cpu-small.pt"))
    ap.add_argument("--data", type=Path, default=Path("runs/data/train-v1"))
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--previous", type=Path, help="card of the weights the run started from (--init)")
    a = ap.parse_args(argv)
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(card(a.run, a.scores, a.weights, a.data, a.previous))
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
