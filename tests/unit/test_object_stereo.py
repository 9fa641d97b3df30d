"""Object-level stereo (perception/stereo/refine.py) against synthetic pairs of known disparity."""

import cv2
import numpy as np

from perception.stereo.refine import ObjectStereo, median1d, refine_mask_depth, refine_point_depth
from perception.stereo.sgm import SGMStereo


def _texture(h, w, seed, blur=1.5):
    rng = np.random.default_rng(seed)
    t = rng.uniform(0, 255, (h, w)).astype(np.float32)
    return cv2.GaussianBlur(t, (0, 0), blur)


def _pair(d_obj, tilt_per_100px=0.0, size=(120, 160), box=(40, 80, 50, 110), d_bg=1.2):
    """Left/right grey images: a textured background at disparity d_bg and a textured object
    (rows y0:y1, columns x0:x1 of the left image) whose disparity is d_obj + tilt (u - u_c) / 100.
    A left pixel u shows in the right image at u - d(u); nearer surfaces hide farther ones."""
    H, W = size
    bg, ob = _texture(H, W + 40, 1), _texture(H, W + 40, 2)
    y0, y1, x0, x1 = box
    uc = 0.5 * (x0 + x1 - 1)
    mask = np.zeros((H, W), bool)
    mask[y0:y1, x0:x1] = True
    cols = np.arange(W, dtype=float)
    field = d_obj + tilt_per_100px * (cols - uc) / 100.0
    left = np.where(mask, ob[:, :W], bg[:, :W])
    right = np.empty((H, W), np.float32)
    u_obj = np.arange(x0, x1, dtype=float)
    x_obj = u_obj - field[x0:x1]  # where the object's columns land in the right image
    for y in range(H):
        right[y] = np.interp(cols + d_bg, np.arange(W + 40), bg[y])  # background everywhere
        if y0 <= y < y1:
            cover = (cols >= x_obj[0]) & (cols <= x_obj[-1])
            u = np.interp(cols[cover], x_obj, u_obj)  # invert x = u - d(u)
            right[y, cover] = np.interp(u, np.arange(W + 40), ob[y])
    return left.astype(np.float32), right, mask, np.broadcast_to(field, (H, W))


def test_constant_disparity_recovered_to_a_hundredth_of_a_pixel():
    for d in (2.37, 3.81, 6.05):
        left, right, mask, _ = _pair(d)
        ost = ObjectStereo(left, right)
        est = ost.disparity(mask, d0=np.floor(d))  # start as SGM would: locked to an integer
        assert est is not None
        assert abs(np.median(est) - d) < 0.01, (d, np.median(est))


def test_tilted_object_plane_recovered():
    left, right, mask, field = _pair(4.2, tilt_per_100px=0.6)
    est = ObjectStereo(left, right).disparity(mask, d0=4.0)
    assert est is not None
    assert np.abs(est - field[mask]).max() < 0.03


def test_refined_depth_beats_sgm_inside_the_mask_and_leaves_the_rest():
    left, right, mask, _ = _pair(3.3, size=(160, 240), box=(50, 110, 80, 170))
    fb = 381.0 * 0.4
    rgb_l = np.repeat(np.clip(left, 0, 255).astype(np.uint8)[..., None], 3, 2)
    rgb_r = np.repeat(np.clip(right, 0, 255).astype(np.uint8)[..., None], 3, 2)
    depth = SGMStereo(381.0, 0.4)(rgb_l, rgb_r)
    refined, done = refine_mask_depth(depth, rgb_l, rgb_r, {7: mask}, fb)
    assert done == {7}
    truth = fb / 3.3
    inner = mask & (depth > 0)
    assert abs(np.median(refined[inner]) - truth) < 0.2  # 46 m: 0.2 m is 0.015 px
    assert abs(np.median(refined[inner]) - truth) < abs(np.median(depth[inner]) - truth)
    assert np.array_equal(refined[~mask], depth[~mask])


def test_textureless_or_tiny_masks_are_refused():
    H, W = 80, 120
    flat = np.full((H, W), 90.0, np.float32)
    mask = np.zeros((H, W), bool)
    mask[20:60, 30:90] = True
    assert ObjectStereo(flat, flat).disparity(mask, 3.0) is None
    tiny = np.zeros((H, W), bool)
    tiny[10:12, 10:13] = True
    left, right, _, _ = _pair(3.0, size=(H, W), box=(20, 60, 30, 90))
    assert ObjectStereo(left, right).disparity(tiny, 3.0) is None


def test_point_depth_follows_a_ground_like_disparity_slope():
    """Keypoints on a surface whose disparity grows row by row (the ground ahead): started 0.3 px
    off, each keypoint's own match finds its sub-pixel disparity; a textureless point keeps its
    start, and a point with no depth stays without."""
    H, W = 160, 240
    tex = _texture(H, W + 60, 3, blur=1.2)
    rows = np.arange(H, dtype=float)
    field = 6.0 + 0.05 * rows  # disparity per row
    cols = np.arange(W, dtype=float)
    left = tex[:, :W].copy()
    right = np.stack([np.interp(cols + field[y], np.arange(W + 60), tex[y]) for y in range(H)]).astype(np.float32)
    left[:, 200:] = 90.0
    right[:, 190:] = 90.0  # a flat patch on the right
    fb = 100.0
    depth = np.broadcast_to((fb / field)[:, None], (H, W)).astype(np.float32)
    rng = np.random.default_rng(4)
    uv = np.column_stack([rng.uniform(30, 170, 80), rng.uniform(20, 140, 80)])
    d_true = 6.0 + 0.05 * uv[:, 1]
    start = d_true + rng.choice([-0.3, 0.3], 80)
    z0 = fb / start
    z0[0] = 0.0
    z = refine_point_depth(left, right, uv, z0, depth, fb)
    d = np.where(z > 0, fb / np.maximum(z, 1e-9), 0)
    assert z[0] == 0.0
    assert np.median(np.abs(d[1:] - d_true[1:])) < 0.02
    flat = np.array([[215.0, 80.0]])
    np.testing.assert_allclose(refine_point_depth(left, right, flat, np.array([10.0]), depth, fb), [10.0])


