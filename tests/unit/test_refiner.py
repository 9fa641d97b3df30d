"""The mask refiner's crop geometry, its paste back onto the frame, and its weights file."""

from __future__ import annotations

import numpy as np
import pytest

from perception.segmentation.refine import (
    FORMAT,
    GROW_PX,
    MARGIN,
    PAD,
    SIZE,
    Refiner,
    build_net,
    crop_affine,
    cut,
    paste,
)


def _disk(shape, cx, cy, r):
    v, u = np.mgrid[: shape[0], : shape[1]]
    return ((u - cx) ** 2 + (v - cy) ** 2 <= r * r).astype(np.float32)


def test_the_grown_box_fills_the_central_crop_each_axis_on_its_own():
    box = (50.0, 40.0, 90.0, 60.0)  # 40 x 20 px
    A = crop_affine(box, SIZE, PAD)
    gx, gy = 40 * MARGIN + GROW_PX, 20 * MARGIN + GROW_PX
    # pixel centres at integers: the continuous corner X0 is the pixel coordinate X0 - 0.5
    lo = A @ np.array([50 - gx - 0.5, 40 - gy - 0.5, 1.0])
    hi = A @ np.array([90 + gx - 0.5, 60 + gy - 0.5, 1.0])
    np.testing.assert_allclose(lo, [PAD - 0.5, PAD - 0.5], atol=1e-9)
    np.testing.assert_allclose(hi, [PAD + SIZE - 0.5, PAD + SIZE - 0.5], atol=1e-9)


def test_a_mask_cut_and_pasted_back_is_the_same_mask():
    shape = (120, 160)
    disk = _disk(shape, 80.3, 61.7, 12.0)
    ys, xs = np.nonzero(disk)
    box = (xs.min(), ys.min(), xs.max() + 1, ys.max() + 1)
    A = crop_affine(box)
    c = cut(disk, A, SIZE)
    assert c.shape == (SIZE, SIZE) and c[SIZE // 2, SIZE // 2] == 1.0 and c[0, 0] == 0.0
    rows, cols, region = paste(c, A, shape)
    back = np.zeros(shape, np.float32)
    back[rows, cols] = region
    a, b = back >= 0.5, disk >= 0.5
    assert (a & b).sum() / (a | b).sum() > 0.97
    # the region is the box grown by the margin, clipped to the frame
    assert rows.start <= ys.min() - 2 and rows.stop >= ys.max() + 3


def test_a_box_at_the_frame_border_pastes_inside_the_frame():
    shape = (100, 100)
    A = crop_affine((0.0, 30.0, 10.0, 50.0))
    rows, cols, region = paste(np.ones((SIZE, SIZE), np.float32), A, shape)
    assert cols.start == 0 and region.shape == (rows.stop - rows.start, cols.stop - cols.start)


def test_a_refiner_that_adds_nothing_returns_the_detectors_masks(tmp_path):
    import torch

    net = build_net()
    torch.nn.init.zeros_(net.out.weight)
    torch.nn.init.zeros_(net.out.bias)  # the output is the detector's own logit
    torch.save({"format": FORMAT, "state_dict": net.state_dict(), "info": {}}, tmp_path / "r.pt")
    shape = (120, 160)
    probs = np.stack([_disk(shape, 50, 40, 9), _disk(shape, 110, 80, 15)]) * 0.9
    boxes = np.array([[41, 31, 60, 50], [95, 65, 126, 96]], np.float32)
    rgb = np.full((*shape, 3), 120, np.uint8)
    out = Refiner(tmp_path / "r.pt")(rgb, probs, boxes)
    assert out.shape == probs.shape and out.dtype == np.float32
    for p, q in zip(probs, out, strict=True):
        a, b = p >= 0.5, q >= 0.5
        assert (a & b).sum() / (a | b).sum() > 0.95
    assert Refiner(tmp_path / "r.pt")(rgb, probs[:0], boxes[:0]).shape == (0, *shape)


def test_a_missing_or_foreign_weights_file_is_refused_with_the_fix(tmp_path):
    import torch

    with pytest.raises(FileNotFoundError, match="python -m perception.segmentation.refine"):
        Refiner(tmp_path / "none.pt")
    torch.save({"state_dict": {}}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="not a bfm mask refiner"):
        Refiner(tmp_path / "other.pt")


def test_the_shipped_weights_are_recorded_relative_to_the_repository(tmp_path):
    from perception.segmentation.infer import _named
    from perception.segmentation.refine import DEFAULT_REFINER

    assert _named(DEFAULT_REFINER) == "assets/models/refiner.pt"  # the same bytes on any checkout
    assert _named(tmp_path / "r.pt") == str(tmp_path / "r.pt") and _named(None) is None


def _save(tmp_path, name, *stages):
    import torch

    torch.save({"format": FORMAT, "stages": [n.state_dict() for n in stages], "info": {}}, tmp_path / name)
    return tmp_path / name


def test_a_later_stage_redraws_the_earlier_ones_mask(tmp_path):
    import torch

    from perception.segmentation.refine import run_stages

    torch.manual_seed(0)
    first, idle = build_net().eval(), build_net().eval()
    torch.nn.init.zeros_(idle.out.weight)
    torch.nn.init.zeros_(idle.out.bias)  # adds nothing to its input's logit
    rng = np.random.default_rng(0)
    crops = rng.integers(0, 256, (3, SIZE, SIZE, 4), dtype=np.uint8)
    one = Refiner(_save(tmp_path, "one.pt", first)).refine_crops(crops)
    two = Refiner(_save(tmp_path, "two.pt", first, idle)).refine_crops(crops)
    # the idle stage returns the first stage's probability (clamped to 0.02-0.98 as its input)
    np.testing.assert_allclose(two, np.clip(one, 0.02, 0.98), atol=1e-5)
    # the order matters: the first stage's own output is not the idle stage's
    with torch.no_grad():
        x = torch.from_numpy(crops).permute(0, 3, 1, 2).float() / 255
        x[:, :3] -= 0.5
        swapped = torch.sigmoid(run_stages([idle, first], x))[:, 0].numpy()
    assert np.abs(swapped - two).max() > 1e-3


def test_a_stage_trained_on_top_keeps_the_earlier_stages_frozen(tmp_path):
    import torch

    from perception.segmentation.refine import train

    torch.manual_seed(0)
    base = _save(tmp_path, "base.pt", build_net().eval())
    rng = np.random.default_rng(1)
    full = SIZE + 2 * PAD
    crops = rng.integers(0, 256, (12, full, full, 5), dtype=np.uint8)
    np.savez(tmp_path / "d.npz", crops=crops)
    info = train([tmp_path / "d.npz"], tmp_path / "d.npz", tmp_path / "out", epochs=1, batch=8, stack_on=base)
    assert info["stages"] == 2 and info["stack_on"] == str(base)
    blob = torch.load(tmp_path / "out" / "refiner.pt", weights_only=False)
    first = torch.load(base, weights_only=False)["stages"][0]
    assert len(blob["stages"]) == 2
    for k, v in first.items():
        assert torch.equal(blob["stages"][0][k], v)  # frozen, batch statistics included
    assert any(not torch.equal(blob["stages"][1][k], v) for k, v in first.items())  # trained from it
    assert len(Refiner(tmp_path / "out" / "refiner.pt").nets) == 2
