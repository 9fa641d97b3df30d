"""Known-answer tests of eval/metrics: instance segmentation (matching, IoU, COCO mAP), dense flow
and depth scores, agent trajectory scores (ATE / RPE, cross-checked against evo) and target
tracking scores. Every fixture is built here in code (no rendering, no files)."""

from __future__ import annotations

import numpy as np
import pytest

from eval.metrics import dense, segmentation, targets, trajectory
from eval.metrics.segmentation import FramePrediction
from sim.format import CLASSES, OBJECTS_COLUMNS, TARGET_COLUMNS
from sim.geometry import inv_T, make_T, rpy_to_rot, so3_exp
from sim.groundtruth import coco_annotations

RNG_SEED = 20240612
H, W = 120, 160


def _rng() -> np.random.Generator:
    return np.random.default_rng(RNG_SEED)


# =========================================================================== segmentation
def _rect(img: np.ndarray, tag: int, y0: int, x0: int, h: int, w: int) -> None:
    img[y0 : y0 + h, x0 : x0 + w] = tag


def _ellipse(img: np.ndarray, tag: int, cy: float, cx: float, ry: float, rx: float) -> None:
    yy, xx = np.ogrid[: img.shape[0], : img.shape[1]]
    img[((yy - cy) / ry) ** 2 + ((xx - cx) / rx) ** 2 <= 1.0] = tag


#: GT instance id -> class id (1-8) of the hand-made scenes
CLASS_OF = {1: 2, 2: 1, 3: 5, 4: 8, 5: 2}


def _gt_frames() -> list[tuple[int, np.ndarray]]:
    """3 frames of 120 x 160 with 3-4 rectangles / ellipses of >= 100 px each, moving a little."""
    frames = []
    for i in range(3):
        img = np.zeros((H, W), np.uint16)
        _rect(img, 1, 10 + 2 * i, 10 + 3 * i, 20, 30)  # 600 px tank
        _ellipse(img, 2, 70, 40 + 2 * i, 12, 18)  # transport vehicle
        _rect(img, 3, 15, 100 - i, 10, 12)  # 120 px uav
        if i != 1:
            _ellipse(img, 4, 85 - i, 120, 14, 9)  # truck, absent in frame 1
        frames.append((i, img))
    return frames


def _pred_from_gt(frames, classes=None) -> dict[int, FramePrediction]:
    """Predictions equal to the GT; tags are the GT ids + 10 (tags need not equal GT ids)."""
    classes = CLASS_OF if classes is None else classes
    out = {}
    for i, img in frames:
        lab = np.where(img > 0, img + 10, 0).astype(np.uint16)
        ids = [int(t) for t in np.unique(img[img > 0])]
        out[i] = FramePrediction(lab, {g + 10: classes[g] for g in ids}, {g + 10: 0.9 for g in ids})
    return out


def _coco_gt(frames) -> dict:
    anns = []
    for i, img in frames:
        anns += coco_annotations(img, i, CLASS_OF, start_id=len(anns) + 1)
    return {
        "images": [{"id": i, "width": img.shape[1], "height": img.shape[0]} for i, img in frames],
        "annotations": anns,
        "categories": [{"id": c, "name": n} for c, n in CLASSES.items()],
    }


def _one(gt: np.ndarray, pred: np.ndarray, classes: dict[int, int], class_of: dict[int, int], **kw) -> dict:
    return segmentation.segmentation_scores([(0, gt)], {0: FramePrediction(pred, classes)}, class_of, **kw)


