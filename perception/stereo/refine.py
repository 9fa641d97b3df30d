"""Object-level stereo: one smooth disparity field per instance mask, fitted to the whole mask.

Semi-global matching decides each pixel's disparity from a 3x3 block (with 1/16-px steps that
lock to integers), so a target 50 m away (disparity ~3 px at fx ~381 px, b = 0.4 m) gets a median
depth off by metres. A target is a compact rigid body, so its disparity over the image is close
to a plane, d(u, v) = a + b (u - u_c) + c (v - v_c). This module fits that plane to all of the
mask's pixels at once: a coarse search of the constant disparity around SGM's median, then
Lucas-Kanade along the epipolar line (Gauss-Newton with Cauchy weights, so that pixels that do
not fit, an occluder's or a shading change's, lose their say) on images smoothed by 0.8 px
against pixel locking. Thousands of pixels, silhouette edges included, instead of one
3x3 block. The mask is eroded by one pixel for the fit so that the background behind the edge
does not pull it, pixels next to a nearer neighbour (an occluder's edge) are left out, and the
fitted plane is then evaluated on the whole mask. A fit no better than SGM's start, or one that
runs away, is refused and the mask keeps SGM's depth.

`python -m perception.stereo.refine SEQ...` measures it on ground-truth masks (error of the
median disparity inside each mask against the ground-truth depth's). On the four benchmark
scenarios (60 frames, every 3rd), median error SGM -> refined (RMS in brackets): convoy 0.149
-> 0.017 px (0.038; depth 2.06 -> 0.23 m), default 0.128 -> 0.025 px (0.088), urban 0.117 ->
0.054 px (0.134), air-threat 0.174 -> 0.030 px (0.068; depth 5.9 -> 1.2 m).
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass

import cv2
import numpy as np
from numba import njit

from perception.numeric import pairwise_sum


@dataclass(frozen=True)
class RefineParams:
    iterations: int = 15
    max_pixels: int = 3000  # pixels of a mask used in the fit (a regular subsample beyond this)
    min_pixels: int = 12
    max_shift_px: float = 2.0  # a fit that moves further than this from the SGM start is refused
    min_disparity_px: float = 0.3
    # both images are smoothed first: linear interpolation of a sharp image favours integer
    # shifts (pixel locking); median error in GT masks, sigma 0 / 0.4 / 0.8 / 1.2 px (`python -m
    # perception.stereo.refine SEQ --blur-sigma S`): convoy 0.025 / 0.018 / 0.017 / 0.020 px,
    # air-threat 0.074 / 0.054 / 0.026 / 0.033 px
    blur_sigma_px: float = 0.8
    search_px: float = 1.5  # coarse search of the constant disparity, +- this around the SGM start
    search_step_px: float = 0.1
    search_pixels: int = 600  # the coarse search uses about this many of the fit's pixels
    plane_min_pixels: int = 150  # smaller masks fit a constant disparity (a plane's tilt is unpinned)
    occluder_px: int = 2  # fit pixels this close to a nearer neighbour (an occluding edge) are dropped
    # Gauss-Newton weights: Cauchy, 1 / (1 + (r / (k s))^2) with s the residuals' robust spread.
    # Against Huber (k = 2, the earlier weights), disparity error RMS over the GT masks of the four
    # benchmark scenes (`python -m perception.stereo.refine SEQ...`): convoy 0.059 -> 0.038 px,
    # default 0.146 -> 0.088, urban 0.133 -> 0.134, air-threat 0.068 -> 0.068; and SLAM target RMSE
    # (GT priors) default 1.08 -> 0.79 m, convoy 0.85 -> 0.56 m: the pixels that do not fit (an
    # occluder's, a shading change) lose their say instead of pulling the plane
    cauchy_k: float = 1.2


def gray(img: np.ndarray) -> np.ndarray:
    """float32 grey image of an RGB uint8 image (or a grey one)."""
    g = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY) if img.ndim == 3 else img
    return g.astype(np.float32)


def median1d(a: np.ndarray) -> np.floating:
    """np.median of a non-empty 1-D float array without NaNs: the same value, of a's dtype, at a
    third of the cost (np.median's checks and copies dominate on the few hundred values here)."""
    n = len(a)
    if n % 2:
        return np.partition(a, n // 2)[n // 2]
    lo, hi = np.partition(a, (n // 2 - 1, n // 2))[n // 2 - 1 : n // 2 + 1]
    return (lo + hi) / 2


class ObjectStereo:
    """Per-mask disparity planes on one rectified pair (grey float32 images)."""

    def __init__(self, left_gray: np.ndarray, right_gray: np.ndarray, params: RefineParams | None = None):
        self.p = params or RefineParams()
        if self.p.blur_sigma_px > 0:
            left_gray = cv2.GaussianBlur(left_gray, (0, 0), self.p.blur_sigma_px)
            right_gray = cv2.GaussianBlur(right_gray, (0, 0), self.p.blur_sigma_px)
        self.L, self.R = left_gray, right_gray
        self.Rx = cv2.Sobel(right_gray, cv2.CV_32F, 1, 0, ksize=3) / 8.0

    def plane(
        self, mask: np.ndarray, d0: float, occluders: np.ndarray | None = None
    ) -> tuple[np.ndarray, float, float] | None:
        """(a, b, c), u_c, v_c of the disparity plane of ``mask`` fitted from ``d0`` (px), or None
        when the mask is too small, its texture does not constrain the fit, or the fit runs away."""
        crop = self._crop(mask, occluders)
        return self._plane(*crop, d0) if crop is not None else None

    def _crop(self, mask: np.ndarray, occluders: np.ndarray | None):
        """(mask crop, y0, x0, occluder crop) around the mask's bounding box, or None if empty."""
        box = bbox(mask, self.p.occluder_px + 2)
        if box is None:
            return None
        y0, y1, x0, x1 = box
        return mask[y0:y1, x0:x1], y0, x0, (occluders[y0:y1, x0:x1] if occluders is not None else None)

    def _plane(self, mc: np.ndarray, y0: int, x0: int, occ: np.ndarray | None, d0: float):
        """plane() on a crop ``mc`` of the mask whose top-left pixel is (x0, y0)."""
        p = self.p
        fit_mask = cv2.erode(mc.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
        if occ is not None and occ.any():
            # an edge the target shares with something nearer is that occluder's edge: its disparity
            # is the occluder's, so the pixels next to it are left out of the fit
            near = cv2.dilate(occ.astype(np.uint8), np.ones((2 * p.occluder_px + 1,) * 2, np.uint8)).astype(bool)
            if (fit_mask & ~near).sum() >= p.min_pixels:
                fit_mask = fit_mask & ~near
        if fit_mask.sum() < p.min_pixels:
            fit_mask = mc
        ys, xs = np.nonzero(fit_mask)
        if len(xs) < p.min_pixels:
            return None
        ys, xs = ys + y0, xs + x0
        if len(xs) > p.max_pixels:
            step = int(np.ceil(len(xs) / p.max_pixels))
            ys, xs = ys[::step], xs[::step]
        uc, vc = float(xs.mean()), float(ys.mean())
        A = np.column_stack([np.ones(len(xs)), (xs - uc) / 100.0, (ys - vc) / 100.0])
        n_par = 3 if len(xs) >= p.plane_min_pixels else 1
        A = A[:, :n_par]
        Lv = self.L[ys, xs]
        my = ys.astype(np.float32)[None]
        W = self.L.shape[1]

        def residual(theta):
            mx = (xs - A @ theta).astype(np.float32)
            inside = (mx >= 1.0) & (mx <= W - 2.0)
            Rv = cv2.remap(self.R, mx[None], my, cv2.INTER_LINEAR)[0]
            return Rv - Lv, mx, inside

        def cost(r, s):  # Huber
            a = np.abs(r)
            return float(np.where(a < 2 * s, 0.5 * a * a, 2 * s * a - 2 * s * s).sum())

        theta0 = np.zeros(n_par)
        theta0[0] = float(d0)
        r0, _, inside0 = residual(theta0)
        # a coarse search of the constant disparity first: on weakly textured targets the cost is
        # flat enough that Gauss-Newton from SGM's start stalls short of the minimum
        sub = slice(None, None, max(1, len(xs) // p.search_pixels))
        cand = np.arange(max(d0 - p.search_px, p.min_disparity_px), d0 + p.search_px + 1e-9, p.search_step_px)
        mx = (xs[sub][None, :] - cand[:, None]).astype(np.float32)  # every candidate in one remap
        my_all = np.broadcast_to(my[:, sub], mx.shape).astype(np.float32)
        r = np.abs(cv2.remap(self.R, mx, my_all, cv2.INTER_LINEAR) - Lv[sub][None, :])
        ins = (mx >= 1.0) & (mx <= W - 2.0)
        n_in = ins.sum(1)
        c = np.where(n_in >= min(p.min_pixels, mx.shape[1]), (r * ins).sum(1) / np.maximum(n_in, 1), np.inf)
        theta = np.zeros(n_par)
        theta[0] = float(cand[int(np.argmin(c))]) if np.isfinite(c).any() else float(d0)
        for _ in range(p.iterations):
            r, mx, inside = residual(theta)
            if inside.sum() < p.min_pixels:
                return None
            Gv = cv2.remap(self.Rx, mx[None], my, cv2.INTER_LINEAR)[0]
            r = r[inside]
            J = -Gv[inside, None] * A[inside]
            scale = 1.4826 * median1d(np.abs(r)) + 1e-3
            w = 1.0 / (1.0 + (r / (p.cauchy_k * scale)) ** 2)  # Cauchy
            H = (J * w[:, None]).T @ J
            ev = np.linalg.eigvalsh(H)
            if H[0, 0] < 1e-3 or ev[0] < 1e-8 * ev[-1]:
                return None  # textureless: nothing pins the disparity
            step = -np.linalg.solve(H, (J * w[:, None]).T @ r)
            theta = theta + step
            if abs(theta[0] - d0) > p.max_shift_px or theta[0] < p.min_disparity_px:
                return None
            if np.abs(step).max() < 1e-4:
                break
        r1, _, inside1 = residual(theta)
        both = inside0 & inside1
        scale = 1.4826 * np.median(np.abs(r1[both])) + 1e-3 if both.any() else 1.0
        if both.sum() < p.min_pixels or cost(r1[both], scale) >= cost(r0[both], scale):
            return None  # no better than SGM's start
        return np.concatenate([theta, np.zeros(3 - n_par)]), uc, vc

    def disparity(self, mask: np.ndarray, d0: float, occluders: np.ndarray | None = None) -> np.ndarray | None:
        """The fitted plane's disparity at every pixel of ``mask`` (np.nonzero order), or None."""
        crop = self._crop(mask, occluders)
        return self._disparity(*crop, d0) if crop is not None else None

    def _disparity(self, mc, y0, x0, occ, d0) -> np.ndarray | None:
        fit = self._plane(mc, y0, x0, occ, d0)
        if fit is None:
            return None
        theta, uc, vc = fit
        ys, xs = np.nonzero(mc)
        d = theta[0] + theta[1] * (xs + x0 - uc) / 100.0 + theta[2] * (ys + y0 - vc) / 100.0
        return d if (d >= self.p.min_disparity_px).all() else None


def bbox(mask: np.ndarray, margin: int = 0) -> tuple[int, int, int, int] | None:
    """(y0, y1, x0, x1) of the mask's bounding box grown by ``margin`` (clipped), or None if empty."""
    rows, cols = np.flatnonzero(mask.any(1)), np.flatnonzero(mask.any(0))
    if not len(rows):
        return None
    H, W = mask.shape
    return (
        max(rows[0] - margin, 0),
        min(rows[-1] + margin + 1, H),
        max(cols[0] - margin, 0),
        min(cols[-1] + margin + 1, W),
    )


def refine_mask_depth(
    depth: np.ndarray,
    left: np.ndarray,
    right: np.ndarray,
    masks: dict[int, np.ndarray],
    fx_baseline: float,
    params: RefineParams | None = None,
) -> tuple[np.ndarray, set[int]]:
    """A copy of ``depth`` (metres, 0 = none) whose pixels inside each mask hold the depth of the
    mask's fitted disparity plane, and the set of mask ids refined (the others keep SGM's depth)."""
    out = depth.copy()
    done: set[int] = set()
    if not masks:
        return out, done
    ost = ObjectStereo(gray(left), gray(right), params)
    for tag, m in masks.items():
        box = bbox(m, ost.p.occluder_px + 2)
        if box is None:
            continue
        y0, y1, x0, x1 = box
        mc, dc = m[y0:y1, x0:x1], depth[y0:y1, x0:x1]
        z = dc[mc]
        z = z[z > 0]
        if len(z) < 5:
            continue
        d0 = float(np.median(fx_baseline / z))
        ring = cv2.dilate(mc.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool) & ~mc
        occ = ring & (dc > 0) & (dc < 0.92 * fx_baseline / d0)  # nearer than the target by 8 %
        d = ost._disparity(mc, y0, x0, occ, d0)
        if d is None:
            continue
        out[y0:y1, x0:x1][mc] = (fx_baseline / d).astype(out.dtype)
        done.add(tag)
    return out, done


def sample_at(img: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear samples of an image at sub-pixel positions x, y (same shape, any rank); an image
    of C channels gives shape + (C,)."""
    shape, n = x.shape, x.size
    extra = img.shape[2:]
    if n == 0:
        return np.zeros(shape + extra, img.dtype)
    cols = 1024  # remap's maps must stay below 32767 rows and columns
    rows = -(-n // cols)
    mx = np.zeros(rows * cols, np.float32)
    my = np.zeros(rows * cols, np.float32)
    mx[:n], my[:n] = x.ravel(), y.ravel()
    mx, my = mx.reshape(rows, cols), my.reshape(rows, cols)
    out = cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(rows * cols, *extra)[:n].reshape(shape + extra)


def _disparity_slope(depth: np.ndarray, ij: np.ndarray, fx_baseline: float, rows: int = 3, half: int = 2) -> np.ndarray:
    """d disparity / d row at pixels ij (N, 2): the mean disparity of the depth map over 2 half + 1
    columns ``rows`` below against ``rows`` above (0 where either has no depth)."""
    H, W = depth.shape[:2]
    cols = np.clip(ij[:, :1] + np.arange(-half, half + 1)[None], 0, W - 1)
    means = []
    for dr in (-rows, rows):
        r = np.clip(ij[:, 1] + dr, 0, H - 1)
        z = depth[r[:, None], cols].astype(np.float64)
        n = (z > 0).sum(1)
        means.append(np.where(n > 0, (fx_baseline / np.maximum(z, 1e-6) * (z > 0)).sum(1) / np.maximum(n, 1), np.nan))
    slope = (means[1] - means[0]) / (2 * rows)
    return np.where(np.isfinite(slope), slope, 0.0)


def refine_point_depth(
    left_gray: np.ndarray,
    right_gray: np.ndarray,
    uv: np.ndarray,
    depth_px: np.ndarray,
    depth: np.ndarray,
    fx_baseline: float,
    radius: int = 4,
    iters: int = 10,
    max_step_px: float = 0.5,
) -> np.ndarray:
    """The depth (N,) of keypoints uv (N, 2) from their own stereo match: Lucas-Kanade of the
    (2 radius + 1)^2 patch round each sub-pixel position along the row of the right image,
    started at the disparity of ``depth_px`` (the depth map at the keypoint's pixel, 0 = none).
    The right window is sheared by the vertical slope of the disparity map, so a window of
    ground, whose disparity grows row by row, is matched as a whole. SGM's disparity comes from
    the keypoint's pixel, not its sub-pixel position, and is biased at small disparities; on the
    background keypoints of convoy and its seed 12 (every 5th frame) the median error was 0.101 /
    0.135 px for SGM with the sub-pixel table and 0.052 / 0.068 px after this (a throwaway script
    against the ground-truth depth). The Jacobian is the left window's gradient (inverse
    compositional). A keypoint whose match moves more than ``max_step_px`` from the start, or
    whose window is flat, keeps ``depth_px``."""
    out = np.asarray(depth_px, np.float64).copy()
    ok = out > 0
    if not ok.any():
        return out
    H, W = left_gray.shape[:2]
    L = left_gray.astype(np.float32)
    R = right_gray.astype(np.float32)
    q = uv[ok]
    ij = np.clip(np.rint(q).astype(int), 0, [W - 1, H - 1])
    slope = _disparity_slope(depth, ij, fx_baseline)
    a = np.arange(-radius - 1, radius + 2, dtype=np.float64)  # one pixel more for the gradient
    side = len(a)
    big = sample_at(L, q[:, :1] + np.tile(a, side)[None], q[:, 1:] + np.repeat(a, side)[None]).reshape(-1, side, side)
    ref, g, h = _window_gradient(np.ascontiguousarray(big))  # g: the left window's d/du
    b = np.arange(-radius, radius + 1, dtype=np.float64)
    dx, dy = np.tile(b, len(b)), np.repeat(b, len(b))
    d0 = fx_baseline / out[ok]
    d = d0.copy()
    act = np.flatnonzero(h > 1e-6)  # the points still moving; a flat window keeps its start
    for _ in range(iters):
        xr, yr = _right_window(q, act, d, slope, dx, dy)
        # at the match the right window is the left one: d e / d d = -(the left window's d/du)
        act = _disparity_step(sample_at(R, xr, yr), act, ref, g, h, d)
        if not len(act):
            break
    good = np.isfinite(d) & (np.abs(d - d0) < max_step_px) & (d > 0.3)
    z = out[ok]
    z[good] = fx_baseline / d[good]
    out[ok] = z
    return out


def measure(seq_dir: str, frame_step: int = 3, min_pixels: int = 50, params: RefineParams | None = None) -> dict:
    """Median-disparity error inside ground-truth masks, SGM alone and refined (px and m)."""
    from perception.stereo.sgm import SGMStereo
    from sim import format as fmt

    seq = fmt.Sequence(seq_dir)
    obj = seq.objects()
    fb = seq.meta.K[0, 0] * seq.meta.baseline_m
    sgm = SGMStereo(seq.meta.K[0, 0], seq.meta.baseline_m)
    err = {"sgm": [], "refined": []}
    zerr = {"sgm": [], "refined": []}
    phase = []  # per refined mask: (pixels, the true median disparity, its signed error px)
    refused = 0
    for f in range(0, seq.n, frame_step):
        rows = np.flatnonzero((obj["frame"] == f) & (obj["pixels"] >= min_pixels))
        if not len(rows):
            continue
        inst, gt = seq.instance(f), seq.depth_m(f)
        left, right = seq.rgb(f, 0), seq.rgb(f, 1)
        depth = sgm(left, right)
        masks = {int(obj["instance_id"][k]): inst == int(obj["instance_id"][k]) for k in rows}
        ref, done = refine_mask_depth(depth, left, right, masks, fb, params)
        for tag, m in masks.items():
            ok = m & (gt > 0) & (depth > 0)  # SGM's valid pixels
            if ok.sum() < 5:
                continue
            refused += tag not in done
            # each against the truth over the pixels it gives a depth for (the plane covers the mask)
            for name, d, sel in (("sgm", depth, ok), ("refined", ref, m & (gt > 0) & (ref > 0))):
                truth = np.median(fb / gt[sel])
                dm = np.median(fb / d[sel])
                err[name].append(dm - truth)
                zerr[name].append(fb / dm - fb / truth)
                if name == "refined" and tag in done:
                    phase.append((int(m.sum()), float(truth), float(dm - truth)))
    out = {"sequence": seq_dir, "masks": len(err["sgm"]), "refused": refused, "phase": phase}
    for name in err:
        e, ez = np.abs(err[name]), np.abs(zerr[name])
        out[name] = {
            "disparity_median_abs_px": float(np.median(e)),
            "disparity_rms_px": float(np.sqrt(np.mean(e**2))),
            "depth_median_abs_m": float(np.median(ez)),
            "depth_rms_m": float(np.sqrt(np.mean(ez**2))),
        }
    return out


def phase_bias(rows, bins: int = 10, split_px: int = 250) -> list[dict]:
    """The refined disparity's signed error by the fractional part of the true disparity, for
    masks under ``split_px`` pixels and the rest: rows (pixels, true disparity px, error px) ->
    [{"masks": "small"|"large", "frac": (lo, hi), "n", "median_px"}] (bins with no mask left out).
    An error that follows the fraction (low just above a whole pixel, high just below the next)
    is pixel locking: estimates pulled toward whole-pixel disparities."""
    A = np.asarray(rows, float).reshape(-1, 3)
    frac = A[:, 1] % 1.0
    out = []
    for kind, sel in (("small", A[:, 0] < split_px), ("large", A[:, 0] >= split_px)):
        for b in range(bins):
            lo, hi = b / bins, (b + 1) / bins
            t = sel & (frac >= lo) & (frac < hi)
            if t.any():
                out.append({"masks": kind, "frac": (lo, hi), "n": int(t.sum()), "median_px": float(np.median(A[t, 2]))})
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m perception.stereo.refine", description=__doc__.split("\n\n")[0])
    ap.add_argument("seq", nargs="+", help="generated sequences with ground truth")
    ap.add_argument("--frame-step", type=int, default=3)
    ap.add_argument("--blur-sigma", type=float, default=RefineParams.blur_sigma_px, help="pre-blur of both images, px")
    ap.add_argument(
        "--by-phase",
        action="store_true",
        help="also the refined error by the true disparity's fractional part, over all the sequences (pixel locking)",
    )
    a = ap.parse_args(argv)
    phase = []
    for s in a.seq:
        r = measure(s, a.frame_step, params=RefineParams(blur_sigma_px=a.blur_sigma))
        phase += r["phase"]
        print(f"{s}: {r['masks']} masks ({r['refused']} kept SGM)")
        for name in ("sgm", "refined"):
            v = r[name]
            px = f"{v['disparity_median_abs_px']:.3f} px (RMS {v['disparity_rms_px']:.3f})"
            m = f"{v['depth_median_abs_m']:.2f} m (RMS {v['depth_rms_m']:.2f})"
            print(f"  {name:8s} disparity error median {px}, depth error median {m}")
    if a.by_phase:
        print("refined disparity error (px, median) by the true disparity's fractional part:")
        for b in phase_bias(phase):
            lo, hi = b["frac"]
            print(f"  {b['masks']:5s} masks  {lo:.1f}-{hi:.1f}  n {b['n']:4d}  {b['median_px']:+.4f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())


# refine_point_depth's arithmetic compiled (OpenCV's remap samples between), the same numbers as
# its numpy form (numpy's float32 sums along each window's row: perception.numeric)
@njit(cache=True, nogil=True, error_model="numpy")
def _window_gradient(big):
    """From windows one pixel larger (float32 (N, side, side)): the windows, their d/du (central
    differences, float32) and its sum of squares per window."""
    N, side = big.shape[0], big.shape[1]
    M = (side - 2) * (side - 2)
    ref, g = np.empty((N, M), np.float32), np.empty((N, M), np.float32)
    h = np.empty(N, np.float32)
    sq = np.empty(M, np.float32)
    half = np.float32(0.5)
    for n in range(N):
        m = 0
        for iy in range(1, side - 1):
            for ix in range(1, side - 1):
                ref[n, m] = big[n, iy, ix]
                g[n, m] = half * (big[n, iy, ix + 1] - big[n, iy, ix - 1])
                sq[m] = g[n, m] * g[n, m]
                m += 1
        h[n] = pairwise_sum(sq, 0, M)
    return ref, g, h


@njit(cache=True, nogil=True, error_model="numpy")
def _right_window(q, act, d, slope, dx, dy):
    """Where the moving points' windows fall in the right image: shifted by their disparity d and
    sheared by the disparity's slope down the rows."""
    n, M = len(act), len(dx)
    x, y = np.empty((n, M)), np.empty((n, M))
    for i in range(n):
        k = act[i]
        for m in range(M):
            x[i, m] = q[k, 0] + dx[m] - d[k] - slope[k] * dy[m]
            y[i, m] = q[k, 1] + dy[m]
    return x, y


@njit(cache=True, nogil=True, error_model="numpy")
def _disparity_step(sampled, act, ref, g, h, d):
    """One Gauss-Newton step of the moving points' disparities d (in place) from their right
    windows (float32); returns the points whose step was at least 0.01 px."""
    n, M = len(act), ref.shape[1]
    ge = np.empty(M, np.float32)
    keep = np.empty(n, np.int64)
    nk = 0
    for i in range(n):
        k = act[i]
        for m in range(M):
            ge[m] = g[k, m] * (sampled[i, m] - ref[k, m])
        step = pairwise_sum(ge, 0, M) / h[k]
        d[k] += step
        if abs(step) >= np.float32(0.01):  # numpy compares float32 steps in float32
            keep[nk] = k
            nk += 1
    return keep[:nk]
