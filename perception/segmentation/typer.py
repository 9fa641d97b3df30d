"""Second-stage type classifier: each detected instance's unit type from a full-resolution crop.

The CPU preset of Mask R-CNN sees the frame at 320x240, where an MRAP and a truck 40 m away are a
few dozen pixels of similar grey box: on the test split it typed them right 55 % and 66 % of the
time (the other classes 82-99 %). This stage looks again at each instance in the 640x480 frame:
the mask's bounding box, squared and padded by a fifth, is cut from the image and resized to
``CROP`` pixels, with the mask (smoothed into a blob like the detector's, ``coarse_masks``) as a
fourth channel, and a small CNN (four conv stages, 0.43 M parameters, trained from scratch on the
ground-truth instances of the training split) gives the type. The detector's masks and boxes
are kept; the type becomes the classifier's, and (since session 13, infer.TYPE_RESCORE) the score
is multiplied by its probability. On the test split, scored on the detector's
masks as `bfm priors` runs it (`python -m eval.priors_bench`, session 12): type accuracy 0.819 ->
0.900 (MRAP 0.55 -> 0.78, truck 0.66 -> 0.89), COCO segm mAP 0.341 -> 0.377. Trained on the exact
ground-truth silhouettes instead (before ``coarse_masks``; a throwaway script scored it on the
detector's masks), it scored 0.94 on ground-truth crops but 0.72 on the detector's masks (their
jeeps typed as transports): hence the blob.

    python -m perception.segmentation.typer --data runs/data/train-v3 --out runs/train/typer-v2 --epochs 10
    python -m perception.segmentation.typer --data runs/data/train-v3 --evaluate assets/models/typer.pt

The shipped weights were then fine-tuned on the detector's own masks too (``--det-dump`` of
refine.py's dump, ``--init``; assets/models/typer.md, run 2): on the val split's detections 0.837
-> 0.903, and in the bench with the mask refiner 0.935 -> 0.943.

Training reads every ``--frame-step``-th frame of the train split (crops cached in --out), and
scores the val split after each epoch; the weights are small enough to ship in assets/models/.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from sim import format as fmt

CROP = 48  # network input, px
PAD = 4  # crops are cut at CROP + 2 PAD so that training can shift them
MARGIN = 0.2  # the squared box grows by this share of its side
MASK_BLUR = 2.5  # px of the crop: the mask channel is a coarse blob (coarse_masks)
N_CLASSES = len(fmt.CLASSES)
DEFAULT_TYPER = Path(__file__).resolve().parents[2] / "assets" / "models" / "typer.pt"


def crop_instance(rgb: np.ndarray, mask: np.ndarray, size: int = CROP + 2 * PAD) -> np.ndarray | None:
    """(size, size, 4) uint8: the RGB crop around the mask's squared, padded box (zeros outside the
    image) with the mask (255) as the fourth channel; None for an empty mask."""
    ys, xs = np.nonzero(mask)
    if not len(xs):
        return None
    cx, cy = 0.5 * (xs.min() + xs.max() + 1), 0.5 * (ys.min() + ys.max() + 1)
    side = max(xs.max() + 1 - xs.min(), ys.max() + 1 - ys.min()) * (1 + MARGIN) * (CROP + 2 * PAD) / CROP
    side = max(side, 4.0)
    # an affine map of the square onto the crop: no copies of the whole frame
    s = size / side
    A = np.array([[s, 0, size / 2 - s * cx], [0, s, size / 2 - s * cy]], np.float32)
    interp = cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR
    img = cv2.warpAffine(rgb, A, (size, size), flags=interp, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    m = cv2.warpAffine(mask.astype(np.uint8) * 255, A, (size, size), flags=cv2.INTER_LINEAR, borderValue=0)
    return np.concatenate([img, m[..., None]], axis=2)


def coarse_masks(crops: np.ndarray, rng: np.random.Generator | None = None) -> np.ndarray:
    """The crops with their mask channel smoothed (Gaussian, MASK_BLUR px) and thresholded: the
    detector's masks are blobs (28x28 per box at half the frame's resolution), the ground truth's
    exact, and a network trained on exact silhouettes typed the detector's jeeps as transports.
    With ``rng`` (training) the threshold varies, which grows or shrinks the blob by a pixel or two."""
    out = crops.copy()
    for k in range(len(out)):
        m = cv2.GaussianBlur(out[k, :, :, 3], (0, 0), MASK_BLUR)
        t = 127 if rng is None else int(rng.integers(60, 196))
        out[k, :, :, 3] = np.where(m > t, 255, 0).astype(np.uint8)
    return out


def to_tensor(crops: np.ndarray):
    """(N, 4, CROP, CROP) float tensor of (N, CROP, CROP, 4) uint8 crops."""
    import torch

    x = torch.from_numpy(np.ascontiguousarray(crops)).permute(0, 3, 1, 2).float().div_(255.0)
    x[:, :3] -= 0.5
    return x


def build_net():
    import torch.nn as nn

    def block(i, o, n):
        layers = []
        for k in range(n):
            layers += [
                nn.Conv2d(i if k == 0 else o, o, 3, padding=1, bias=False),
                nn.BatchNorm2d(o),
                nn.ReLU(inplace=True),
            ]
        return layers

    return nn.Sequential(
        *block(4, 32, 1),
        nn.MaxPool2d(2),  # 24
        *block(32, 64, 2),
        nn.MaxPool2d(2),  # 12
        *block(64, 128, 2),
        nn.MaxPool2d(2),  # 6
        *block(128, 128, 1),
        nn.AdaptiveAvgPool2d(1),
        nn.Flatten(),
        nn.Dropout(0.2),
        nn.Linear(128, N_CLASSES),
    )


def load_stage(weights: str | Path, fmt: str, what: str, train: str) -> dict:
    """The saved blob of a second-stage network ({"format", "state_dict", "info"}); a missing file
    or one of another format is refused with the command that trains one."""
    import torch

    p = Path(weights)
    if not p.exists():
        raise FileNotFoundError(f"{p}: no {what} weights (train them: {train})")
    blob = torch.load(p, map_location="cpu", weights_only=False)
    if not isinstance(blob, dict) or blob.get("format") != fmt:
        got = blob.get("format") if isinstance(blob, dict) else type(blob).__name__
        raise ValueError(f"{p}: not a bfm {what} (format {got!r})")
    return blob


def inference_copy(net):
    """A copy of an eval-mode network for inference only: each BatchNorm folded into the
    convolution before it and the weights in channels-last layout, which CPU convolutions run
    faster. The refiner's three stages on 10 crops, 2 threads: 100 -> 66 ms (a throwaway timing,
    median of 20 calls); the outputs agree to ~1e-5. Training keeps the original networks."""
    import copy

    import torch
    import torch.nn as nn

    net = copy.deepcopy(net).eval()
    with torch.no_grad():
        for m in net.modules():
            if not isinstance(m, nn.Sequential):
                continue
            for i in range(len(m) - 1):
                conv, bn = m[i], m[i + 1]
                if isinstance(conv, nn.Conv2d) and isinstance(bn, nn.BatchNorm2d):
                    scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
                    bias = conv.bias if conv.bias is not None else torch.zeros_like(bn.running_mean)
                    conv.weight = nn.Parameter(conv.weight * scale[:, None, None, None])
                    conv.bias = nn.Parameter((bias - bn.running_mean) * scale + bn.bias)
                    m[i + 1] = nn.Identity()
    return net.to(memory_format=torch.channels_last).requires_grad_(False)


def channels_last(x):
    """x (N, C, H, W) in the layout of ``inference_copy``'s networks."""
    import torch

    return x.contiguous(memory_format=torch.channels_last)


