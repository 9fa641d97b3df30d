"""Second-stage mask refiner: each detection's mask redrawn from a full-resolution crop.

The CPU preset of Mask R-CNN sees the frame at 320x240 and draws each mask on a 28x28 grid over
its box; pasted back onto the 640x480 frame that is a blob whose edge is off by a pixel or two,
which for the small, distant vehicles that make most of the test split is a large share of
their area (mean mask IoU 0.78 over matched instances, COCO segm mAP 0.23 for small objects).
This stage cuts each detection's box, grown by ``MARGIN`` a side, from the 640x480 frame and
resizes it to ``SIZE`` x ``SIZE`` pixels (each axis on its own), with the detector's mask
probability as a fourth channel. A small U-Net (``build_net``) draws the mask again there, and the
result is pasted back into the frame through the inverse of the same affine map. Boxes, scores
and classes are the detector's. On the test split (`python -m eval.priors_bench`, session 13, with
the type classifier): mean mask IoU over matched instances 0.780 -> 0.892, COCO segm mAP 0.377 ->
0.656 (small objects 0.235 -> 0.538); assets/models/refiner.md has the rest.

It is trained on the detector's own masks: ``python -m perception.segmentation.refine --data DIR
--dump`` runs the detector over every ``--frame-step``-th frame of the train and val splits and
keeps each detection that overlaps a ground-truth instance (mask IoU >= ``MATCH_IOU``): its crop,
its mask probability and that instance's exact mask. Training then reads those dumps.

A weights file may hold several stages (``run_stages``): each later network reads the same crop
with the earlier stage's probability in place of the detector's, and draws the mask again.
``--stack-on WEIGHTS`` trains such a stage on the frozen stages of WEIGHTS (started from their
last) and writes all of them into one file.

    python -m perception.segmentation.refine --data runs/data/train-v3 --out runs/train/refine-v1 --dump
    python -m perception.segmentation.refine --data runs/data/train-v3 --out runs/train/refine-v1 --epochs 12
    python -m perception.segmentation.refine --data runs/data/train-v3 --out runs/train/refine-s2 --stack-on R.pt
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from perception.segmentation.typer import augment_crops, channels_last, inference_copy, load_stage
from sim import format as fmt

SIZE = 48  # network input and output, px a side
PAD = 3  # dumps are cut at SIZE + 2 PAD so that training can shift the box by up to PAD px
MARGIN = 0.15  # the box grows by this share of its side, a side, plus GROW_PX
GROW_PX = 2.0
MATCH_IOU = 0.25  # a detection is a training sample when its mask overlaps a GT instance this much
SCORE_MIN = 0.3  # detections dumped for training: below the 0.5 kept in use, for variety
FORMAT = "bfm-refiner-1"
DEFAULT_REFINER = Path(__file__).resolve().parents[2] / "assets" / "models" / "refiner.pt"


def crop_affine(box, size: int = SIZE, pad: int = 0) -> np.ndarray:
    """2x3 affine map from frame pixels to crop pixels (pixel centres at integers in both): the
    box (x0, y0, x1, y1, continuous px) grown by MARGIN and GROW_PX a side fills the central
    ``size`` x ``size`` of a crop of ``size + 2 pad``, each axis scaled on its own."""
    x0, y0, x1, y1 = (float(v) for v in box)
    w, h = max(x1 - x0, 1.0), max(y1 - y0, 1.0)
    gx, gy = w * MARGIN + GROW_PX, h * MARGIN + GROW_PX
    X0, Y0 = x0 - gx, y0 - gy
    sx, sy = size / (w + 2 * gx), size / (h + 2 * gy)
    # continuous crop coordinate c + 0.5 = pad + s (x + 0.5 - X0)
    return np.array(
        [[sx, 0.0, pad + sx * (0.5 - X0) - 0.5], [0.0, sy, pad + sy * (0.5 - Y0) - 0.5]],
        np.float64,
    )


def cut(image: np.ndarray, A: np.ndarray, size: int, linear: bool = True) -> np.ndarray:
    """The crop of ``image`` (H, W[, C]) under the frame-to-crop map A (zeros outside the frame)."""
    shrink = min(A[0, 0], A[1, 1]) < 1
    flags = cv2.INTER_AREA if (shrink and linear) else (cv2.INTER_LINEAR if linear else cv2.INTER_NEAREST)
    return cv2.warpAffine(image, A.astype(np.float32), (size, size), flags=flags, borderValue=0)


def paste(crop_prob: np.ndarray, A: np.ndarray, shape: tuple[int, int]) -> tuple[slice, slice, np.ndarray]:
    """(rows, cols, probabilities) of the crop's probability map drawn back onto the frame region
    it covers, through the inverse of A (bilinear)."""
    size = crop_prob.shape[0]
    inv = cv2.invertAffineTransform(A.astype(np.float64))
    corners = inv @ np.array([[-0.5, -0.5, 1], [size - 0.5, size - 0.5, 1]]).T
    u0, v0 = np.maximum(np.floor(corners[:, 0]).astype(int), 0)
    u1 = min(int(np.ceil(corners[0, 1])) + 1, shape[1])
    v1 = min(int(np.ceil(corners[1, 1])) + 1, shape[0])
    if u1 <= u0 or v1 <= v0:
        return slice(0, 0), slice(0, 0), np.zeros((0, 0), np.float32)
    At = A.copy()
    At[:, 2] += A[:, :2] @ np.array([u0, v0], np.float64)
    region = cv2.warpAffine(
        crop_prob.astype(np.float32),
        At.astype(np.float32),
        (u1 - u0, v1 - v0),
        flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
        borderValue=0,
    )
    return slice(v0, v1), slice(u0, u1), region


def to_tensor(crops: np.ndarray):
    """(N, 4, S, S) float tensor of (N, S, S, >=4) uint8 crops (RGB and the detector's mask)."""
    import torch

    x = torch.from_numpy(np.ascontiguousarray(crops[..., :4])).permute(0, 3, 1, 2).float().div_(255.0)
    x[:, :3] -= 0.5
    return x


def build_net():
    """A small U-Net: 4 -> 16 -> 32 -> 64 -> 96 channels down to SIZE / 8, back up with the skips
    (about 50 MFLOP a crop); one logit per pixel, added to the logit of the detector's mask (a
    correction of it)."""
    import torch
    import torch.nn as nn

    def conv(i, o):
        return nn.Sequential(nn.Conv2d(i, o, 3, padding=1, bias=False), nn.BatchNorm2d(o), nn.ReLU(inplace=True))

    class UNet(nn.Module):
        def __init__(self):
            super().__init__()
            self.e1 = conv(4, 16)
            self.e2 = nn.Sequential(conv(16, 32), conv(32, 32))
            self.e3 = nn.Sequential(conv(32, 64), conv(64, 64))
            self.e4 = conv(64, 96)
            self.d3 = conv(96 + 64, 48)
            self.d2 = conv(48 + 32, 24)
            self.d1 = conv(24 + 16, 16)
            self.out = nn.Conv2d(16, 1, 1)
            self.pool = nn.MaxPool2d(2)
            self.up = nn.Upsample(scale_factor=2, mode="bilinear", align_corners=False)

        def forward(self, x):
            e1 = self.e1(x)
            e2 = self.e2(self.pool(e1))
            e3 = self.e3(self.pool(e2))
            e4 = self.e4(self.pool(e3))
            d = self.d3(torch.cat([self.up(e4), e3], 1))
            d = self.d2(torch.cat([self.up(d), e2], 1))
            d = self.d1(torch.cat([self.up(d), e1], 1))
            p = x[:, 3:4].clamp(0.02, 0.98)
            return self.out(d) + torch.log(p / (1 - p))

    return UNet()


def stages_of(blob: dict) -> list[dict]:
    """The state dicts of a refiner weights file, first stage first: one as a plain `train` run
    writes it, or several (``--stack-on``: each stage redraws the previous stage's mask)."""
    return list(blob["stages"]) if "stages" in blob else [blob["state_dict"]]


def run_stages(nets, x):
    """The refined logit (N, 1, S, S) of the input tensor ``x`` (N, 4, S, S) after each network in
    turn, each averaged with its prediction on the mirror image; a later stage reads the earlier
    one's probability in place of the detector's. The last logit is returned."""
    import torch

    logit = None
    for n, net in enumerate(nets):
        if n:
            x = torch.cat([x[:, :3], torch.sigmoid(logit)], 1)
        both = net(channels_last(torch.cat([x, torch.flip(x, dims=[3])])))  # one batch: fewer, larger convolutions
        logit = 0.5 * (both[: len(x)] + torch.flip(both[len(x) :], dims=[3]))
    return logit


class Refiner:
    """Callable: (rgb, mask probabilities (N, H, W), boxes (N, 4)) -> refined probabilities (N, H, W)."""

    def __init__(self, weights: str | Path = DEFAULT_REFINER):

        blob = load_stage(
            weights, FORMAT, "mask refiner", f"python -m {__name__} --data DIR --out DIR --dump, then without --dump"
        )
        self.states = stages_of(blob)  # as saved; ``nets`` are their inference copies
        self.nets = []
        for state in self.states:
            net = build_net()
            net.load_state_dict(state)
            self.nets.append(inference_copy(net))
        self.info = blob.get("info", {})

    def refine_crops(self, crops: np.ndarray) -> np.ndarray:
        """(N, S, S) refined probabilities of (N, S, S, 4) uint8 crops (``run_stages``)."""
        import torch

        with torch.no_grad():
            return torch.sigmoid(run_stages(self.nets, to_tensor(crops)))[:, 0].numpy()

    def __call__(self, rgb: np.ndarray, probs: np.ndarray, boxes: np.ndarray) -> np.ndarray:
        if not len(probs):
            return probs
        maps = [crop_affine(b) for b in boxes]
        p8 = np.clip(probs * 255, 0, 255).astype(np.uint8)
        crops = np.stack([np.dstack([cut(rgb, A, SIZE), cut(p, A, SIZE)]) for A, p in zip(maps, p8, strict=True)])
        ref = self.refine_crops(crops)
        out = np.zeros_like(probs, dtype=np.float32)
        for k, (A, r) in enumerate(zip(maps, ref, strict=True)):
            rows, cols, region = paste(r, A, probs.shape[1:])
            out[k, rows, cols] = region
        return out


# --------------------------------------------------------------------------- data and training
def dump_split(
    split_dir: Path,
    weights: Path,
    frame_step: int,
    out_file: Path,
    threads: int | None = None,
    refiner: str | Path | None = None,
) -> dict:
    """Run the detector over every ``frame_step``-th frame of the split and save, for each
    detection of score >= SCORE_MIN matched to a ground-truth instance (mask IoU >= MATCH_IOU):
    ``crops`` (N, S+2P, S+2P, 5) uint8 (RGB, the detector's mask probability, the instance's exact
    mask), ``typer_crops`` (N, ., ., 4) (perception/segmentation/typer.py's crop of the detector's
    mask), ``labels`` (GT class), ``det_class``, ``score`` and ``iou`` (the detector's mask against
    the instance's). Resumable: sequences already done are kept in ``out_file``.partial.npz.
    With ``refiner`` (weights), the masks that are matched, scored and cut for the type classifier
    are the refined ones, as the segmenter would give them; ``crops`` keep the detector's own."""
    import torch

    from perception.segmentation.infer import load_weights
    from perception.segmentation.typer import crop_instance

    if threads:
        torch.set_num_threads(threads)
    seqs = sorted(p for p in Path(split_dir).iterdir() if (p / "meta.json").exists())
    if not seqs:
        raise ValueError(f"{split_dir}: no sequences (make a dataset with `bfm dataset`)")
    model, _ = load_weights(weights, "cpu")
    ref = Refiner(refiner) if refiner is not None else None
    keys = ("crops", "typer_crops", "labels", "det_class", "score", "iou")
    part = out_file.with_suffix(".partial.npz")
    acc: dict[str, list] = {k: [] for k in keys}
    done: list[str] = []
    if part.exists():
        z = np.load(part)
        acc = {k: list(z[k]) for k in keys}
        done = list(z["done"])
    t0, n_frames = time.time(), 0
    full = SIZE + 2 * PAD
    for n, sd in enumerate(seqs):
        if sd.name in done:
            continue
        seq = fmt.Sequence(sd)
        cls = seq.meta.class_of
        for i in range(0, seq.n, frame_step):
            rgb, inst = seq.rgb(i), seq.instance(i)
            with torch.no_grad():
                x = torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1).float().div_(255)
                o = model([x])[0]
            n_frames += 1
            scores = o["scores"].numpy()
            ids = [int(v) for v in np.unique(inst[inst > 0]) if int(v) in cls]
            cand = np.flatnonzero(scores >= SCORE_MIN)
            probs = o["masks"][cand, 0].numpy()
            drawn = ref(rgb, probs, o["boxes"][cand].numpy()) if ref is not None and len(cand) else probs
            for j, k in enumerate(cand):
                prob = probs[j]
                m = drawn[j] >= 0.5
                if not m.any() or not ids:
                    continue
                hit = inst[m]
                best, best_iou = None, 0.0
                for iid in np.unique(hit[hit > 0]):
                    if int(iid) not in cls:
                        continue
                    inter = np.count_nonzero(hit == iid)
                    iou = inter / (np.count_nonzero(m) + np.count_nonzero(inst == iid) - inter)
                    if iou > best_iou:
                        best, best_iou = int(iid), iou
                if best is None or best_iou < MATCH_IOU:
                    continue
                A = crop_affine(o["boxes"][k].numpy(), SIZE, PAD)
                gt = (inst == best).astype(np.uint8) * 255
                c = np.concatenate(
                    [
                        cut(rgb, A, full),
                        cut((prob * 255).astype(np.uint8), A, full)[..., None],
                        cut(gt, A, full)[..., None],
                    ],
                    2,
                )
                acc["crops"].append(c)
                acc["typer_crops"].append(crop_instance(rgb, m))
                acc["labels"].append(cls[best])
                acc["det_class"].append(int(o["labels"][k]))
                acc["score"].append(float(scores[k]))
                acc["iou"].append(float(best_iou))
        done.append(sd.name)
        if (n + 1) % 10 == 0 or n + 1 == len(seqs):
            np.savez(part, done=np.array(done), **{k: np.array(v) for k, v in acc.items()})
            print(
                f"  {split_dir.name}: {n + 1}/{len(seqs)} sequences, {len(acc['labels'])} detections, "
                f"{n_frames} frames in {time.time() - t0:.0f} s",
                file=sys.stderr,
            )
    res = {k: np.array(v) for k, v in acc.items()}
    np.savez(out_file, **res)
    part.unlink(missing_ok=True)
    return res


