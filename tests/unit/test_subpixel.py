"""The learned sub-pixel correction of SGM (perception/stereo/subpixel.py) against pairs of known
disparity."""

import json

import cv2
import numpy as np
import pytest

from perception.stereo.sgm import SGMParams, SGMStereo
from perception.stereo.subpixel import STEPS, SubpixelTable, fit_table, load_table


def _ramp_pair(seed: int, d0: float = 21.0, d1: float = 39.0, size=(200, 480)):
    """Left/right RGB images of a textured surface whose disparity runs linearly from d0 (left
    edge) to d1 (right edge), so that every sub-pixel step occurs; and the true disparity."""
    H, W = size
    rng = np.random.default_rng(seed)
    pad = int(d1) + 8
    tex = cv2.GaussianBlur(rng.uniform(0, 255, (H, W + pad)).astype(np.float32), (0, 0), 1.2)
    cols = np.arange(W, dtype=float)
    d = d0 + (d1 - d0) * cols / (W - 1)
    left = tex[:, pad:]  # left pixel u shows texture column u + pad
    # the right image shows at x the surface point u with x = u - d(u): invert the monotone map
    x_of_u = cols - d
    u_of_x = np.interp(cols, x_of_u, cols, left=np.nan, right=np.nan)
    right = np.zeros((H, W), np.float32)
    ok = np.isfinite(u_of_x)
    src = np.arange(W + pad, dtype=float)
    for y in range(H):
        right[y, ok] = np.interp(u_of_x[ok] + pad, src, tex[y])
    rgb = [np.repeat(np.clip(im, 0, 255).astype(np.uint8)[..., None], 3, 2) for im in (left, right)]
    return rgb[0], rgb[1], np.broadcast_to(d, (H, W))


def _samples(seed):
    left, right, truth = _ramp_pair(seed)
    d = SGMStereo(381.0, 0.4, subpixel=None).disparity(left, right)
    ok = d >= 0.5
    ok[:, :60] = False  # SGBM has no disparity where the right image does not reach
    return d[ok], truth[ok]


def test_fit_recovers_a_known_bias_per_step_and_apply_adds_it_from_the_first_edge():
    rng = np.random.default_rng(0)
    bias = 0.2 * np.sin(2 * np.pi * np.arange(STEPS) / STEPS)  # true - SGM, by sub-pixel step
    steps = rng.integers(0, STEPS, 20000)
    sgm_d = rng.integers(10, 60, 20000) + steps / STEPS
    true_d = sgm_d + bias[steps] + rng.normal(0, 0.05, 20000)
    true_d[:200] += 5.0  # mismatches are trimmed
    t = fit_table(sgm_d, true_d, edges=(10.0, 30.0))
    assert t.offsets.shape == (2, STEPS)
    np.testing.assert_allclose(t.offsets, np.vstack([bias, bias]), atol=0.01)
    d = np.array([0.0, 3.25, 9.9375, 12.125, 40.5], np.float32)  # invalid, below the edge, two ranges
    out = t.apply(d)
    np.testing.assert_array_equal(out[:3], d[:3])
    np.testing.assert_allclose(out[3:], d[3:] + t.offsets[[0, 1], [2, 8]], atol=1e-6)


def test_sparse_entries_get_no_correction():
    t = fit_table(np.array([12.0625] * 10), np.array([12.3] * 10), edges=(10.0,), min_samples=50)
    assert np.all(t.offsets == 0) and np.all(t.samples == 0)


def test_a_table_learned_on_one_surface_removes_sgm_pixel_locking_on_another():
    """SGBM's 1/16 px disparities lock toward whole pixels; a table learned on one textured
    surface (known disparity) takes most of that error off another texture's."""
    d_a, t_a = _samples(1)
    table = fit_table(d_a, t_a, edges=(20.0,), sgm=SGMParams().to_dict(), min_samples=100)
    d_b, t_b = _samples(2)
    steps = np.rint((d_b % 1) * STEPS).astype(int) % STEPS
    before = np.array([np.median((t_b - d_b)[steps == s]) for s in range(STEPS)])
    after_d = table.apply(d_b.astype(np.float32))
    after = np.array([np.median((t_b - after_d)[steps == s]) for s in range(STEPS)])
    assert np.abs(before).max() > 0.1  # the locking is there to remove
    assert np.abs(after).max() < 0.04  # measured: 0.18 px before, 0.01 px after


def test_json_round_trip_and_a_table_for_other_sgm_params_is_refused(tmp_path):
    t = fit_table(
        np.array([12.0625] * 60), np.array([12.1625] * 60), edges=(10.0,), sgm=SGMParams(block_size=5).to_dict()
    )
    p = tmp_path / "table.json"
    p.write_text(json.dumps(t.to_json()))
    back = load_table(p)
    np.testing.assert_allclose(back.offsets, t.offsets)
    assert back.edges == t.edges and back.sgm == t.sgm
    with pytest.raises(ValueError, match="other SGM params"):
        SGMStereo(381.0, 0.4, subpixel=p)  # default params, a block-5 table
    assert SGMStereo(381.0, 0.4, SGMParams(block_size=5), subpixel=p).subpixel is not None


def test_missing_or_broken_tables_say_how_to_make_one(tmp_path):
    with pytest.raises(FileNotFoundError, match="perception.stereo.subpixel"):
        load_table(tmp_path / "none.json")
    bad = tmp_path / "bad.json"
    bad.write_text('{"edges_px": [10]}')
    with pytest.raises(ValueError, match="not a sub-pixel table"):
        load_table(bad)
    with pytest.raises(ValueError, match="one row per range"):
        SubpixelTable((10.0, 20.0), np.zeros((1, STEPS)), {})


@pytest.mark.parametrize("pad_left", [False, True])
@pytest.mark.parametrize("subpixel", ["default", None])
def test_the_looked_up_depth_is_fx_b_over_the_corrected_disparity(pad_left, subpixel):
    """SGMStereo's depth comes from a table of SGBM's fixed-point disparities: the same float32
    values as fx * b / disparity(), 0 where that is below min_disparity_px or missing."""
    left, right, _ = _ramp_pair(3)
    st = SGMStereo(381.0, 0.4, SGMParams(pad_left=pad_left), subpixel=subpixel)
    d = st.disparity(left, right)
    ok = d >= st.params.min_disparity_px
    want = np.zeros(d.shape, np.float32)
    want[ok] = np.float32(381.0 * 0.4) / d[ok]
    got = st(left, right)
    assert got.dtype == np.float32 and ok.mean() > 0.5
    np.testing.assert_array_equal(got, want)
