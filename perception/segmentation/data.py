"""Training samples for Mask R-CNN from sequence folders (sim.format), with augmentation.

A sample is one cam0 frame: the RGB image as float (3, H, W) in [0, 1] and the torchvision
target {"boxes" (N, 4) float xyxy px, "labels" (N,) int64 class ids 1-8, "masks" (N, H, W)
uint8}, built from the instance image (every target of at least ``min_pixels`` visible pixels)
and the classes in meta.json. Augmentation (the paper's image augmentation): mirror, scale and
stretch, small rotation, a random zoom-in crop, brightness / contrast / colour jitter. Boxes are
recomputed from the transformed masks, so they stay exact.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from sim import format as fmt


@dataclass
class Augment:
    flip: float = 0.5  # probability of a horizontal mirror
    scale: tuple[float, float] = (0.8, 1.25)
    stretch: float = 0.1  # aspect change up to +-10 %
    rotate_deg: float = 5.0
    zoom: float = 0.5  # probability of a zoom-in crop (50-100 % of the frame)
    color: float = 0.25  # brightness / contrast jitter amplitude


class FrameIndex:
    """(sequence, frame) pairs of a list of sequence folders, with each sequence's classes."""

    def __init__(self, sequences: list[Path], frame_step: int = 1):
        self.items: list[tuple[int, int]] = []
        self.seqs: list[fmt.Sequence] = []
        for s in sequences:
            seq = fmt.Sequence(s)
            k = len(self.seqs)
            self.seqs.append(seq)
            self.items += [(k, i) for i in range(0, seq.n, frame_step)]
        if not self.items:
            raise ValueError("no frames: the sequence list is empty")

    def __len__(self) -> int:
        return len(self.items)

    def load(self, j: int) -> tuple[np.ndarray, np.ndarray, dict[int, int]]:
        k, i = self.items[j]
        seq = self.seqs[k]
        return seq.rgb(i), seq.instance(i), seq.meta.class_of


def targets_from_instances(inst: np.ndarray, class_of: dict[int, int], min_pixels: int = 20):
    """(boxes (N, 4) xyxy float32, labels (N,) int64, masks (N, H, W) uint8) of the instance image."""
    ids, counts = np.unique(inst[inst > 0], return_counts=True)
    ids = [int(i) for i, c in zip(ids, counts, strict=True) if c >= min_pixels and int(i) in class_of]
    H, W = inst.shape
    boxes = np.zeros((len(ids), 4), np.float32)
    masks = np.zeros((len(ids), H, W), np.uint8)
    for n, iid in enumerate(ids):
        m = inst == iid
        ys, xs = np.nonzero(m)
        boxes[n] = [xs.min(), ys.min(), xs.max() + 1, ys.max() + 1]
        masks[n] = m
    labels = np.array([class_of[i] for i in ids], np.int64)
    return boxes, labels, masks


def augment(rgb: np.ndarray, inst: np.ndarray, rng: np.random.Generator, aug: Augment):
    """The same random geometric transform on image and instance image, colour jitter on the image."""
    H, W = inst.shape
    if rng.random() < aug.flip:
        rgb, inst = rgb[:, ::-1], inst[:, ::-1]
    s = rng.uniform(*aug.scale)
    st = 1 + rng.uniform(-aug.stretch, aug.stretch)
    sx, sy = s * st, s / st
    a = np.radians(rng.uniform(-aug.rotate_deg, aug.rotate_deg))
    c, sn = np.cos(a), np.sin(a)
    A = np.array([[sx * c, -sy * sn], [sx * sn, sy * c]])
    centre = np.array([(W - 1) / 2, (H - 1) / 2])
    if rng.random() < aug.zoom:  # zoom in on a random part of the frame
        z = rng.uniform(1.0, 2.0)
        A = A * z
        centre = centre + rng.uniform(-0.5, 0.5, 2) * np.array([W, H]) * (1 - 1 / z)
    M = np.hstack([A, (np.array([(W - 1) / 2, (H - 1) / 2]) - A @ centre)[:, None]])
    rgb = cv2.warpAffine(np.ascontiguousarray(rgb), M, (W, H), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    inst = cv2.warpAffine(np.ascontiguousarray(inst), M, (W, H), flags=cv2.INTER_NEAREST, borderValue=0)
    img = rgb.astype(np.float32)
    gain = 1 + rng.uniform(-aug.color, aug.color)
    bias = rng.uniform(-aug.color, aug.color) * 60
    tint = 1 + rng.uniform(-0.05, 0.05, 3)
    img = np.clip((img - 128) * gain + 128 + bias, 0, 255) * tint
    return np.clip(img, 0, 255).astype(np.uint8), inst


class SegmentationDataset:
    """torch-style dataset: sample j -> (image float tensor (3, H, W), target dict)."""

    def __init__(self, index: FrameIndex, augment_cfg: Augment | None = None, seed: int = 0, min_pixels: int = 20):
        self.index = index
        self.aug = augment_cfg
        self.seed = seed
        self.min_pixels = min_pixels
        self.epoch = 0

    def __len__(self) -> int:
        return len(self.index)

    def __getitem__(self, j: int):
        import torch

        rgb, inst, class_of = self.index.load(j)
        if self.aug is not None:
            rng = np.random.default_rng([self.seed, self.epoch, j])
            rgb, inst = augment(rgb, inst, rng, self.aug)
        boxes, labels, masks = targets_from_instances(inst, class_of, self.min_pixels)
        img = torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1).float().div_(255)
        target = {
            "boxes": torch.from_numpy(boxes).reshape(-1, 4),
            "labels": torch.from_numpy(labels),
            "masks": torch.from_numpy(masks),
        }
        return img, target