def members_of(blob: dict) -> list[dict]:
    """The networks of a typer weights file, [{"state_dict", "info"}]: one as `train` writes it, or
    several as ``combine`` writes them (an ensemble)."""
    if "members" in blob:
        return list(blob["members"])
    return [{"state_dict": blob["state_dict"], "info": blob.get("info", {})}]


class Typer:
    """Callable: (rgb, {tag: mask}) -> {tag: (class id, probability)}. A weights file of several
    networks (``combine``) averages their probabilities."""

    def __init__(self, weights: str | Path = DEFAULT_TYPER):

        blob = load_stage(weights, "bfm-typer-1", "type classifier", f"python -m {__name__} --data DIR --out DIR")
        self.members = members_of(blob)
        self.nets = []
        for m in self.members:
            net = build_net()
            net.load_state_dict(m["state_dict"])
            self.nets.append(inference_copy(net))
        self.info = blob.get("info", {})

    def probabilities(self, crops: np.ndarray) -> np.ndarray:
        """(N, 8) class probabilities (column c-1 for class id c) of (N, CROP+2PAD, ., 4) crops:
        each network's on the crop and its mirror image, averaged over the networks."""
        import torch

        if not len(crops):
            return np.zeros((0, N_CLASSES))
        c = coarse_masks(crops[:, PAD : PAD + CROP, PAD : PAD + CROP])
        with torch.no_grad():
            x = to_tensor(c)
            both = channels_last(torch.cat([x, torch.flip(x, dims=[3])]))  # one batch of the two
            n = len(x)
            p = 0
            for net in self.nets:
                z = net(both)
                p = p + torch.softmax(z[:n] + z[n:], dim=1)
            p = p / len(self.nets)
        return p.numpy()

    def __call__(self, rgb: np.ndarray, masks: dict[int, np.ndarray]) -> dict[int, tuple[int, float]]:
        tags, crops = [], []
        for tag, m in masks.items():
            c = crop_instance(rgb, m)
            if c is not None:
                tags.append(tag)
                crops.append(c)
        if not tags:
            return {}
        P = self.probabilities(np.stack(crops))
        return {t: (int(np.argmax(p)) + 1, float(p.max())) for t, p in zip(tags, P, strict=True)}


