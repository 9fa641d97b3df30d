"""The type classifier's crops and its weights file, on hand-made masks."""

from __future__ import annotations

import numpy as np
import pytest

from perception.segmentation.typer import CROP, MARGIN, PAD, Typer, crop_instance


def test_the_crop_is_the_masks_squared_box_with_the_mask_as_fourth_channel():
    rgb = np.zeros((120, 160, 3), np.uint8)
    rgb[40:60, 50:90] = 200  # a 40 x 20 px target
    mask = np.zeros((120, 160), bool)
    mask[40:60, 50:90] = True
    c = crop_instance(rgb, mask)
    size = CROP + 2 * PAD
    assert c.shape == (size, size, 4) and c.dtype == np.uint8
    # the box's long side spans CROP / (1 + MARGIN) px of the network's crop, centred
    cols = np.flatnonzero(c[size // 2, :, 3] > 127)
    assert abs(len(cols) - CROP / (1 + MARGIN)) <= 1.5
    assert abs(cols.mean() - (size - 1) / 2) <= 1.0
    rows = np.flatnonzero(c[:, size // 2, 3] > 127)
    assert abs(len(rows) - CROP / (1 + MARGIN) / 2) <= 1.5  # the aspect is kept
    assert (c[..., :3][c[..., 3] > 200] > 150).all()  # the image under the mask is the target's
    assert crop_instance(rgb, np.zeros_like(mask)) is None


def test_a_target_at_the_border_is_padded_with_black():
    rgb = np.full((100, 100, 3), 90, np.uint8)
    mask = np.zeros((100, 100), bool)
    mask[40:60, 0:10] = True
    c = crop_instance(rgb, mask)
    assert (c[:, :3, :3] == 0).all() and (c[:, -3:, :3] == 90).all()


def test_a_missing_or_foreign_weights_file_is_refused_with_the_fix(tmp_path):
    import torch

    with pytest.raises(FileNotFoundError, match="python -m perception.segmentation.typer"):
        Typer(tmp_path / "none.pt")
    torch.save({"state_dict": {}}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="not a bfm type classifier"):
        Typer(tmp_path / "other.pt")


def test_an_ensemble_file_averages_its_networks_probabilities(tmp_path):
    import torch

    from perception.segmentation.typer import build_net, combine, main

    paths = []
    for seed in (0, 1):
        torch.manual_seed(seed)
        net = build_net().eval()
        paths.append(tmp_path / f"t{seed}.pt")
        torch.save({"format": "bfm-typer-1", "state_dict": net.state_dict(), "info": {"seed": seed}}, paths[-1])
    rng = np.random.default_rng(0)
    crops = rng.integers(0, 255, (5, CROP + 2 * PAD, CROP + 2 * PAD, 4), dtype=np.uint8)
    one, two = (Typer(p).probabilities(crops) for p in paths)
    both = Typer(combine(paths, tmp_path / "both"))
    assert len(both.nets) == 2
    np.testing.assert_allclose(both.probabilities(crops), (one + two) / 2, atol=1e-6)
    np.testing.assert_allclose(both.probabilities(crops).sum(1), 1.0, atol=1e-6)
    # an ensemble combines again, and the command line refuses a single file
    assert len(Typer(combine([tmp_path / "both" / "typer.pt", paths[0]], tmp_path / "three")).nets) == 3
    with pytest.raises(ValueError, match="at least two"):
        combine(paths[:1], tmp_path / "x")
    assert main(["--combine", str(paths[0]), "--out", str(tmp_path / "y")]) == 2