def _point_depth_reference(left_gray, right_gray, uv, depth_px, depth, fb, radius=4, iters=10, max_step_px=0.5):
    """refine_point_depth's numpy form (session 35)."""
    from perception.stereo.refine import _disparity_slope, sample_at

    out = np.asarray(depth_px, np.float64).copy()
    ok = out > 0
    H, W = left_gray.shape[:2]
    L, R = left_gray.astype(np.float32), right_gray.astype(np.float32)
    q = uv[ok]
    slope = _disparity_slope(depth, np.clip(np.rint(q).astype(int), 0, [W - 1, H - 1]), fb)
    a = np.arange(-radius - 1, radius + 2, dtype=np.float64)
    side = len(a)
    big = sample_at(L, q[:, :1] + np.tile(a, side)[None], q[:, 1:] + np.repeat(a, side)[None]).reshape(-1, side, side)
    ref = big[:, 1:-1, 1:-1].reshape(len(q), -1)
    g = (0.5 * (big[:, 1:-1, 2:] - big[:, 1:-1, :-2])).reshape(len(q), -1)
    h = (g * g).sum(1)
    b = np.arange(-radius, radius + 1, dtype=np.float64)
    dx, dy = np.tile(b, len(b)), np.repeat(b, len(b))
    d0 = fb / out[ok]
    d = d0.copy()
    act = np.flatnonzero(h > 1e-6)
    for _ in range(iters):
        xr = q[act, :1] + dx[None] - d[act, None] - slope[act, None] * dy[None]
        e = sample_at(R, xr, q[act, 1:] + dy[None]) - ref[act]
        step = (g[act] * e).sum(1) / h[act]
        d[act] += step
        act = act[np.abs(step) >= 0.01]
        if not len(act):
            break
    good = np.isfinite(d) & (np.abs(d - d0) < max_step_px) & (d > 0.3)
    z = out[ok]
    z[good] = fb / d[good]
    out[ok] = z
    return out


def test_the_compiled_point_depth_gives_its_numpy_forms_numbers():
    """refine_point_depth (its arithmetic compiled) against its numpy form, on a sheared pair with a
    flat patch and keypoints at the border: the same depths to the bit."""
    H, W = 160, 240
    tex = _texture(H, W + 60, 5, blur=1.0)
    field = 4.0 + 0.07 * np.arange(H, dtype=float)
    cols = np.arange(W, dtype=float)
    left = tex[:, :W].copy()
    right = np.stack([np.interp(cols + field[y], np.arange(W + 60), tex[y]) for y in range(H)]).astype(np.float32)
    left[:, 200:] = 90.0
    fb = 100.0
    depth = np.broadcast_to((fb / field)[:, None], (H, W)).astype(np.float32).copy()
    depth[:10] = 0.0  # rows with no depth for the slope
    rng = np.random.default_rng(6)
    uv = np.column_stack([rng.uniform(0, W, 300), rng.uniform(0, H, 300)])
    z0 = fb / (4.0 + 0.07 * uv[:, 1] + rng.normal(0, 0.3, 300))
    z0[:5] = 0.0
    args = (left.astype(np.uint8), right.astype(np.uint8), uv, z0, depth, fb)
    z = refine_point_depth(*args)
    np.testing.assert_array_equal(z, _point_depth_reference(*args))
    assert (z != z0).sum() > 100  # most moved


def test_phase_bias_bins_the_error_by_the_disparitys_fraction_and_mask_size():
    from perception.stereo.refine import phase_bias

    d = 1.0 + np.arange(400) / 100.0 + 0.005  # true disparities 1.005 ... 4.995 px, 40 per tenth
    lock = 0.08 * ((d % 1.0) - 0.5)  # pixel locking: low above a whole pixel, high below the next
    rows = [(100 if i % 2 else 900, di, e) for i, (di, e) in enumerate(zip(d, lock, strict=True))]
    out = phase_bias(rows)
    assert [b["masks"] for b in out] == ["small"] * 10 + ["large"] * 10
    for b in out:
        lo, _ = b["frac"]
        assert b["n"] == 20
        # the small masks have the fractions lo + 0.015, 0.035, ..., 0.095, the large lo + 0.005, ..., 0.085
        mid = lo + (0.055 if b["masks"] == "small" else 0.045)
        assert abs(b["median_px"] - 0.08 * (mid - 0.5)) < 1e-9
    assert phase_bias([(100, 2.25, 0.01)]) == [{"masks": "small", "frac": (0.2, 0.3), "n": 1, "median_px": 0.01}]
    assert phase_bias([]) == []


def test_the_fits_median_is_numpys_for_odd_and_even_counts_and_keeps_the_dtype():
    rng = np.random.default_rng(5)
    for n in range(1, 30):
        for a in (rng.normal(size=n), rng.normal(size=n).astype(np.float32)):
            m = median1d(a)
            assert m == np.median(a) and m.dtype == np.median(a).dtype