def fit_crops(crops: np.ndarray) -> np.ndarray:
    """Dumped crops resized to SIZE + 2 PAD: a dump cut for another SIZE with the same PAD / SIZE
    ratio covers the same part of the frame (the exact mask is thresholded again at 128)."""
    full = SIZE + 2 * PAD
    if crops.shape[1] == full:
        return crops
    out = np.empty((len(crops), full, full, crops.shape[3]), np.uint8)
    for k, c in enumerate(crops):
        out[k, ..., :4] = cv2.resize(c[..., :4], (full, full), interpolation=cv2.INTER_AREA)
        out[k, ..., 4:] = (cv2.resize(c[..., 4], (full, full), interpolation=cv2.INTER_AREA) >= 128)[..., None] * 255
    return out


def crop_ious(net, crops: np.ndarray, batch: int = 256, base=()) -> tuple[np.ndarray, np.ndarray]:
    """(the detector's, the refiner's) mask IoU against the exact mask, per central crop; ``base``:
    earlier stages (frozen networks) whose output ``net`` redraws."""
    import torch

    net.eval()
    c = crops[:, PAD : PAD + SIZE, PAD : PAD + SIZE]
    gt = c[..., 4] >= 128
    before = c[..., 3] >= 128
    after = []
    with torch.no_grad():
        for i in range(0, len(c), batch):
            x = _stage_input(base, to_tensor(c[i : i + batch]))
            after.append((net(x)[:, 0] > 0).numpy())
    after = np.concatenate(after)

    def iou(a, b):
        inter = (a & b).sum((1, 2))
        return inter / np.maximum((a | b).sum((1, 2)), 1)

    return iou(before, gt), iou(after, gt)