# --------------------------------------------------------------------------- data and training
def split_crops(split_dir: Path, frame_step: int, min_pixels: int, progress: bool = True):
    """(crops (N, CROP+2PAD, ., 4) uint8, labels (N,) int64 class ids) of every ground-truth
    instance of at least ``min_pixels`` pixels in every ``frame_step``-th frame of the split."""
    seqs = sorted(p for p in Path(split_dir).iterdir() if (p / "meta.json").exists())
    if not seqs:
        raise ValueError(f"{split_dir}: no sequences (make a dataset with `bfm dataset`)")
    crops, labels = [], []
    t0 = time.time()
    for n, sd in enumerate(seqs):
        seq = fmt.Sequence(sd)
        cls = seq.meta.class_of
        for i in range(0, seq.n, frame_step):
            rgb, inst = seq.rgb(i), seq.instance(i)
            ids, counts = np.unique(inst[inst > 0], return_counts=True)
            for iid, c in zip(ids, counts, strict=True):
                if c < min_pixels or int(iid) not in cls:
                    continue
                crops.append(crop_instance(rgb, inst == iid))
                labels.append(cls[int(iid)])
        if progress and (n + 1) % 50 == 0:
            print(
                f"  {split_dir.name}: {n + 1}/{len(seqs)} sequences, {len(labels)} crops, {time.time() - t0:.0f} s",
                file=sys.stderr,
            )
    return np.stack(crops), np.array(labels, np.int64)


def cached_crops(data: Path, split: str, out: Path, frame_step: int, min_pixels: int):
    p = out / f"crops-{split}-step{frame_step}-min{min_pixels}.npz"
    if p.exists():
        z = np.load(p)
        return z["crops"], z["labels"]
    c, y = split_crops(data / split, frame_step, min_pixels)
    out.mkdir(parents=True, exist_ok=True)
    np.savez(p, crops=c, labels=y)
    return c, y


def dump_crops(path: str | Path, min_iou: float = 0.5, min_score: float = 0.5):
    """(crops, labels) of a detector dump's detections that the evaluator would match (mask IoU
    >= min_iou with their instance, score >= min_score): the detector's own masks."""
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"{p}: no detector dump (python -m perception.segmentation.refine --dump)")
    z = np.load(p)
    ok = (z["iou"] >= min_iou) & (z["score"] >= min_score)
    return z["typer_crops"][ok], z["labels"][ok].astype(np.int64)


