"""Inference: an RGB frame -> the paper's output (a uint16 label image, 0 = background, each
instance its own tag) plus detections [{"id", "class_id", "score", "box_xyxy"}].

A detection's score is its class score times its mask's quality, the mean mask probability over
the pixels it keeps (``MASK_RESCORE``; the class score alone decides which detections are kept).
Instances are painted in ascending score, so where masks overlap the most confident one wins;
tags are 1..N in descending score. A mask that mostly repeats a more confident one (IoU above
``OVERLAP_IOU``, whatever the class) is dropped first. Two second stages run by default where
their weights ship: the mask refiner (refine.py) redraws each detection's mask from a
full-resolution crop before all this, and the type classifier (typer.py) then types each kept
detection from its whole mask, its probability joining the score (``TYPE_RESCORE``). A weights
file (``torch.save`` of {"preset", "state_dict", ...}) is what `bfm train-seg` writes and what
ships in ``assets/models/``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from perception.segmentation.model import build_model, get_preset

# class-agnostic suppression of duplicate masks (torchvision's NMS is per class: the same vehicle
# comes out as a tank and as an MRAP). Validation split of train-v3, 100 frames, the 9600-step
# model, score >= 0.5, IoU above which the less confident is dropped, none / 0.5 / 0.3: type
# accuracy 0.811 / 0.814 / 0.820, mIoU 0.774 / 0.774 / 0.776, segm mAP 0.268 / 0.274 / 0.279,
# precision 0.518 / 0.702 / 0.768, recall 0.708 throughout (a throwaway script; 0.2 and 0.1 and
# a containment rule did no better). On the test split, `python -m eval.priors_bench`, none ->
# 0.3: mAP 0.258 -> 0.266, mAP@.5 0.500 -> 0.516, precision 0.497 -> 0.762, type accuracy and
# mIoU unchanged (0.770, 0.775)
OVERLAP_IOU = 0.3
# a detection's score times its mask's mean probability over the pixels it keeps (the idea of Mask
# Scoring R-CNN, without its learned head): the class score says what it is, not how well its
# mask fits, and COCO's mAP ranks by the score. Validation split of train-v3, 100 frames, the
# 11600-step model, class score -> rescored: segm mAP 0.298 -> 0.319, mAP@.5 0.550 -> 0.577, type
# accuracy 0.856 -> 0.854, mIoU 0.776, recall 0.706 -> 0.708 (a throwaway script); the square
# root of the mask quality gave 0.313
MASK_RESCORE = True
# with the type classifier on, a detection's score is also multiplied by the classifier's
# probability of the type it gives: the detector's class score is that of the class it chose, which
# the classifier may have changed. Test split, 400 frames, with refiner.pt and typer.pt (a
# throwaway script on cached detections): segm mAP 0.640 -> 0.652, mAP@.5 0.798 -> 0.812; the
# square root of the probability 0.650. Val split, 400 frames: 0.625 -> 0.638.
TYPE_RESCORE = True


def default_device() -> str:
    import torch

    return "cuda" if torch.cuda.is_available() else "cpu"


def load_weights(path: str | Path, device: str | None = None):
    """(model in eval mode, the weights file's metadata)."""
    import torch

    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(
            f"segmentation weights {path} do not exist; train them with `bfm train-seg` "
            "or use the shipped assets/models/seg-cpu-small.pt"
        )
    blob = torch.load(path, map_location="cpu", weights_only=False)
    if not isinstance(blob, dict) or "state_dict" not in blob or "preset" not in blob:
        raise ValueError(f"{path}: not a bfm segmentation weights file (needs 'preset' and 'state_dict')")
    model = build_model(get_preset(blob["preset"]))
    state = {k: v.float() if v.is_floating_point() else v for k, v in blob["state_dict"].items()}
    model.load_state_dict(state)
    model.eval().to(device or default_device())
    return model, {k: v for k, v in blob.items() if k != "state_dict"}


def _grow(box: np.ndarray) -> np.ndarray:
    """A detection box grown to hold its whole pasted mask (torchvision pastes the 28x28 mask on
    the box widened by 2/28, about 4 % a side) plus a pixel."""
    pad = 0.05 * (box[2:] - box[:2]) + 1.0
    return np.concatenate([box[:2] - pad, box[2:] + pad])


def _mask_iou(a: np.ndarray, b: np.ndarray, box_a: np.ndarray, box_b: np.ndarray) -> float:
    """IoU of two full-image boolean masks, counted inside their grown boxes' union (0 when those
    do not overlap)."""
    box_a, box_b = _grow(box_a), _grow(box_b)
    lo, hi = np.maximum(box_a[:2], box_b[:2]), np.minimum(box_a[2:], box_b[2:])
    if (hi <= lo).any():
        return 0.0
    u0, v0 = np.maximum(np.floor(np.minimum(box_a[:2], box_b[:2])).astype(int), 0)
    u1, v1 = np.ceil(np.maximum(box_a[2:], box_b[2:])).astype(int) + 1
    ra, rb = a[v0:v1, u0:u1], b[v0:v1, u0:u1]
    inter = np.count_nonzero(ra & rb)
    return inter / max(np.count_nonzero(ra | rb), 1)


def to_labels(
    output: dict,
    shape: tuple[int, int],
    score_thresh: float = 0.5,
    mask_thresh: float = 0.5,
    overlap_iou: float = OVERLAP_IOU,
    rescore: bool = MASK_RESCORE,
    retype=None,
    type_rescore: bool = TYPE_RESCORE,
):
    """(uint16 label image, detections) from one torchvision Mask R-CNN output dict. Detections
    with a class score of at least ``score_thresh`` are kept, scored (``rescore``: times their
    mask's mean probability) and ranked. A detection whose mask overlaps a more confident one's by
    more than ``overlap_iou`` (mask IoU, any class) is dropped; 1 keeps every detection.
    ``retype`` ({k: mask} -> {k: (class id, probability)}, the type classifier) then gives the
    remaining detections their types (``type_rescore``: their scores times its probability), and
    they are ranked again before they are painted."""
    scores = output["scores"].detach().cpu().numpy().astype(np.float64)
    keep = np.flatnonzero(scores >= score_thresh)
    labels = np.zeros(shape, np.uint16)
    dets = []
    prob = output["masks"].detach().cpu().numpy()[:, 0] if len(keep) else None
    masks = {k: prob[k] >= mask_thresh for k in keep}  # only the detections above the score
    if rescore:
        scores = scores.copy()
        for k in keep:
            scores[k] *= float(prob[k][masks[k]].mean()) if masks[k].any() else 0.0
    order = keep[np.argsort(-scores[keep], kind="stable")]
    boxes = output["boxes"].detach().cpu().numpy()
    classes = output["labels"].detach().cpu().numpy()
    kept: list[int] = []
    for k in order:  # most confident first
        if not masks[k].any():
            continue
        if overlap_iou < 1 and any(_mask_iou(masks[k], masks[j], boxes[k], boxes[j]) > overlap_iou for j in kept):
            continue  # the same object again, mostly under another class
        kept.append(k)
    order = kept
    if retype is not None and kept:
        classes = classes.copy()
        for k, (c, p) in retype({k: masks[k] for k in kept}).items():
            classes[k] = c
            if type_rescore:
                scores[k] *= p
        order = sorted(kept, key=lambda k: -scores[k])
    for tag, k in reversed(list(enumerate(order, 1))):  # low scores first: the best is painted last
        labels[masks[k]] = tag
    present = set(np.unique(labels).tolist())
    for tag, k in enumerate(order, 1):
        if tag in present:
            dets.append(
                {
                    "id": tag,
                    "class_id": int(classes[k]),
                    "score": float(scores[k]),
                    "box_xyxy": [float(x) for x in boxes[k]],
                }
            )
    return labels, dets


def _named(path: str | Path | None) -> str | None:
    """A weights file as the priors' settings record it: relative to the repository when inside
    it, so that the same run on another checkout writes the same bytes."""
    if path is None:
        return None
    root = Path(__file__).resolve().parents[2]
    p = Path(path).resolve()
    return str(p.relative_to(root)) if p.is_relative_to(root) else str(path)


class Segmenter:
    """Callable: rgb uint8 (H, W, 3) -> (labels uint16 (H, W), detections)."""

    def __init__(
        self,
        weights: str | Path | None = None,
        model=None,
        device: str | None = None,
        score_thresh: float = 0.5,
        mask_thresh: float = 0.5,
        overlap_iou: float = OVERLAP_IOU,
        rescore: bool = MASK_RESCORE,
        typer: str | Path | None = "default",
        refiner: str | Path | None = "default",
        type_rescore: bool = TYPE_RESCORE,
    ):
        """typer: the second-stage type classifier's weights (perception/segmentation/typer.py),
        "default" for the shipped one where it is present, None for the detector's own classes.
        refiner: the second-stage mask refiner's (perception/segmentation/refine.py), likewise;
        None for the detector's own masks."""
        if model is None:
            model, self.info = load_weights(weights, device)
        else:
            self.info = {}
        from perception.segmentation.typer import DEFAULT_TYPER, Typer

        if typer == "default":
            typer = DEFAULT_TYPER if DEFAULT_TYPER.exists() else None
        self.typer = Typer(typer) if typer is not None else None
        from perception.segmentation.refine import DEFAULT_REFINER, Refiner

        if refiner == "default":
            refiner = DEFAULT_REFINER if DEFAULT_REFINER.exists() else None
        self.refiner = Refiner(refiner) if refiner is not None else None
        self.info = {**self.info, "typer": _named(typer), "refiner": _named(refiner)}
        self.model = model
        self.device = next(model.parameters()).device
        self.score_thresh = score_thresh
        self.mask_thresh = mask_thresh
        self.overlap_iou = overlap_iou
        self.rescore = rescore
        self.type_rescore = type_rescore

    def __call__(self, rgb: np.ndarray):
        import torch

        was_training = self.model.training
        self.model.eval()
        with torch.no_grad():
            x = torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1).float().div_(255).to(self.device)
            out = self.model([x])[0]
        if was_training:
            self.model.train()
        if self.refiner is not None:
            # the detections that can be kept get their masks redrawn at the frame's resolution
            keep = torch.nonzero(out["scores"] >= self.score_thresh)[:, 0]
            if len(keep):
                probs = out["masks"][keep, 0].detach().cpu().numpy()
                ref = self.refiner(rgb, probs, out["boxes"][keep].detach().cpu().numpy())
                out["masks"][keep, 0] = torch.from_numpy(ref).to(out["masks"].device)
        retype = (lambda masks: self.typer(rgb, masks)) if self.typer is not None else None
        return to_labels(
            out,
            rgb.shape[:2],
            self.score_thresh,
            self.mask_thresh,
            self.overlap_iou,
            self.rescore,
            retype,
            self.type_rescore,
        )