def _stage_input(base, x):
    """The input of the stage after the frozen ``base`` stages: their probability in place of the
    detector's (``x`` itself without any)."""
    import torch

    if not base:
        return x
    with torch.no_grad():
        return torch.cat([x[:, :3], torch.sigmoid(run_stages(base, x))], 1)


def train(
    dumps: list[Path],
    val_dump: Path,
    out: str | Path,
    epochs: int = 12,
    batch: int = 64,
    lr: float = 3e-3,
    seed: int = 0,
    threads: int | None = None,
    init: str | Path | None = None,
    stack_on: str | Path | None = None,
) -> dict:
    """init: refiner weights to start from (a fine-tuning run; of several stages, the last).
    stack_on: refiner weights whose stages stay frozen; the network trained redraws their output
    and is saved as a further stage after them (started from their last stage unless ``init``)."""
    import torch
    import torch.nn.functional as F

    if threads:
        torch.set_num_threads(threads)
    torch.manual_seed(seed)
    out = Path(out)
    tr = np.concatenate([fit_crops(np.load(p)["crops"]) for p in dumps])
    va = fit_crops(np.load(val_dump)["crops"])
    print(f"train crops {len(tr)}, val crops {len(va)}", file=sys.stderr)
    frozen = Refiner(stack_on) if stack_on is not None else None
    base = frozen.nets if frozen is not None else []
    net = build_net()
    start = init if init is not None else stack_on
    if start is not None:
        net.load_state_dict(Refiner(start).states[-1])
    opt = torch.optim.AdamW(net.parameters(), lr=lr, weight_decay=1e-4)
    steps = epochs * int(np.ceil(len(tr) / batch))
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=steps, pct_start=0.15)
    rng = np.random.default_rng(seed)
    history = []
    t0 = time.time()
    b0, _ = crop_ious(net, va, base=base)
    for ep in range(epochs):
        net.train()
        order = rng.permutation(len(tr))
        tot = 0.0
        for i in range(0, len(order), batch):
            c = augment_crops(tr[order[i : i + batch]], SIZE, PAD, rng)
            x = _stage_input(base, to_tensor(c))
            y = torch.from_numpy(c[..., 4] >= 128).float()
            logit = net(x)[:, 0]
            p = torch.sigmoid(logit)
            dice = 1 - (2 * (p * y).sum((1, 2)) + 1) / (p.sum((1, 2)) + y.sum((1, 2)) + 1)
            loss = F.binary_cross_entropy_with_logits(logit, y) + 0.5 * dice.mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            tot += loss.item() * len(c)
        _, after = crop_ious(net, va, base=base)
        history.append(
            {"epoch": ep + 1, "loss": tot / len(order), "val_iou": float(after.mean()), "seconds": time.time() - t0}
        )
        print(
            f"epoch {ep + 1}/{epochs}: loss {tot / len(order):.4f}, val crop IoU {after.mean():.4f} "
            f"(detector {b0.mean():.4f}; {time.time() - t0:.0f} s)",
            file=sys.stderr,
        )
    info = {
        "dumps": [str(p) for p in dumps],
        "val_dump": str(val_dump),
        "init": str(init) if init is not None else None,
        "stack_on": str(stack_on) if stack_on is not None else None,
        "stages": len(base) + 1,
        "epochs": epochs,
        "batch": batch,
        "lr": lr,
        "seed": seed,
        "train_crops": int(len(tr)),
        "val_crops": int(len(va)),
        "val_crop_iou_detector": float(b0.mean()),
        "val_crop_iou": history[-1]["val_iou"] if history else None,
        "seconds": time.time() - t0,
        "history": history,
    }
    out.mkdir(parents=True, exist_ok=True)
    stages = (frozen.states if frozen is not None else []) + [net.state_dict()]
    torch.save({"format": FORMAT, "stages": stages, "info": info}, out / "refiner.pt")
    (out / "train.json").write_text(json.dumps(info, indent=1) + "\n")
    return info


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog=f"python -m {__name__}", description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", required=True, help="a `bfm dataset` folder (train / val / test)")
    ap.add_argument("--out", required=True, help="output folder (dumps, refiner.pt, train.json)")
    ap.add_argument("--dump", action="store_true", help="run the detector over the train and val splits first")
    ap.add_argument("--seg-weights", default="assets/models/seg-cpu-small.pt", help="the detector (for --dump)")
    ap.add_argument("--frame-step", type=int, default=8, help="every n-th frame of the train split (--dump)")
    ap.add_argument("--dump-refiner", help="with --dump: the typer crops of these refiner weights' masks")
    ap.add_argument("--epochs", type=int, default=12)
    ap.add_argument("--threads", type=int)
    ap.add_argument("--init", help="refiner weights to start from")
    ap.add_argument("--stack-on", help="refiner weights kept frozen: train a further stage that redraws their masks")
    ap.add_argument("--lr", type=float, default=3e-3, help="the one-cycle schedule's peak")
    ap.add_argument("--dumps", nargs="*", help="train on these dumps (default: OUT/dump-train.npz)")
    ap.add_argument("--val-dump", help="validate on this dump (default: OUT/dump-val.npz)")
    a = ap.parse_args(argv)
    out = Path(a.out)
    try:
        if a.dump:
            out.mkdir(parents=True, exist_ok=True)
            for split, step in (("val", 2), ("train", a.frame_step)):
                r = dump_split(
                    Path(a.data) / split,
                    Path(a.seg_weights),
                    step,
                    out / f"dump-{split}.npz",
                    a.threads,
                    a.dump_refiner,
                )
                print(f"{split}: {len(r['labels'])} detections dumped")
            return 0
        dumps = [Path(p) for p in a.dumps] if a.dumps else [out / "dump-train.npz"]
        val = Path(a.val_dump) if a.val_dump else out / "dump-val.npz"
        for p in [*dumps, val]:
            if not p.exists():
                raise FileNotFoundError(f"{p}: no detector dump (run with --dump first)")
        info = train(dumps, val, out, epochs=a.epochs, lr=a.lr, threads=a.threads, init=a.init, stack_on=a.stack_on)
        print(f"val crop IoU {info['val_crop_iou']:.4f} (detector {info['val_crop_iou_detector']:.4f})")
        print(f"weights {out}/refiner.pt")
        return 0
    except (ValueError, FileNotFoundError) as e:
        print(f"refine: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