def augment_crops(batch: np.ndarray, size: int, pad: int, rng: np.random.Generator) -> np.ndarray:
    """Random shifts of up to ``pad`` px (the central ``size`` of crops cut at size + 2 pad),
    mirror images and brightness / contrast jitter of the RGB; the other channels (masks) follow
    the shifts and mirrors. Shared with the mask refiner (refine.py)."""
    n = len(batch)
    out = np.empty((n, size, size, batch.shape[3]), np.uint8)
    dx, dy = rng.integers(0, 2 * pad + 1, n), rng.integers(0, 2 * pad + 1, n)
    flip = rng.random(n) < 0.5
    gain, bias = rng.uniform(0.75, 1.25, n), rng.uniform(-25, 25, n)
    for k in range(n):
        c = batch[k, dy[k] : dy[k] + size, dx[k] : dx[k] + size]
        if flip[k]:
            c = c[:, ::-1]
        rgb = np.clip(c[..., :3].astype(np.float32) * gain[k] + bias[k], 0, 255).astype(np.uint8)
        out[k] = np.concatenate([rgb, c[..., 3:]], axis=2)
    return out


def accuracy(typer_net, crops: np.ndarray, labels: np.ndarray, batch: int = 512) -> tuple[float, dict[str, float]]:
    """Overall and per-class accuracy of a network (eval mode; the crop alone) or of a ``Typer``
    (as it is used: with the mirror image, its networks averaged) on cached crops."""
    import torch

    pred = [np.zeros(0, np.int64)]
    if isinstance(typer_net, Typer):
        pred += [typer_net.probabilities(crops[i : i + batch]).argmax(1) + 1 for i in range(0, len(crops), batch)]
    else:
        typer_net.eval()
        with torch.no_grad():
            for i in range(0, len(crops), batch):
                x = to_tensor(coarse_masks(crops[i : i + batch, PAD : PAD + CROP, PAD : PAD + CROP]))
                pred.append(typer_net(x).argmax(1).numpy() + 1)
    pred = np.concatenate(pred)
    per = {fmt.CLASSES[c]: float((pred[labels == c] == c).mean()) for c in sorted(fmt.CLASSES) if (labels == c).any()}
    return float((pred == labels).mean()), per


def train(
    data: str | Path,
    out: str | Path,
    epochs: int = 10,
    batch: int = 128,
    lr: float = 2e-3,
    frame_step: int = 4,
    min_pixels: int = 20,
    seed: int = 0,
    threads: int | None = None,
    det_dumps: tuple[Path, ...] = (),
    init: str | Path | None = None,
) -> dict:
    """det_dumps: detector dumps of perception/segmentation/refine.py (``dump-train.npz``) whose
    crops of the detector's own masks join the ground truth's; init: weights to start from (of an
    ensemble, its first network)."""
    import torch

    if threads:
        torch.set_num_threads(threads)
    torch.manual_seed(seed)
    data, out = Path(data), Path(out)
    tr_x, tr_y = cached_crops(data, "train", out, frame_step, min_pixels)
    va_x, va_y = cached_crops(data, "val", out, frame_step, min_pixels)
    n_gt = len(tr_y)
    for p in det_dumps:
        x, y = dump_crops(p)
        tr_x, tr_y = np.concatenate([tr_x, x]), np.concatenate([tr_y, y])
    print(f"train crops {len(tr_y)} ({n_gt} of the ground truth), val crops {len(va_y)}", file=sys.stderr)
    net = build_net()
    if init is not None:
        start = Typer(init)
        if len(start.nets) > 1:  # one network trains; --combine it with the others afterwards
            print(f"{init}: an ensemble of {len(start.nets)} networks, starting from the first", file=sys.stderr)
        net.load_state_dict(start.members[0]["state_dict"])
    opt = torch.optim.AdamW(net.parameters(), lr=lr, weight_decay=1e-4)
    steps = epochs * int(np.ceil(len(tr_y) / batch))
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=steps, pct_start=0.15)
    # classes are unevenly common (helicopters and UAVs only fly in some scenes): weigh them equally
    counts = np.bincount(tr_y, minlength=N_CLASSES + 1)[1:].astype(np.float64)
    w = torch.tensor(counts.sum() / np.maximum(counts, 1) / N_CLASSES, dtype=torch.float32)
    loss_fn = torch.nn.CrossEntropyLoss(weight=w, label_smoothing=0.05)
    rng = np.random.default_rng(seed)
    history = []
    acc, per = 0.0, {}
    t0 = time.time()
    for ep in range(epochs):
        net.train()
        order = rng.permutation(len(tr_y))
        tot = 0.0
        for i in range(0, len(order), batch):
            idx = order[i : i + batch]
            x = to_tensor(coarse_masks(augment_crops(tr_x[idx], CROP, PAD, rng), rng))
            y = torch.from_numpy(tr_y[idx] - 1)
            loss = loss_fn(net(x), y)
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            tot += loss.item() * len(idx)
        acc, per = accuracy(net, va_x, va_y)
        history.append({"epoch": ep + 1, "loss": tot / len(order), "val_accuracy": acc, "seconds": time.time() - t0})
        print(
            f"epoch {ep + 1}/{epochs}: loss {tot / len(order):.3f}, val accuracy {acc:.3f} ({time.time() - t0:.0f} s)",
            file=sys.stderr,
        )
    info = {
        "data": str(data),
        "det_dumps": [str(p) for p in det_dumps],
        "init": str(init) if init is not None else None,
        "frame_step": frame_step,
        "min_pixels": min_pixels,
        "epochs": epochs,
        "batch": batch,
        "lr": lr,
        "seed": seed,
        "train_crops": int(len(tr_y)),
        "val_crops": int(len(va_y)),
        "val_accuracy": acc,
        "val_per_class": per,
        "seconds": time.time() - t0,
        "history": history,
    }
    out.mkdir(parents=True, exist_ok=True)
    torch.save({"format": "bfm-typer-1", "state_dict": net.state_dict(), "info": info}, out / "typer.pt")
    (out / "train.json").write_text(json.dumps(info, indent=1) + "\n")
    return info


