"""The label image and detections made from a Mask R-CNN output (perception/segmentation/infer.py)."""

import numpy as np
import torch

from perception.segmentation.infer import to_labels

H, W = 60, 80


def _output(dets, prob=None):
    """A torchvision-style output dict from [(score, class, (x0, y0, x1, y1) of a box mask)], each
    mask of probability 0.9 inside its box (or prob[i])."""
    masks = torch.zeros((len(dets), 1, H, W))
    for i, (_, _, (x0, y0, x1, y1)) in enumerate(dets):
        masks[i, 0, y0:y1, x0:x1] = 0.9 if prob is None else prob[i]
    return {
        "scores": torch.tensor([d[0] for d in dets]),
        "labels": torch.tensor([d[1] for d in dets]),
        "boxes": torch.tensor([d[2] for d in dets], dtype=torch.float32),
        "masks": masks,
    }


def test_a_duplicate_under_another_class_is_dropped_and_neighbours_are_kept():
    out = _output(
        [
            (0.9, 2, (10, 10, 30, 30)),  # a tank
            (0.7, 7, (12, 11, 31, 30)),  # the same vehicle again, as an MRAP (IoU ~0.85)
            (0.8, 8, (28, 12, 48, 32)),  # a truck beside it, overlapping a little (IoU ~0.06)
            (0.3, 1, (60, 40, 70, 50)),  # below the score threshold
        ]
    )
    labels, dets = to_labels(out, (H, W), overlap_iou=0.3)
    assert [(d["id"], d["class_id"]) for d in dets] == [(1, 2), (2, 8)]
    assert set(np.unique(labels).tolist()) == {0, 1, 2}
    assert (labels == 1).sum() == 400  # the most confident is painted whole
    # without the suppression the duplicate keeps the sliver the tank does not cover
    labels, dets = to_labels(out, (H, W), overlap_iou=1.0)
    assert [d["class_id"] for d in dets] == [2, 8, 7]
    assert 0 < (labels == 3).sum() < 40


def test_masks_whose_boxes_do_not_meet_are_never_compared():
    out = _output([(0.9, 2, (0, 0, 20, 20)), (0.8, 2, (50, 30, 80, 60))])
    labels, dets = to_labels(out, (H, W), overlap_iou=0.0)  # even a zero threshold keeps them
    assert [d["id"] for d in dets] == [1, 2]


def test_scores_are_ranked_by_mask_quality_too():
    # the higher class score has the vaguer mask (0.55 against 0.95): rescored, 0.9 * 0.55 = 0.495
    # falls below 0.7 * 0.95 = 0.665, and it is the duplicate that goes
    out = _output([(0.9, 2, (10, 10, 30, 30)), (0.7, 7, (12, 11, 31, 30))], prob=[0.55, 0.95])
    labels, dets = to_labels(out, (H, W), overlap_iou=0.3)
    assert [(d["id"], d["class_id"]) for d in dets] == [(1, 7)]
    assert abs(dets[0]["score"] - 0.7 * 0.95) < 1e-6
    # the class score alone: as before
    labels, dets = to_labels(out, (H, W), overlap_iou=0.3, rescore=False)
    assert [(d["id"], d["class_id"], round(d["score"], 6)) for d in dets] == [(1, 2, 0.9)]
    # the class score decides what is kept: 0.45 goes however good its mask, 0.6 stays at 0.6 * 0.6
    out = _output([(0.45, 2, (10, 10, 30, 30)), (0.6, 8, (50, 30, 70, 50))], prob=[0.99, 0.6])
    labels, dets = to_labels(out, (H, W))
    assert [d["class_id"] for d in dets] == [8]
    assert abs(dets[0]["score"] - 0.36) < 1e-6


def test_the_type_classifier_retypes_rescores_and_reranks_before_painting():
    # two overlapping vehicles; the classifier doubts the first (p 0.5) and is sure of the second
    out = _output([(0.9, 2, (10, 10, 30, 30)), (0.8, 8, (25, 10, 45, 30))])
    seen = {}

    def retype(masks):
        seen.update({k: int(m.sum()) for k, m in masks.items()})
        return {0: (7, 0.5), 1: (8, 1.0)}

    labels, dets = to_labels(out, (H, W), retype=retype)
    assert seen == {0: 400, 1: 400}  # it sees each whole mask, before painting
    # 0.9 * 0.9 * 0.5 = 0.405 now ranks below 0.8 * 0.9 = 0.72: tag 1 is the truck, painted last
    assert [(d["id"], d["class_id"]) for d in dets] == [(1, 8), (2, 7)]
    assert abs(dets[0]["score"] - 0.72) < 1e-6 and abs(dets[1]["score"] - 0.405) < 1e-6
    assert (labels == 1).sum() == 400 and (labels == 2).sum() == 300
    # without its probability in the score, the order stays the detector's
    labels, dets = to_labels(out, (H, W), retype=retype, type_rescore=False)
    assert [(d["id"], d["class_id"]) for d in dets] == [(1, 7), (2, 8)]