class TestSegmentation:
    def test_ground_truth_as_prediction_scores_perfect(self):
        frames = _gt_frames()
        for _, img in frames:
            assert all(c >= 100 for c in np.unique(img[img > 0], return_counts=True)[1])
        s = segmentation.segmentation_scores(frames, _pred_from_gt(frames), CLASS_OF)
        assert s["class_accuracy"] == 1.0
        assert s["miou"] == 1.0
        assert s["iou_min"] == 1.0
        assert s["iou_max"] == 1.0
        assert s["recall"] == 1.0
        assert s["precision"] == 1.0
        assert s["matched"] == s["gt_instances"] == s["predicted_instances"] == 11
        assert s["ious"] == [1.0] * 11

    def test_ground_truth_as_prediction_coco_map_is_one(self):
        frames = _gt_frames()
        coco = _coco_gt(frames)
        assert len(coco["annotations"]) == 11
        m = segmentation.coco_map(coco, _pred_from_gt(frames))
        assert m["detections"] == 11
        for key in ("map", "map50", "bbox_map", "bbox_map50"):
            assert m[key] == pytest.approx(1.0, abs=1e-6), key

    def test_coco_map_leaves_the_ground_truth_dict_unchanged(self):
        import copy
        import json

        frames = _gt_frames()
        coco = _coco_gt(frames)
        before = copy.deepcopy(coco)
        segmentation.coco_map(coco, _pred_from_gt(frames))
        assert coco == before
        json.dumps(coco)

    def test_coco_map_twice_on_the_same_dict(self):
        frames = _gt_frames()
        coco = _coco_gt(frames)
        a = segmentation.coco_map(coco, _pred_from_gt(frames))
        b = segmentation.coco_map(coco, _pred_from_gt(frames))
        assert a == b and b["map"] == pytest.approx(1.0, abs=1e-6)

    def test_coco_map_wrong_class_scores_zero_for_that_category(self):
        frames = _gt_frames()
        wrong = dict(CLASS_OF)
        wrong[3] = 6  # every uav predicted as a jeep: uav AP 0, jeep AP 0 (FP only, no GT -> ignored)
        m = segmentation.coco_map(_coco_gt(frames), _pred_from_gt(frames, wrong))
        # categories with GT: 2 (tank), 1, 5 (uav), 8 -> mean AP over 4 of them with uav at 0
        assert m["map50"] == pytest.approx(0.75, abs=1e-6)

    def test_coco_map_without_detections_is_zero(self):
        frames = _gt_frames()
        coco = _coco_gt(frames)
        for preds in ({}, {0: FramePrediction(np.zeros((H, W), np.uint16), {})}):
            m = segmentation.coco_map(coco, preds)
            assert m == {"map": 0.0, "map50": 0.0, "bbox_map": 0.0, "bbox_map50": 0.0, "detections": 0}
        # tags whose class is declared but that have no pixel are not detections
        m = segmentation.coco_map(coco, {0: FramePrediction(np.zeros((H, W), np.uint16), {7: 2})})
        assert m["detections"] == 0 and m["map"] == 0.0

    def test_square_shifted_by_one_pixel(self):
        gt = np.zeros((40, 40), np.uint16)
        pred = np.zeros_like(gt)
        _rect(gt, 1, 10, 10, 10, 10)
        _rect(pred, 5, 10, 11, 10, 10)
        s = _one(gt, pred, {5: 2}, {1: 2})
        assert s["ious"] == [90 / 110]
        assert s["miou"] == pytest.approx(90 / 110, abs=1e-15)
        assert s["matched"] == 1 and s["class_accuracy"] == 1.0

    def test_half_of_the_classes_wrong(self):
        gt = np.zeros((60, 60), np.uint16)
        for k in range(4):
            _rect(gt, k + 1, 5 + 14 * k, 5, 10, 20)
        class_of = {1: 1, 2: 2, 3: 3, 4: 4}
        pred_classes = {1: 1, 2: 7, 3: 3, 4: 8}
        s = _one(gt, gt.copy(), pred_classes, class_of)
        assert s["matched"] == 4
        assert s["class_accuracy"] == 0.5
        assert s["miou"] == 1.0
        assert s["per_class"]["tank"]["class_accuracy"] == 0.0
        assert s["per_class"]["transport vehicle"]["class_accuracy"] == 1.0

    def test_iou_below_threshold_is_no_match(self):
        gt = np.zeros((40, 40), np.uint16)
        pred = np.zeros_like(gt)
        _rect(gt, 1, 10, 10, 10, 10)
        _rect(pred, 3, 10, 10, 4, 10)  # 40 px inside the 100 px GT: IoU 0.4
        np.testing.assert_allclose(segmentation.iou_matrix(gt, pred, [1], [3]), [[0.4]])
        s = _one(gt, pred, {3: 2}, {1: 2})
        assert s["matched"] == 0
        assert s["recall"] == 0.0 and s["precision"] == 0.0
        assert s["miou"] == 0.0 and s["ious"] == []
        # at exactly the threshold it matches
        s = _one(gt, pred, {3: 2}, {1: 2}, min_iou=0.4)
        assert s["matched"] == 1 and s["recall"] == 1.0

    def test_false_positive_lowers_precision(self):
        gt = np.zeros((60, 60), np.uint16)
        _rect(gt, 1, 5, 5, 10, 10)
        _rect(gt, 2, 30, 5, 10, 10)
        pred = gt.copy()
        _rect(pred, 9, 30, 40, 10, 10)  # nothing there in the GT
        s = _one(gt, pred, {1: 1, 2: 1, 9: 1}, {1: 1, 2: 1})
        assert s["matched"] == 2 and s["predicted_instances"] == 3
        assert s["precision"] == pytest.approx(2 / 3)
        assert s["recall"] == 1.0

    def test_unmatched_ground_truth_lowers_recall(self):
        gt = np.zeros((60, 60), np.uint16)
        _rect(gt, 1, 5, 5, 10, 10)
        _rect(gt, 2, 30, 5, 10, 10)
        _rect(gt, 3, 30, 40, 10, 10)
        pred = np.where(gt == 3, 0, gt).astype(np.uint16)
        s = _one(gt, pred, {1: 1, 2: 1}, {1: 1, 2: 1, 3: 1})
        assert s["gt_instances"] == 3 and s["matched"] == 2
        assert s["recall"] == pytest.approx(2 / 3)
        assert s["precision"] == 1.0
        assert s["per_class"]["transport vehicle"]["recall"] == pytest.approx(2 / 3)

    def test_missing_frame_prediction_counts_every_gt_as_missed(self):
        frames = _gt_frames()
        preds = _pred_from_gt(frames)
        del preds[1]
        s = segmentation.segmentation_scores(frames, preds, CLASS_OF)
        assert s["gt_instances"] == 11 and s["matched"] == 8
        assert s["recall"] == pytest.approx(8 / 11)
        assert s["precision"] == 1.0

    def test_iou_matrix_equals_brute_force(self):
        rng = _rng()
        for _ in range(5):
            gt = rng.integers(0, 7, size=(30, 40)).astype(np.uint16)
            pred = rng.integers(0, 9, size=(30, 40)).astype(np.uint16)
            pred[pred == 4] = 0  # a tag missing from the image
            gt_ids = [int(i) for i in np.unique(gt[gt > 0])]
            pred_ids = [int(i) for i in np.unique(pred[pred > 0])]
            M = segmentation.iou_matrix(gt, pred, gt_ids, pred_ids)
            B = np.array(
                [[((gt == g) & (pred == p)).sum() / ((gt == g) | (pred == p)).sum() for p in pred_ids] for g in gt_ids]
            )
            assert M.shape == (len(gt_ids), len(pred_ids))
            np.testing.assert_allclose(M, B, rtol=0, atol=1e-15)
            # a subset of ids, in another order
            sub_g, sub_p = gt_ids[::-2], pred_ids[1::2]
            np.testing.assert_allclose(
                segmentation.iou_matrix(gt, pred, sub_g, sub_p),
                B[np.ix_([gt_ids.index(g) for g in sub_g], [pred_ids.index(p) for p in sub_p])],
                atol=1e-15,
            )
        assert segmentation.iou_matrix(gt, pred, [], pred_ids).shape == (0, len(pred_ids))

    def test_small_gt_instances_are_ignored(self):
        gt = np.zeros((60, 60), np.uint16)
        _rect(gt, 1, 5, 5, 10, 10)  # 100 px
        _rect(gt, 2, 40, 40, 7, 7)  # 49 px < 50
        pred = np.where(gt == 1, 1, 0).astype(np.uint16)
        s = _one(gt, pred, {1: 3}, {1: 3, 2: 4})
        assert s["gt_instances"] == 1
        assert s["recall"] == 1.0 and s["precision"] == 1.0
        assert "helicopter" not in s["per_class"]
        # with a lower threshold the 49 px instance counts and is missed
        s = _one(gt, pred, {1: 3}, {1: 3, 2: 4}, min_gt_pixels=49)
        assert s["gt_instances"] == 2 and s["recall"] == 0.5
        assert s["per_class"]["helicopter"] == {"iou": None, "class_accuracy": None, "recall": 0.0,
                                                "gt_instances": 1}  # fmt: skip

    def test_per_class_groups_by_class_name(self):
        gt = np.zeros((80, 80), np.uint16)
        _rect(gt, 1, 5, 5, 10, 10)  # tank, exact
        _rect(gt, 2, 30, 5, 10, 10)  # tank, shifted by one
        _rect(gt, 3, 30, 40, 10, 10)  # uav, exact
        pred = np.zeros_like(gt)
        _rect(pred, 11, 5, 5, 10, 10)
        _rect(pred, 12, 31, 5, 10, 10)
        _rect(pred, 13, 30, 40, 10, 10)
        s = _one(gt, pred, {11: 2, 12: 2, 13: 5}, {1: 2, 2: 2, 3: 5})
        assert set(s["per_class"]) == {"tank", "uav"}
        assert s["per_class"]["tank"]["iou"] == pytest.approx((1 + 90 / 110) / 2, abs=1e-15)
        assert s["per_class"]["tank"]["gt_instances"] == 2
        assert s["per_class"]["tank"]["recall"] == 1.0
        assert s["per_class"]["uav"]["iou"] == 1.0
        assert s["miou"] == pytest.approx((2 + 90 / 110) / 3, abs=1e-15)
        assert s["iou_min"] == pytest.approx(90 / 110) and s["iou_max"] == 1.0

    def test_prediction_shape_mismatch_raises(self):
        gt = np.zeros((H, W), np.uint16)
        _rect(gt, 1, 5, 5, 10, 10)
        with pytest.raises(ValueError, match="frame 0"):
            segmentation.segmentation_scores([(0, gt)], {0: FramePrediction(gt.T.copy(), {1: 2})}, {1: 2})