def combine(weights: list[str | Path], out: str | Path) -> Path:
    """One weights file of the networks of several (an ensemble whose probabilities ``Typer``
    averages), written to ``out``/typer.pt."""
    import torch

    if len(weights) < 2:
        raise ValueError("--combine needs at least two weights files")
    members = []
    for w in weights:
        blob = load_stage(w, "bfm-typer-1", "type classifier", f"python -m {__name__} --data DIR --out DIR")
        members += members_of(blob)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    info = {"combined": [str(w) for w in weights], "networks": len(members)}
    torch.save({"format": "bfm-typer-1", "members": members, "info": info}, out / "typer.pt")
    return out / "typer.pt"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog=f"python -m {__name__}", description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", help="a `bfm dataset` folder (train / val / test); not needed with --combine")
    ap.add_argument("--out", help="training output folder (typer.pt, train.json, cached crops)")
    ap.add_argument("--evaluate", metavar="WEIGHTS", help="score these weights on the val and test splits")
    ap.add_argument("--epochs", type=int, default=10)
    ap.add_argument("--frame-step", type=int, default=4)
    ap.add_argument("--threads", type=int)
    ap.add_argument("--det-dump", nargs="*", default=[], help="detector dumps (refine.py --dump) to train on too")
    ap.add_argument("--init", help="weights to start from")
    ap.add_argument("--lr", type=float, default=2e-3, help="the one-cycle schedule's peak")
    ap.add_argument("--seed", type=int, default=0, help="initial weights, order and augmentation")
    ap.add_argument(
        "--combine", nargs="+", metavar="WEIGHTS", help="instead: write these networks as one ensemble to --out"
    )
    a = ap.parse_args(argv)
    try:
        if a.combine:
            if not a.out:
                ap.error("--out is required with --combine")
            print(f"wrote {combine(a.combine, a.out)}")
            return 0
        if not a.data:
            ap.error("--data is required to train or to --evaluate")
        if a.evaluate:
            t = Typer(a.evaluate)
            sets = [(s, *split_crops(Path(a.data) / s, a.frame_step, 20, progress=False)) for s in ("val", "test")]
            sets += [(f"detector masks {p}", *dump_crops(p)) for p in a.det_dump]
            for name, x, y in sets:
                acc, per = accuracy(t, x, y)
                print(
                    f"{name}: {len(y)} crops, accuracy {acc:.3f}; " + ", ".join(f"{k} {v:.2f}" for k, v in per.items())
                )
            return 0
        if not a.out:
            ap.error("--out is required for training")
        info = train(
            a.data,
            a.out,
            epochs=a.epochs,
            frame_step=a.frame_step,
            threads=a.threads,
            det_dumps=tuple(Path(p) for p in a.det_dump),
            init=a.init,
            lr=a.lr,
            seed=a.seed,
        )
        print(f"val accuracy {info['val_accuracy']:.3f}; weights {a.out}/typer.pt")
        return 0
    except (ValueError, FileNotFoundError) as e:
        print(f"typer: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
