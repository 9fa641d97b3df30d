"""Inference: an RGB frame -> the paper's output (a uint16 label image, 0 = background, each
instance its own tag) plus detections [{"id", "class_id", "score", "box_xyxy"}].

Instances are painted in ascending score, so where masks overlap the most confident one wins;
tags are 1..N in descending score. A weights file (``torch.save`` of {"preset", "state_dict",
...}) is what `bfm train-seg` writes and what ships in ``assets/models/``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from perception.segmentation.model import build_model, get_preset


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


def to_labels(output: dict, shape: tuple[int, int], score_thresh: float = 0.5, mask_thresh: float = 0.5):
    """(uint16 label image, detections) from one torchvision Mask R-CNN output dict."""
    scores = output["scores"].detach().cpu().numpy()
    keep = np.flatnonzero(scores >= score_thresh)
    order = keep[np.argsort(-scores[keep], kind="stable")]
    labels = np.zeros(shape, np.uint16)
    dets = []
    masks = output["masks"].detach().cpu().numpy()[:, 0] if len(order) else None
    boxes = output["boxes"].detach().cpu().numpy()
    classes = output["labels"].detach().cpu().numpy()
    for tag, k in reversed(list(enumerate(order, 1))):  # low scores first: the best is painted last
        m = masks[k] >= mask_thresh
        if not m.any():
            continue
        labels[m] = tag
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


class Segmenter:
    """Callable: rgb uint8 (H, W, 3) -> (labels uint16 (H, W), detections)."""

    def __init__(
        self,
        weights: str | Path | None = None,
        model=None,
        device: str | None = None,
        score_thresh: float = 0.5,
        mask_thresh: float = 0.5,
    ):
        if model is None:
            model, self.info = load_weights(weights, device)
        else:
            self.info = {}
        self.model = model
        self.device = next(model.parameters()).device
        self.score_thresh = score_thresh
        self.mask_thresh = mask_thresh

    def __call__(self, rgb: np.ndarray):
        import torch

        was_training = self.model.training
        self.model.eval()
        with torch.no_grad():
            x = torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1).float().div_(255).to(self.device)
            out = self.model([x])[0]
        if was_training:
            self.model.train()
        return to_labels(out, rgb.shape[:2], self.score_thresh, self.mask_thresh)
