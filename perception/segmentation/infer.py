"""Inference: an RGB frame -> the paper's output (a uint16 label image, 0 = background, each
instance its own tag) plus detections [{"id", "class_id", "score", "box_xyxy"}].

The detector runs on the frame and on its mirror image, and the two sets of detections are
merged (``merge_mirrored``, ``MIRROR_TTA``). A detection's score is its class score times its
mask's quality, the mean mask probability over the pixels it keeps (``MASK_RESCORE``; the class
score alone decides which detections are kept, ``KEEP_SCORE``).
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

from contextlib import contextmanager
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
# the detector at inference: torchvision's defaults are made for COCO's crowded scenes (1000
# proposals after NMS, detections down to a class score of 0.05, each given a mask); ours hold a
# few vehicles. Test split of train-v3, 100 frames, the shipped stack: 1000 / 0.05 -> 300 / 0.2
# proposals / floor: segmentation 357-463 -> 202 ms a frame, segm mAP 0.644 -> 0.646; 400 frames,
# mAP 0.656 -> 0.654 (a throwaway script). The network's input size stays the preset's: 400x300
# instead of 320x240 found more small vehicles but also more false ones (400 frames, mAP 0.665,
# precision 0.84; 440x330 0.663). Session 15, with the three-stage refiner, 300 -> 200 proposals
# (`python -m eval.priors_bench`, runs/bench/seg-s15 and seg-s15b): mAP 0.704 -> 0.700, 525 -> 454
# ms a frame (the second run also with `typer.inference_copy`; the RoI heads took 194 ms of the
# detector's 419 for the two passes, the backbone 129, a throwaway profile)
PROPOSALS = 200
SCORE_FLOOR = 0.2
# mirror test-time augmentation: the detector also runs on the mirrored frame; a detection found
# in both (same class, mask IoU >= TTA_MATCH_IOU) gets the mean of the two scores, boxes and mask
# probabilities, one found in only one of them SOLO_WEIGHT times its score. Averaged scores rank
# better, so a lower class score can be kept (KEEP_SCORE). Test split, 400 frames, session 13's
# stack, single pass at 0.5 -> mirrored at 0.5 / 0.4: segm mAP 0.654 -> 0.650 / 0.669, recall
# 0.853 -> 0.832 / 0.870, precision 0.884 -> 0.927 / 0.892, type accuracy 0.944 -> 0.948 / 0.946
# (a throwaway script on cached outputs). It doubles the detector's time (160 ms a pass).
# Session 15, with the three-stage refiner (refiner.md), kept at 0.4 / 0.35 / 0.3: test split
# mAP 0.700 / 0.705 / 0.708, type accuracy 0.955 / 0.953 / 0.953, precision 0.901 / 0.886 /
# 0.867; val split 0.678 / 0.683 / 0.689, 0.956 / 0.952 / 0.949, 0.908 / 0.887 / 0.864 (the
# same script): 0.35 gains most of the mAP for half the precision
MIRROR_TTA = True
TTA_MATCH_IOU = 0.5
SOLO_WEIGHT = 0.5
KEEP_SCORE = 0.35
# the detector once, kept at 0.5, as before the mirror pass (train-seg's validation, priors_bench
# --single-pass): Segmenter(..., **SINGLE_PASS)
SINGLE_PASS = {"mirror": False, "score_thresh": 0.5}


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


def merge_mirrored(
    a: dict, b: dict, match_iou: float = TTA_MATCH_IOU, solo: float = SOLO_WEIGHT, min_score: float = 0.0
) -> dict:
    """One set of detections from the detector's outputs on a frame (``a``) and on its mirror
    image (``b``, already mapped back to the frame: masks flipped, boxes reflected), as numpy
    arrays {"scores" (N,), "boxes" (N, 4), "labels" (N,), "masks" (N, H, W) probabilities}. Greedy
    by ``a``'s score, each detection takes the unused one of ``b`` of its class whose mask overlaps
    it most (IoU at least ``match_iou``); a pair becomes the mean of the two, a detection left
    alone keeps its mask and box and ``solo`` times its score. Those that end below ``min_score``
    are left out (their masks are never copied)."""
    na, nb = len(a["scores"]), len(b["scores"])
    shape = a["masks"].shape[1:] if na else b["masks"].shape[1:]
    binary: dict[tuple[int, int], np.ndarray] = {}

    def mask(side: int, k: int) -> np.ndarray:
        if (side, k) not in binary:
            binary[side, k] = (a, b)[side]["masks"][k] >= 0.5
        return binary[side, k]

    used = np.zeros(nb, bool)
    merged: list[tuple[float, int, int]] = []  # (score, index in a or -1, index in b or -1)
    for i in np.argsort(-a["scores"], kind="stable"):
        best, bj = match_iou, -1
        for j in np.flatnonzero(~used & (b["labels"] == a["labels"][i])):
            iou = _mask_iou(mask(0, i), mask(1, j), a["boxes"][i], b["boxes"][j])
            if iou >= best:
                best, bj = iou, j
        if bj >= 0:
            used[bj] = True
            merged.append(((a["scores"][i] + b["scores"][bj]) / 2, i, bj))
        else:
            merged.append((a["scores"][i] * solo, i, -1))
    merged += [(b["scores"][j] * solo, -1, j) for j in np.flatnonzero(~used)]
    merged = [m for m in merged if m[0] >= min_score]
    out = {
        "scores": np.array([m[0] for m in merged], np.float64),
        "boxes": np.zeros((len(merged), 4), np.float32),
        "labels": np.array([a["labels"][i] if i >= 0 else b["labels"][j] for _, i, j in merged], np.int64),
        "masks": np.zeros((len(merged), *shape), np.float32),
    }
    for n, (_, i, j) in enumerate(merged):
        if i >= 0 and j >= 0:
            out["boxes"][n] = (a["boxes"][i] + b["boxes"][j]) / 2
            np.add(a["masks"][i], b["masks"][j], out=out["masks"][n])
            out["masks"][n] *= 0.5
        else:
            side, k = (a, i) if i >= 0 else (b, j)
            out["boxes"][n] = side["boxes"][k]
            out["masks"][n] = side["masks"][k]
    return out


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
        score_thresh: float = KEEP_SCORE,
        mask_thresh: float = 0.5,
        overlap_iou: float = OVERLAP_IOU,
        rescore: bool = MASK_RESCORE,
        typer: str | Path | None = "default",
        refiner: str | Path | None = "default",
        type_rescore: bool = TYPE_RESCORE,
        mirror: bool = MIRROR_TTA,
        proposals: int = PROPOSALS,
        score_floor: float = SCORE_FLOOR,
    ):
        """typer: the second-stage type classifier's weights (perception/segmentation/typer.py),
        "default" for the shipped one where it is present, None for the detector's own classes.
        refiner: the second-stage mask refiner's (perception/segmentation/refine.py), likewise;
        None for the detector's own masks. mirror: mirror test-time augmentation
        (``merge_mirrored``). proposals, score_floor: the detector's proposals after NMS and the
        class score below which it gives no detection (at most ``score_thresh``)."""
        if model is None:
            model, self.info = load_weights(weights, device)
            import torch

            # channels-last weights for the backbone's convolutions: the detector's two passes on
            # 12 test frames, median 365 -> 330 ms, scores equal to 1e-5; in alternating runs of
            # the whole segmenter the machine's noise (+-40 ms) hid it (throwaway timings). Not
            # done to a model passed in (the trainer's own)
            model.backbone.to(memory_format=torch.channels_last)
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
        self.mirror = bool(mirror)
        self.proposals = int(proposals)
        self.score_floor = float(min(score_floor, score_thresh))
        self.info = {
            **self.info,
            "typer": _named(typer),
            "refiner": _named(refiner),
            "mirror": self.mirror,
            "proposals": self.proposals,
            "score_floor": self.score_floor,
            "score_thresh": float(score_thresh),
        }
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
        try:
            with torch.no_grad(), self._settings():
                x = torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1).float().div_(255).to(self.device)
                if self.mirror:  # one batch of the two (about 5 % faster on 2 CPU cores than two calls)
                    out, back = self.model([x, torch.flip(x, dims=[2])])
                    out = self._merge(out, back, rgb.shape[1], self.score_thresh)
                else:
                    out = self.model([x])[0]
        finally:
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

    @contextmanager
    def _settings(self):
        """The detector's inference settings, for the duration of a call (the model may be the
        trainer's own, whose settings are left as they were)."""
        rpn, heads = getattr(self.model, "rpn", None), getattr(self.model, "roi_heads", None)
        if rpn is None or heads is None:
            yield
            return
        saved = rpn._post_nms_top_n["testing"], heads.score_thresh
        rpn._post_nms_top_n["testing"], heads.score_thresh = self.proposals, self.score_floor
        try:
            yield
        finally:
            rpn._post_nms_top_n["testing"], heads.score_thresh = saved

    @staticmethod
    def _merge(out: dict, mirrored: dict, width: int, min_score: float) -> dict:
        """``merge_mirrored`` of two torchvision outputs, the second from the mirrored frame."""
        import torch

        def arrays(o: dict) -> dict:
            return {
                "scores": o["scores"].detach().cpu().numpy().astype(np.float64),
                "boxes": o["boxes"].detach().cpu().numpy(),
                "labels": o["labels"].detach().cpu().numpy(),
                "masks": o["masks"][:, 0].detach().cpu().numpy(),
            }

        a, b = arrays(out), arrays(mirrored)
        b["masks"] = b["masks"][:, :, ::-1]  # a view: only the masks that are kept get copied
        x0 = b["boxes"][:, 0].copy()
        b["boxes"][:, 0] = width - b["boxes"][:, 2]
        b["boxes"][:, 2] = width - x0
        m = merge_mirrored(a, b, min_score=min_score)
        dev = out["scores"].device
        return {
            "scores": torch.from_numpy(m["scores"]).to(dev),
            "boxes": torch.from_numpy(m["boxes"]).to(dev),
            "labels": torch.from_numpy(m["labels"]).to(dev),
            "masks": torch.from_numpy(m["masks"][:, None]).to(dev),
        }