# =========================================================================== dense
def _flow(h: int, w: int, u: float, v: float) -> np.ndarray:
    f = np.empty((h, w, 2), np.float32)
    f[..., 0], f[..., 1] = u, v
    return f


class TestFlowScore:
    def test_constant_error_on_zero_flow(self):
        gt = _flow(8, 10, 0, 0)
        valid = np.ones((8, 10), bool)
        s = dense.FlowScore()
        s.add(_flow(8, 10, 3, 4), gt, valid)
        r = s.result()
        assert r["epe_px"] == pytest.approx(5.0, abs=1e-12)
        assert r["fl_all"] == 1.0 and r["pixels"] == 80
        s = dense.FlowScore()
        s.add(_flow(8, 10, 1, 0), gt, valid)
        assert s.result()["epe_px"] == pytest.approx(1.0, abs=1e-12)
        assert s.result()["fl_all"] == 0.0

    def test_outlier_needs_five_percent_of_the_magnitude(self):
        valid = np.ones((4, 5), bool)
        # 10 px GT flow, 3.2 px error: > 3 px and > 0.5 px -> outlier
        s = dense.FlowScore()
        s.add(_flow(4, 5, 10 + 3.2, 0), _flow(4, 5, 10, 0), valid)
        assert s.result()["fl_all"] == 1.0
        assert s.result()["epe_px"] == pytest.approx(3.2, abs=1e-5)
        # 100 px GT flow, 3.2 px error: > 3 px but < 5 px -> not an outlier
        s = dense.FlowScore()
        s.add(_flow(4, 5, 0, 100 + 3.2), _flow(4, 5, 0, 100), valid)
        assert s.result()["fl_all"] == 0.0
        assert s.result()["epe_px"] == pytest.approx(3.2, abs=1e-4)
        # 100 px GT flow, 6 px error: outlier
        s = dense.FlowScore()
        s.add(_flow(4, 5, 60, 80 + 6), _flow(4, 5, 60, 80), valid)
        assert s.result()["fl_all"] == 1.0

    def test_invalid_pixels_are_ignored(self):
        gt = _flow(6, 6, 2, 2)
        pred = gt.copy()
        valid = np.zeros((6, 6), bool)
        valid[:, :3] = True
        pred[:, 3:] = 1e6  # garbage where the GT is invalid
        pred[:, :3, 0] += 1.0  # 1 px error where it is valid
        s = dense.FlowScore()
        s.add(pred, gt, valid)
        r = s.result()
        assert r["pixels"] == 18
        assert r["epe_px"] == pytest.approx(1.0, abs=1e-6) and r["fl_all"] == 0.0

    def test_nan_prediction_counts_as_zero_flow(self):
        gt = _flow(5, 5, 3, 4)
        pred = gt.copy()
        pred[0] = np.nan  # 5 pixels: error 5 each
        pred[1, :, 0] = np.inf  # 5 pixels: u taken as 0 -> error 3
        s = dense.FlowScore()
        s.add(pred, gt, np.ones((5, 5), bool))
        r = s.result()
        assert r["epe_px"] == pytest.approx((5 * 5 + 5 * 3) / 25, abs=1e-6)
        assert r["fl_all"] == pytest.approx(5 / 25)  # error 3 is not > 3

    def test_pixel_weighted_over_frames(self):
        s = dense.FlowScore()
        v1 = np.zeros((10, 10), bool)
        v1[:1] = True  # 10 valid pixels, error 1
        s.add(_flow(10, 10, 1, 0), _flow(10, 10, 0, 0), v1)
        v2 = np.zeros((10, 10), bool)
        v2[:3] = True  # 30 valid pixels, error 5 (outliers)
        s.add(_flow(10, 10, 0, 5), _flow(10, 10, 0, 0), v2)
        r = s.result()
        assert r["pixels"] == 40
        assert r["epe_px"] == pytest.approx((10 * 1 + 30 * 5) / 40, abs=1e-12)  # not the frame mean 3
        assert r["fl_all"] == pytest.approx(30 / 40)

    def test_empty_and_shape_mismatch(self):
        s = dense.FlowScore()
        assert s.result() == {"epe_px": None, "fl_all": None, "pixels": 0}
        s.add(_flow(3, 3, 1, 1), _flow(3, 3, 0, 0), np.zeros((3, 3), bool))
        assert s.result()["pixels"] == 0
        with pytest.raises(ValueError):
            s.add(_flow(3, 4, 0, 0), _flow(4, 3, 0, 0), np.ones((4, 3), bool))


