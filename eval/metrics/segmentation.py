"""Instance segmentation scores (paper section 3.1) and COCO mAP through pycocotools.

Per frame, predicted instances (tags of a uint16 label image) are matched to ground-truth
instances by mask IoU with the Hungarian algorithm; a match needs IoU >= ``min_iou`` (0.5).
Over all matches: combat-unit type accuracy (predicted class = GT class), mean / min / max mask
IoU, per-class IoU and accuracy; recall = matches / GT instances, precision = matches / predictions.
Ground-truth instances smaller than ``min_gt_pixels`` are not counted (they are unlabelled
fragments, like COCO's annotation threshold). COCO segm and bbox mAP use the sequence's own
``annotations/coco.json`` as ground truth (iscrowd = 0 everywhere: pycocotools' loadRes forces it
on detections, and crowd GT would be ignored by the matcher).
"""

from __future__ import annotations

import contextlib
import copy
import io
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import linear_sum_assignment

from sim.format import CLASSES


@dataclass
class FramePrediction:
    """One frame's prediction: a uint16 (H, W) label image (0 = background) and, per tag, its
    class id (1-8) and score."""

    labels: np.ndarray
    classes: dict[int, int]
    scores: dict[int, float] = field(default_factory=dict)


def iou_matrix(gt: np.ndarray, pred: np.ndarray, gt_ids: list[int], pred_ids: list[int]) -> np.ndarray:
    """IoU of every (gt id, pred tag) pair from one joint histogram of the two label images."""
    if not gt_ids or not pred_ids:
        return np.zeros((len(gt_ids), len(pred_ids)))
    gmax, pmax = int(gt.max()) + 1, int(pred.max()) + 1
    joint = np.bincount(gt.astype(np.int64).ravel() * pmax + pred.astype(np.int64).ravel(), minlength=gmax * pmax)
    joint = joint.reshape(gmax, pmax)
    area_g = joint.sum(1)
    area_p = joint.sum(0)
    inter = joint[np.ix_(gt_ids, pred_ids)].astype(float)
    union = area_g[gt_ids][:, None] + area_p[pred_ids][None, :] - inter
    return np.where(union > 0, inter / np.maximum(union, 1), 0.0)


def match_frame(gt: np.ndarray, pred: np.ndarray, min_iou: float = 0.5, min_gt_pixels: int = 50):
    """[(gt_id, pred_tag, iou)] of one frame, plus the counted gt ids and pred tags."""
    ids, counts = np.unique(gt[gt > 0], return_counts=True)
    gt_ids = [int(i) for i, c in zip(ids, counts, strict=True) if c >= min_gt_pixels]
    pred_ids = [int(p) for p in np.unique(pred[pred > 0])]
    M = iou_matrix(gt, pred, gt_ids, pred_ids)
    out = []
    if M.size:
        ra, rb = linear_sum_assignment(-M)
        out = [(gt_ids[a], pred_ids[b], float(M[a, b])) for a, b in zip(ra, rb, strict=True) if M[a, b] >= min_iou]
    return out, gt_ids, pred_ids