def _arrays(dets, prob=0.8):
    """merge_mirrored's numpy form of [(score, class, box)], box masks of probability ``prob``."""
    out = _output(dets, prob=[prob] * len(dets))
    return {
        "scores": out["scores"].numpy().astype(np.float64),
        "boxes": out["boxes"].numpy(),
        "labels": out["labels"].numpy(),
        "masks": out["masks"][:, 0].numpy(),
    }


def test_mirrored_detections_are_paired_by_class_and_mask_and_averaged():
    from perception.segmentation.infer import merge_mirrored

    a = _arrays([(0.9, 2, (10, 10, 30, 30)), (0.6, 8, (50, 30, 70, 50))], prob=0.8)
    # the tank again (IoU ~0.82), the truck's place under another class, and a jeep only here
    b = _arrays([(0.7, 2, (11, 10, 31, 30)), (0.8, 7, (50, 30, 70, 50)), (0.5, 6, (0, 40, 10, 55))], prob=0.6)
    m = merge_mirrored(a, b, match_iou=0.5, solo=0.5)
    assert m["labels"].tolist() == [2, 8, 7, 6]
    np.testing.assert_allclose(m["scores"], [0.8, 0.3, 0.4, 0.25])
    np.testing.assert_allclose(m["boxes"][0], [10.5, 10, 30.5, 30])
    np.testing.assert_allclose(m["masks"][0, 15, 20], 0.7)  # inside both
    np.testing.assert_allclose(m["masks"][0, 15, 10], 0.4)  # inside the first alone
    np.testing.assert_allclose(m["masks"][1], a["masks"][1])  # unpaired: its own mask
    assert m["masks"].shape == (4, H, W)
    kept = merge_mirrored(a, b, match_iou=0.5, solo=0.5, min_score=0.35)
    assert kept["labels"].tolist() == [2, 7]
    np.testing.assert_array_equal(kept["masks"][1], b["masks"][1])
    # nothing on either side
    empty = merge_mirrored(_arrays([]), _arrays([]))
    assert empty["masks"].shape == (0, H, W) and len(empty["scores"]) == 0


class _BrightBlob(torch.nn.Module):
    """A stand-in detector: one tank where the frame is bright, its mask those pixels (0.9), its
    box their bounds, and a score that is higher where the blob lies further left."""

    def __init__(self):
        super().__init__()
        self.w = torch.nn.Parameter(torch.zeros(1))

    def forward(self, images):
        return [self._one(x) for x in images]

    @staticmethod
    def _one(x):
        m = x.mean(0) > 0.5
        ys, xs = torch.nonzero(m, as_tuple=True)
        box = torch.tensor([[xs.min(), ys.min(), xs.max() + 1, ys.max() + 1]], dtype=torch.float32)
        score = 1.0 - 0.5 * float(box[0, 0] + box[0, 2]) / (2 * x.shape[2])
        return {
            "scores": torch.tensor([score]),
            "labels": torch.tensor([2]),
            "boxes": box,
            "masks": (m.float() * 0.9)[None, None],
        }


def test_the_mirrored_pass_is_mapped_back_onto_the_frame():
    from perception.segmentation.infer import Segmenter

    rgb = np.zeros((H, W, 3), np.uint8)
    rgb[10:25, 5:30] = 255
    one = Segmenter(model=_BrightBlob(), typer=None, refiner=None, mirror=False, score_thresh=0.1)
    two = Segmenter(model=_BrightBlob(), typer=None, refiner=None, mirror=True, score_thresh=0.1)
    l1, d1 = one(rgb)
    l2, d2 = two(rgb)
    np.testing.assert_array_equal(l1, l2)  # the same pixels, not their mirror image
    assert len(d2) == 1 and d2[0]["box_xyxy"] == [5.0, 10.0, 30.0, 25.0]
    s_frame = 1.0 - 0.5 * 35 / 160
    s_mirror = 1.0 - 0.5 * (50 + 75) / 160
    assert abs(d2[0]["score"] - 0.9 * (s_frame + s_mirror) / 2) < 1e-6
    assert abs(d1[0]["score"] - 0.9 * s_frame) < 1e-6
    assert two.info["mirror"] is True and one.info["mirror"] is False