class TestDepthScore:
    def _gt(self) -> np.ndarray:
        return np.linspace(1.0, 50.0, 100).reshape(10, 10)

    def test_ten_percent_too_far(self):
        g = self._gt()
        s = dense.DepthScore()
        s.add(1.1 * g, g)
        r = s.result()
        assert r["abs_rel"] == pytest.approx(0.1, abs=1e-12)
        assert r["within_5pct"] == 0.0
        assert r["rmse_m"] == pytest.approx(0.1 * np.sqrt(np.mean(g**2)), rel=1e-12)
        assert r["coverage"] == 1.0

    def test_within_five_percent(self):
        g = self._gt()
        d = 1.1 * g
        d[:5] = 0.97 * g[:5]
        s = dense.DepthScore()
        s.add(d, g)
        r = s.result()
        assert r["within_5pct"] == 0.5
        assert r["abs_rel"] == pytest.approx((0.03 + 0.1) / 2, abs=1e-12)

    def test_unknown_and_far_ground_truth_is_ignored(self):
        g = self._gt()
        d = 1.1 * g
        g = g.copy()
        g[0] = 0.0  # unknown
        g[1] = 250.0  # beyond max_m = 200
        d[0] = d[1] = 1e3  # garbage there
        s = dense.DepthScore(max_m=200.0)
        s.add(d, g)
        r = s.result()
        kept = g[2:]
        assert r["abs_rel"] == pytest.approx(0.1, abs=1e-12)
        assert r["rmse_m"] == pytest.approx(0.1 * np.sqrt(np.mean(kept**2)), rel=1e-12)
        assert r["coverage"] == 1.0  # ignored GT pixels are not in the coverage either

    def test_coverage_is_share_of_gt_pixels_with_an_estimate(self):
        g = self._gt()
        d = g.copy()
        d[0] = 0.0
        d[1, :5] = np.nan
        d[2, :5] = np.inf
        d[3, :5] = -1.0
        s = dense.DepthScore()
        s.add(d, g)
        r = s.result()
        assert r["coverage"] == pytest.approx(75 / 100)
        assert r["abs_rel"] == 0.0 and r["rmse_m"] == 0.0 and r["within_5pct"] == 1.0
        # pixel-weighted across frames
        s.add(np.zeros_like(g), g)
        assert s.result()["coverage"] == pytest.approx(75 / 200)

    def test_empty(self):
        s = dense.DepthScore()
        s.add(np.zeros((3, 3)), np.ones((3, 3)))
        assert s.result() == {"abs_rel": None, "rmse_m": None, "within_5pct": None, "coverage": 0.0}
        with pytest.raises(ValueError):
            s.add(np.zeros((3, 4)), np.zeros((4, 3)))


# =========================================================================== trajectory
def _random_rigid(rng: np.random.Generator, scale: float = 10.0) -> np.ndarray:
    return make_T(so3_exp(rng.normal(size=3)), rng.uniform(-scale, scale, 3))


def _curve(n: int = 100, dt_ns: int = 50_000_000) -> tuple[np.ndarray, np.ndarray]:
    """Timestamps and T_world_body of a smooth 3D curve (a wobbly helix), heading along it."""
    s = np.linspace(0.0, 2.5 * np.pi, n)
    p = np.stack([8 * np.cos(s), 5 * np.sin(s) + 0.3 * s**2, 0.5 * s + np.sin(3 * s)], 1)
    yaw = np.arctan2(np.gradient(p[:, 1]), np.gradient(p[:, 0]))
    R = rpy_to_rot(0.1 * np.sin(2 * s), 0.05 * np.cos(s), yaw)
    return np.arange(n, dtype=np.int64) * dt_ns + 1_000_000_000, make_T(R, p)


def _circle(n: int = 60, radius: float = 10.0) -> np.ndarray:
    """Poses with constant step length on a circle, heading along the tangent."""
    a = np.linspace(0.0, 1.5 * np.pi, n)
    p = np.stack([radius * np.cos(a), radius * np.sin(a), np.zeros(n)], 1)
    return make_T(rpy_to_rot(np.zeros(n), np.zeros(n), a + np.pi / 2), p)