def segmentation_scores(
    gt_frames, predictions, class_of: dict[int, int], min_iou: float = 0.5, min_gt_pixels: int = 50
) -> dict:
    """Scores over frames. gt_frames: iterable of (frame, gt uint16 (H, W)); predictions: frame ->
    FramePrediction. class_of: GT instance id -> class id. Returns a dict (see module doc) with
    'ious' (every match's IoU, for the IoU curve)."""
    ious, correct, n_gt, n_pred = [], 0, 0, 0
    per = {c: {"ious": [], "correct": 0, "n_gt": 0} for c in CLASSES}
    for i, gt in gt_frames:
        pred = predictions.get(i)
        labels = pred.labels if pred is not None else np.zeros_like(gt)
        if labels.shape != gt.shape:
            raise ValueError(f"frame {i}: prediction is {labels.shape[::-1]}, ground truth {gt.shape[::-1]} (W, H)")
        matches, gt_ids, pred_ids = match_frame(gt, labels, min_iou, min_gt_pixels)
        n_gt += len(gt_ids)
        n_pred += len(pred_ids)
        for g in gt_ids:
            per[class_of[g]]["n_gt"] += 1
        for g, p, iou in matches:
            ok = pred.classes.get(p) == class_of[g]
            ious.append(iou)
            correct += ok
            c = per[class_of[g]]
            c["ious"].append(iou)
            c["correct"] += ok
    n = len(ious)
    per_class = {
        CLASSES[c]: {
            "iou": float(np.mean(v["ious"])) if v["ious"] else None,
            "class_accuracy": v["correct"] / len(v["ious"]) if v["ious"] else None,
            "recall": len(v["ious"]) / v["n_gt"] if v["n_gt"] else None,
            "gt_instances": v["n_gt"],
        }
        for c, v in per.items()
        if v["n_gt"]
    }
    return {
        "class_accuracy": correct / n if n else 0.0,
        "miou": float(np.mean(ious)) if n else 0.0,
        "iou_min": float(np.min(ious)) if n else 0.0,
        "iou_max": float(np.max(ious)) if n else 0.0,
        "recall": n / n_gt if n_gt else 0.0,
        "precision": n / n_pred if n_pred else 0.0,
        "matched": n,
        "gt_instances": n_gt,
        "predicted_instances": n_pred,
        "per_class": per_class,
        "ious": ious,
    }


def coco_map(coco_gt: dict, predictions, frames: list[int] | None = None) -> dict:
    """COCO mAP@[.5:.95] and @.5 for masks ('segm') and boxes ('bbox').

    coco_gt: the COCO dict of annotations/coco.json; predictions: frame -> FramePrediction.
    Only the frames given (default: all predicted frames) are scored. No detections -> 0.
    """
    from pycocotools import mask as mask_util
    from pycocotools.coco import COCO
    from pycocotools.cocoeval import COCOeval

    frames = sorted(predictions) if frames is None else sorted(frames)
    dets = []
    for i in frames:
        pred = predictions.get(i)
        if pred is None:
            continue
        for tag, cls in pred.classes.items():
            m = pred.labels == tag
            if not m.any():
                continue
            rle = mask_util.encode(np.asfortranarray(m.astype(np.uint8)))
            box = mask_util.toBbox(rle).tolist()
            rle["counts"] = rle["counts"].decode()
            dets.append(
                {
                    "image_id": int(i),
                    "category_id": int(cls),
                    "segmentation": rle,
                    "bbox": box,
                    "score": float(pred.scores.get(tag, 1.0)),
                }
            )
    out = {"map": 0.0, "map50": 0.0, "bbox_map": 0.0, "bbox_map50": 0.0, "detections": len(dets)}
    if not dets:
        return out
    gt = copy.deepcopy(coco_gt)  # pycocotools rewrites annotations in place
    for a in gt["annotations"]:
        a.setdefault("iscrowd", 0)
    with contextlib.redirect_stdout(io.StringIO()):
        cg = COCO()
        cg.dataset = gt
        cg.createIndex()
        cd = cg.loadRes(dets)
        for kind, key in (("segm", ""), ("bbox", "bbox_")):
            E = COCOeval(cg, cd, kind)
            E.params.imgIds = frames
            E.evaluate()
            E.accumulate()
            E.summarize()
            out[f"{key}map"] = max(float(E.stats[0]), 0.0)
            out[f"{key}map50"] = max(float(E.stats[1]), 0.0)
            if kind == "segm":
                # COCO size ranges; None where no object of that size was there (pycocotools: -1)
                out["map_small"], out["map_medium"], out["map_large"] = (
                    float(x) if x >= 0 else None for x in E.stats[3:6]
                )
    return out