class TestTrajectory:
    def test_umeyama_recovers_rigid_transform(self):
        rng = _rng()
        src = rng.normal(size=(50, 3)) * 5
        T = _random_rigid(rng)
        dst = src @ T[:3, :3].T + T[:3, 3]
        R, t = trajectory.umeyama(src, dst)
        np.testing.assert_allclose(R, T[:3, :3], atol=1e-9)
        np.testing.assert_allclose(t, T[:3, 3], atol=1e-9)
        assert np.linalg.det(R) == pytest.approx(1.0)
        # three points are enough
        R, t = trajectory.umeyama(src[:3], dst[:3])
        np.testing.assert_allclose(R, T[:3, :3], atol=1e-9)
        np.testing.assert_allclose(t, T[:3, 3], atol=1e-9)

    def test_umeyama_never_returns_a_reflection(self):
        rng = _rng()
        src = rng.normal(size=(20, 3))
        dst = src * np.array([1.0, 1.0, -1.0])  # a mirror image
        R, _ = trajectory.umeyama(src, dst)
        assert np.linalg.det(R) == pytest.approx(1.0)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)

    def test_umeyama_needs_three_points(self):
        with pytest.raises(ValueError):
            trajectory.umeyama(np.zeros((2, 3)), np.zeros((2, 3)))

    def test_ate_identical_is_zero(self):
        _, T = _curve()
        a = trajectory.ate(T, T.copy())
        assert a["ate_rmse_m"] == pytest.approx(0.0, abs=1e-12)
        assert a["ate_max_m"] == pytest.approx(0.0, abs=1e-12)
        np.testing.assert_allclose(a["T_gt_est"], np.eye(4), atol=1e-12)

    def test_ate_of_rigidly_transformed_copy(self):
        rng = _rng()
        _, T_gt = _curve()
        B = _random_rigid(rng, 100.0)
        T_est = B @ T_gt  # the estimate's world is B of the GT's
        a = trajectory.ate(T_gt, T_est)
        assert a["ate_rmse_m"] < 1e-9
        assert a["ate_max_m"] < 1e-9
        np.testing.assert_allclose(a["T_gt_est"], inv_T(B), atol=1e-9)
        assert a["errors_m"].shape == (len(T_gt),)

    def test_pose_alignment_pins_the_roll_of_a_straight_path(self):
        """Collinear positions leave the rotation about the line free; the orientations pin it."""
        rng = _rng()
        n = 40
        x = np.linspace(0.0, 20.0, n)
        T_gt = make_T(np.broadcast_to(np.eye(3), (n, 3, 3)), np.stack([x, np.zeros(n), np.zeros(n)], 1))
        B = make_T(rpy_to_rot(np.array(0.03), np.array(0.0), np.array(0.2)), np.array([5.0, -3.0, 1.0]))
        T_est = B @ T_gt
        T_est[:, :3, 3] += rng.normal(scale=0.02, size=(n, 3))  # noisy positions, exact orientations
        A = trajectory.pose_alignment(T_gt, T_est)
        target_est = B @ np.array([30.0, 60.0, 2.0, 1.0])  # a target 60 m to the side
        assert np.linalg.norm((A @ target_est)[:3] - [30.0, 60.0, 2.0]) < 0.1
        np.testing.assert_allclose(A[:3, :3], inv_T(B)[:3, :3], atol=2e-3)
        a = trajectory.ate(T_gt, T_est)  # positions only: the roll about x is left to the noise
        assert np.linalg.norm((a["T_gt_est"] @ target_est)[:3] - [30.0, 60.0, 2.0]) > 0.1

    def test_ate_of_alternating_offsets_is_the_offset(self):
        d, n = 0.3, 100
        y = np.arange(n, dtype=float)
        # +d, -d, -d, +d, ...: zero mean and uncorrelated with y, so no rotation or shift of the
        # estimate brings it closer to the line (a plain +-+- pattern correlates with y and lets
        # a tiny rotation reduce the error)
        sign = np.tile([1.0, -1.0, -1.0, 1.0], n // 4)
        T_gt = make_T(np.broadcast_to(np.eye(3), (n, 3, 3)), np.stack([np.zeros(n), y, np.zeros(n)], 1))
        T_est = make_T(np.broadcast_to(np.eye(3), (n, 3, 3)), np.stack([d * sign, y, np.zeros(n)], 1))
        a = trajectory.ate(T_gt, T_est)
        assert a["ate_rmse_m"] == pytest.approx(d, abs=1e-9)
        assert a["ate_mean_m"] == pytest.approx(d, abs=1e-9)
        assert a["ate_median_m"] == pytest.approx(d, abs=1e-9)
        assert a["ate_max_m"] == pytest.approx(d, abs=1e-9)

    def test_ate_matches_evo_ape(self):
        from evo.core import metrics
        from evo.core.trajectory import PoseTrajectory3D

        rng = _rng()
        t_ns, T_gt = _curve(100)
        T_est = T_gt.copy()
        T_est[:, :3, 3] += rng.normal(0.0, 0.2, (len(T_gt), 3))
        T_est = _random_rigid(rng, 50.0) @ T_est
        ours = trajectory.ate(T_gt, T_est)["ate_rmse_m"]

        t_s = t_ns * 1e-9
        ref = PoseTrajectory3D(poses_se3=list(T_gt), timestamps=t_s)
        est = PoseTrajectory3D(poses_se3=list(T_est), timestamps=t_s)
        est.align(ref, correct_scale=False)
        ape = metrics.APE(metrics.PoseRelation.translation_part)
        ape.process_data((ref, est))
        theirs = ape.get_statistic(metrics.StatisticsType.rmse)
        assert ours > 0.1
        assert ours == pytest.approx(theirs, rel=1e-9)

    def test_rpe_identical_is_zero(self):
        _, T = _curve()
        r = trajectory.rpe(T, T.copy())
        assert r["rpe_trans_m_per_frame"] == pytest.approx(0.0, abs=1e-12)
        assert r["rpe_rot_deg_per_frame"] == pytest.approx(0.0, abs=1e-6)
        assert r["rpe_trans_m_per_m"] == pytest.approx(0.0, abs=1e-12)

    def test_rpe_of_constant_forward_drift(self):
        rng = _rng()
        T_gt = _circle()
        step = np.linalg.norm(np.diff(T_gt[:, :3, 3], axis=0), axis=1)
        np.testing.assert_allclose(step, step[0], rtol=1e-12)  # constant GT step length
        extra = make_T(np.eye(3), [0.1, 0.0, 0.0])  # 0.1 m forward in the body frame, each step
        T_est = [T_gt[0]]
        for k in range(len(T_gt) - 1):
            T_est.append(T_est[-1] @ inv_T(T_gt[k]) @ T_gt[k + 1] @ extra)
        T_est = _random_rigid(rng) @ np.array(T_est)  # RPE does not care about the world frame
        r = trajectory.rpe(T_gt, T_est)
        assert r["rpe_trans_m_per_frame"] == pytest.approx(0.1, abs=1e-9)
        assert r["rpe_rot_deg_per_frame"] == pytest.approx(0.0, abs=1e-5)
        assert r["rpe_trans_m_per_m"] == pytest.approx(0.1 / step[0], rel=1e-9)

    def test_rpe_too_short(self):
        T = _circle(3)
        assert trajectory.rpe(T[:1], T[:1]) == {"rpe_trans_m_per_frame": None, "rpe_rot_deg_per_frame": None,
                                                "rpe_trans_m_per_m": None}  # fmt: skip
        assert trajectory.rpe(T, T, delta=3)["rpe_trans_m_per_frame"] is None

    def test_associate_within_max_dt(self):
        t_gt = np.arange(10, dtype=np.int64) * 100_000_000
        t_est = np.array([-500_000, 100_000_000 + 999_999, 250_000_000, 300_000_000 - 1_000_000,
                          500_000_000 + 1_000_001, 900_000_000 + 20, 2_000_000_000], np.int64)  # fmt: skip
        ig, ie = trajectory.associate(t_gt, t_est)
        np.testing.assert_array_equal(ig, [0, 1, 3, 9])
        np.testing.assert_array_equal(ie, [0, 1, 3, 5])
        ig, ie = trajectory.associate(t_gt, t_est, max_dt_ns=50_000_000)
        np.testing.assert_array_equal(ig, [0, 1, 2, 3, 5, 9])
        np.testing.assert_array_equal(ie, [0, 1, 2, 3, 4, 5])
        # exact timestamps match one to one
        ig, ie = trajectory.associate(t_gt, t_gt[2:7].copy())
        np.testing.assert_array_equal(ig, [2, 3, 4, 5, 6])
        np.testing.assert_array_equal(ie, [0, 1, 2, 3, 4])

    def test_agent_scores_counts_lost_frames(self):
        t_ns, T_gt = _curve(40)
        keep = np.ones(40, bool)
        keep[[5, 6, 20, 39, 0]] = False
        t_est, T_est = t_ns[keep], T_gt[keep]
        s = trajectory.agent_scores(t_ns, T_gt, t_est, T_est)
        assert s["frames_lost"] == 5 and s["frames_scored"] == 35
        assert s["ate_rmse_m"] == pytest.approx(0.0, abs=1e-9)
        assert s["rpe_trans_m_per_frame"] == pytest.approx(0.0, abs=1e-9)
        assert s["path_length_m"] == pytest.approx(trajectory.path_length(T_gt))
        np.testing.assert_array_equal(s["t_ns"], t_est)
        # frames the estimator flagged lost stay in the ATE but count as lost
        lost = np.zeros(len(t_est), bool)
        lost[[1, 2]] = True
        s = trajectory.agent_scores(t_ns, T_gt, t_est, T_est, lost)
        assert s["frames_lost"] == 7 and s["frames_scored"] == 35

    def test_agent_scores_measure_the_cameras_rotation_error_after_alignment(self):
        """A whole-trajectory rotation is aligned away; one frame turned by 1 deg stays 1 deg off."""
        t_ns, T_gt = _curve(41)
        B = _random_rigid(_rng(), 50.0)
        T_est = B @ T_gt
        s = trajectory.agent_scores(t_ns, T_gt, t_ns, T_est)
        assert s["rot_error_median_deg"] < 1e-6 and s["rot_error_max_deg"] < 1e-6
        T_est[20, :3, :3] = T_est[20, :3, :3] @ rpy_to_rot(np.array(0.0), np.array(0.0), np.radians(1.0))
        s = trajectory.agent_scores(t_ns, T_gt, t_ns, T_est)
        assert s["rot_error_median_deg"] < 0.05 and s["rot_error_max_deg"] == pytest.approx(1.0, abs=0.05)

    def test_agent_scores_needs_three_matched_timestamps(self):
        t_ns, T_gt = _curve(20)
        with pytest.raises(ValueError):
            trajectory.agent_scores(t_ns, T_gt, t_ns[:2], T_gt[:2])
        with pytest.raises(ValueError):  # a run of another sequence: no time in common
            trajectory.agent_scores(t_ns, T_gt, t_ns + 10**12, T_gt)
        s = trajectory.agent_scores(t_ns, T_gt, t_ns[:3], T_gt[:3])
        assert s["frames_scored"] == 3 and s["frames_lost"] == 17

    def test_path_length(self):
        p = np.array([[0, 0, 0], [3, 4, 0], [3, 4, 12], [3, 4, 12], [0, 0, 12]], float)
        T = make_T(np.broadcast_to(np.eye(3), (len(p), 3, 3)), p)
        assert trajectory.path_length(T) == pytest.approx(5 + 12 + 0 + 5)
        assert trajectory.path_length(T[:1]) == 0.0


# =========================================================================== targets
N_FRAMES = 20
DT_S = 0.1


def _gt_objects() -> dict[str, np.ndarray]:
    """objects.csv columns: 3 targets over 20 frames; 1 static, 2 and 3 moving linearly, far apart."""
    specs = {  # instance id: (class id, start position, velocity)
        1: (2, [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]),
        2: (1, [20.0, 0.0, 0.0], [3.0, 0.0, 0.0]),
        3: (8, [0.0, 30.0, 1.0], [0.0, -2.0, 0.5]),
    }
    rows = []
    for f in range(N_FRAMES):
        for iid, (cls, p0, v) in specs.items():
            p = np.asarray(p0) + np.asarray(v) * f * DT_S
            moving = int(np.any(np.asarray(v) != 0))
            rows.append([f, f * int(DT_S * 1e9), iid, cls, *p, 0.0, 0.0, 0.0, 1.0, *v, moving, 400 + iid])
    a = np.array(rows, dtype=float)
    ints = {"frame", "t_ns", "instance_id", "class_id", "moving", "pixels"}
    return {c: a[:, k].astype(np.int64 if c in ints else float) for k, c in enumerate(OBJECTS_COLUMNS)}


def _est_from_gt(gt: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    est = {c: gt[c].copy() for c in TARGET_COLUMNS if c != "track_id"}
    est["track_id"] = gt["instance_id"] + 100
    return {c: est[c] for c in TARGET_COLUMNS}


def _select(cols: dict[str, np.ndarray], keep: np.ndarray) -> dict[str, np.ndarray]:
    return {c: v[keep] for c, v in cols.items()}


class TestTargets:
    def test_estimates_equal_to_gt(self):
        gt = _gt_objects()
        s = targets.target_scores(gt, _est_from_gt(gt))
        assert s["rmse_m"] == 0.0
        assert s["velocity_rmse_mps"] == 0.0
        assert s["moving_accuracy"] == 1.0
        assert s["mota"] == 1.0 and s["idf1"] == 1.0
        assert s["id_switches"] == 0 and s["false_positives"] == 0 and s["misses"] == 0
        assert s["gt_observations"] == 3 * N_FRAMES
        assert [(t["track_id"], t["gt_instance"], t["rows"]) for t in s["tracks"]] == [
            (101, 1, N_FRAMES),
            (102, 2, N_FRAMES),
            (103, 3, N_FRAMES),
        ]
        assert s["tracks"][0]["length_m"] == 0.0
        assert s["tracks"][1]["length_m"] == pytest.approx(3.0 * DT_S * (N_FRAMES - 1))

    def test_rigidly_transformed_estimates_with_alignment(self):
        gt = _gt_objects()
        est = _est_from_gt(gt)
        A = _random_rigid(_rng(), 30.0)  # T_gt_est
        Ai = inv_T(A)
        p = np.stack([est["x"], est["y"], est["z"]], 1) @ Ai[:3, :3].T + Ai[:3, 3]
        v = np.stack([est["vx"], est["vy"], est["vz"]], 1) @ Ai[:3, :3].T
        est["x"], est["y"], est["z"] = p.T.copy()
        est["vx"], est["vy"], est["vz"] = v.T.copy()
        s = targets.target_scores(gt, est, T_gt_est=A)
        assert s["rmse_m"] == pytest.approx(0.0, abs=1e-9)
        assert s["velocity_rmse_mps"] == pytest.approx(0.0, abs=1e-9)
        assert s["mota"] == 1.0 and s["idf1"] == 1.0 and s["id_switches"] == 0
        # without the alignment nothing is within the gate
        s = targets.target_scores(gt, est)
        assert s["misses"] == 3 * N_FRAMES and s["false_positives"] == 3 * N_FRAMES

    def test_swapped_tracks_cost_identity(self):
        gt = _gt_objects()
        est = _est_from_gt(gt)
        half = est["frame"] >= N_FRAMES // 2
        tr = est["track_id"].copy()
        est["track_id"][half & (tr == 102)] = 103
        est["track_id"][half & (tr == 103)] = 102
        s = targets.target_scores(gt, est)
        assert s["id_switches"] >= 1
        assert s["idf1"] < 1.0
        assert s["mota"] < 1.0
        assert s["misses"] == 0 and s["false_positives"] == 0
        # each swapped track is scored against one instance only, so half its rows are far off
        by_track = {t["track_id"]: t for t in s["tracks"]}
        assert by_track[101]["rmse_m"] == 0.0
        assert by_track[102]["rmse_m"] > 1.0 and by_track[103]["rmse_m"] > 1.0
        assert s["rmse_m"] > 1.0

    def test_constant_offset_on_one_target(self):
        gt = _gt_objects()
        est = _est_from_gt(gt)
        est["y"] = np.where(est["track_id"] == 102, est["y"] + 0.5, est["y"])
        s = targets.target_scores(gt, est)
        by_track = {t["track_id"]: t for t in s["tracks"]}
        assert by_track[102]["rmse_m"] == pytest.approx(0.5, abs=1e-12)
        assert by_track[101]["rmse_m"] == 0.0 and by_track[103]["rmse_m"] == 0.0
        assert s["rmse_m"] == pytest.approx(np.sqrt(0.25 / 3), abs=1e-12)
        assert s["velocity_rmse_mps"] == 0.0
        assert s["mota"] == 1.0 and s["idf1"] == 1.0

    def test_error_along_and_across_the_ray_and_the_budget(self):
        gt = _gt_objects()
        est = _est_from_gt(gt)
        cams = np.zeros((N_FRAMES, 3))
        cams[:, 1] = -50.0  # the camera 50 m down the y axis: target 1 (at the origin) is straight ahead
        tr = est["track_id"]
        # target 1 (parked): 0.4 m too far along its ray and 0.3 m across (x); target 2 (moving):
        # 1 m off along z, across its ray, but only in its first START_ROWS rows
        est["y"] = np.where(tr == 101, est["y"] + 0.4, est["y"])
        est["x"] = np.where(tr == 101, est["x"] + 0.3, est["x"])
        early = est["frame"] < targets.START_ROWS
        est["z"] = np.where((tr == 102) & early, est["z"] + 1.0, est["z"])
        s = targets.target_scores(gt, est, cam_positions=cams)
        by_track = {t["track_id"]: t for t in s["tracks"]}
        assert by_track[101]["along_mean_m"] == pytest.approx(0.4, abs=1e-12)
        assert by_track[101]["along_rmse_m"] == pytest.approx(0.4, abs=1e-12)
        assert by_track[101]["across_rmse_m"] == pytest.approx(0.3, abs=1e-12)
        assert by_track[102]["along_rmse_m"] == pytest.approx(0.0, abs=1e-12)  # z is across its ray
        assert by_track[102]["across_rmse_m"] == pytest.approx(np.sqrt(0.5), abs=1e-12)
        assert by_track[103]["along_rmse_m"] == 0.0 and by_track[103]["across_rmse_m"] == 0.0
        b = s["error_budget"]
        start, n = targets.START_ROWS, N_FRAMES
        assert b["parked_start"] == {
            "rows": start,
            "sq_along_m2": pytest.approx(0.16 * start),
            "sq_across_m2": pytest.approx(0.09 * start),
        }
        assert b["parked_later"]["rows"] == n - start
        assert b["parked_later"]["sq_along_m2"] == pytest.approx(0.16 * (n - start))
        assert b["moving_start"]["rows"] == 2 * start
        assert b["moving_start"]["sq_across_m2"] == pytest.approx(1.0 * start)
        assert b["moving_later"]["rows"] == 2 * (n - start)
        assert b["moving_later"]["sq_along_m2"] + b["moving_later"]["sq_across_m2"] == pytest.approx(0.0, abs=1e-18)
        # the budget's parts add up to the whole RMSE
        total = sum(v["sq_along_m2"] + v["sq_across_m2"] for v in b.values())
        assert np.sqrt(total / (3 * n)) == pytest.approx(s["rmse_m"], rel=1e-12)
        assert s["along_rmse_m"] ** 2 + s["across_rmse_m"] ** 2 == pytest.approx(s["rmse_m"] ** 2, rel=1e-12)
        # without the cameras there is no split
        s = targets.target_scores(gt, est)
        assert s["error_budget"] is None and s["along_rmse_m"] is None and "along_rmse_m" not in s["tracks"][0]

    def test_wrong_moving_flag(self):
        gt = _gt_objects()
        est = _est_from_gt(gt)
        est["moving"] = np.where(est["track_id"] == 103, 0, est["moving"])
        s = targets.target_scores(gt, est)
        assert s["moving_accuracy"] == pytest.approx(2 / 3)

    def test_estimates_beyond_the_gate(self):
        gt = _gt_objects()
        est = _est_from_gt(gt)
        est["x"] = np.where(est["track_id"] == 103, est["x"] + 6.0, est["x"])  # gate_m = 5
        s = targets.target_scores(gt, est, gate_m=5.0)
        assert s["misses"] == N_FRAMES and s["false_positives"] == N_FRAMES
        assert s["mota"] == pytest.approx(1 - 2 * N_FRAMES / (3 * N_FRAMES))
        assert s["idf1"] < 1.0
        by_track = {t["track_id"]: t for t in s["tracks"]}
        assert by_track[103]["gt_instance"] is None and by_track[103]["rmse_m"] is None
        assert s["rmse_m"] == 0.0  # only the associated tracks
        # a wider gate takes it in
        s = targets.target_scores(gt, est, gate_m=7.0)
        assert s["misses"] == 0 and s["mota"] == 1.0
        assert s["rmse_m"] == pytest.approx(np.sqrt(36.0 / 3), abs=1e-12)

    def test_invisible_targets_are_not_expected(self):
        gt = _gt_objects()
        hidden = (gt["instance_id"] == 3) & (gt["frame"] < N_FRAMES // 2)
        gt["pixels"][hidden] = 0
        est = _select(_est_from_gt(gt), ~hidden)
        s = targets.target_scores(gt, est)
        assert s["misses"] == 0 and s["false_positives"] == 0
        assert s["gt_observations"] == 3 * N_FRAMES - N_FRAMES // 2
        assert s["mota"] == 1.0 and s["idf1"] == 1.0 and s["rmse_m"] == 0.0
        # a visible target that is not estimated is a miss
        gone = (est["track_id"] == 101) & (est["frame"] < 5)
        s = targets.target_scores(gt, _select(est, ~gone))
        assert s["misses"] == 5

    def test_no_estimates(self):
        gt = _gt_objects()
        est = {c: np.zeros(0, np.int64 if c in {"frame", "t_ns", "track_id", "class_id", "moving"} else float)
               for c in TARGET_COLUMNS}  # fmt: skip
        s = targets.target_scores(gt, est)
        assert s["rmse_m"] is None and s["velocity_rmse_mps"] is None and s["moving_accuracy"] is None
        assert s["misses"] == 3 * N_FRAMES and s["tracks"] == []
        assert s["mota"] == 0.0
