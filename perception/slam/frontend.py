"""Tracking front end: ORB features with stereo depth, flow-guided association, PnP + RANSAC and
Levenberg-Marquardt refinement of the camera pose on SE(3) (paper eq. 2-4).

Frames are in the OpenCV camera convention. ``T_c1_c0`` maps points of camera frame k-1 into
camera frame k (so X_k = X_{k-1} T_c1_c0^-1 in world terms).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from numba import njit

from perception.numeric import huber_weight, pairwise_sum
from perception.stereo.refine import sample_at
from sim.geometry import make_T, so3_exp, so3_log

BORDER = -1  # the tag of a keypoint next to a mask (extract's margin_px): neither background nor target


@dataclass
class Features:
    """Keypoints of one left image: pixel positions (N, 2), ORB descriptors (N, 32) uint8,
    planar depth (N,) m (0 = none), and the instance tag under each (0 = background)."""

    uv: np.ndarray
    desc: np.ndarray
    depth: np.ndarray
    tag: np.ndarray
    track: np.ndarray | None = None  # landmark id of each keypoint (the back end's point tracks)
    gray: np.ndarray | None = None  # the image they came from (uint8), for klt_refine


def extract(left_rgb: np.ndarray, depth_m: np.ndarray, labels: np.ndarray | None, orb, margin_px: int = 0) -> Features:
    """ORB keypoints of the left image with their stereo depth and instance tag. With
    ``margin_px``, background keypoints that near a mask get tag -1 (BORDER): their corner may be
    the target's silhouette, which moves with it."""
    gray = cv2.cvtColor(left_rgb, cv2.COLOR_RGB2GRAY)
    kps, desc = orb.detectAndCompute(gray, None)
    if desc is None or not kps:
        return Features(np.zeros((0, 2)), np.zeros((0, 32), np.uint8), np.zeros(0), np.zeros(0, np.int64))
    uv = np.array([k.pt for k in kps], np.float64)
    ij = np.clip(np.rint(uv).astype(int), 0, [gray.shape[1] - 1, gray.shape[0] - 1])
    d = depth_m[ij[:, 1], ij[:, 0]].astype(np.float64)
    tag = labels[ij[:, 1], ij[:, 0]].astype(np.int64) if labels is not None else np.zeros(len(uv), np.int64)
    if labels is not None and margin_px > 0:
        k = 2 * margin_px + 1
        near = cv2.dilate((labels > 0).astype(np.uint8), np.ones((k, k), np.uint8))
        tag[(tag == 0) & (near[ij[:, 1], ij[:, 0]] > 0)] = BORDER
    return Features(uv, desc, d, tag, gray=gray)


def backproject(K: np.ndarray, uv: np.ndarray, z: np.ndarray) -> np.ndarray:
    return np.column_stack([(uv[:, 0] - K[0, 2]) / K[0, 0] * z, (uv[:, 1] - K[1, 2]) / K[1, 1] * z, z])


def sample_flow(flow: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear sample of a flow field at sub-pixel positions uv (N, 2)."""
    return sample_at(flow, uv[:, 0], uv[:, 1]).reshape(-1, 2).astype(np.float64)


_POPCOUNT = np.unpackbits(np.arange(256, dtype=np.uint8)[:, None], axis=1).sum(1).astype(np.int32)


def flow_matches(prev: Features, cur: Features, flow: np.ndarray, radius: float = 2.5, max_hamming: int = 64):
    """Associate keypoints of k-1 with frame k by the dense flow (eq. 4): each predicted position
    C_{k-1} + Phi snaps to the best-matching ORB keypoint of frame k within ``radius`` px if its
    descriptor agrees, else keeps the flow position. Returns (idx_prev, uv_k, idx_cur), idx_cur
    the keypoint of frame k each one snapped to (-1: it kept the flow position)."""
    pred = prev.uv + sample_flow(flow, prev.uv)
    H, W = flow.shape[:2]
    inside = (pred[:, 0] >= 0) & (pred[:, 0] <= W - 1) & (pred[:, 1] >= 0) & (pred[:, 1] <= H - 1)
    idx = np.flatnonzero(inside)
    uv = pred[idx].copy()
    cur_idx = np.full(len(idx), -1)
    if len(cur.uv) and len(idx):
        cur_uv = np.ascontiguousarray(cur.uv, np.float64)
        desc_pred, desc_cur = np.ascontiguousarray(prev.desc[idx]), np.ascontiguousarray(cur.desc)
        best, ham = _snap(uv, cur_uv, desc_pred, desc_cur, float(radius), _POPCOUNT)
        hit = (best >= 0) & (ham <= max_hamming)
        uv[hit] = cur_uv[best[hit]]
        cur_idx[hit] = best[hit]
    return idx, uv, cur_idx


@njit(cache=True, nogil=True, error_model="numpy")
def _snap(pred, cur_uv, desc_pred, desc_cur, radius, popcount):
    """Per prediction, the keypoint within ``radius`` px (squared distance <= radius^2, as
    scipy's ball query had it) of least Hamming distance to its descriptor, the lowest index on a
    tie, and that distance; -1 where none is that near. The keypoints are bucketed on a grid of
    radius-wide cells: one within the radius lies in the prediction's cell or a neighbour."""
    n, m = pred.shape[0], cur_uv.shape[0]
    best = np.full(n, -1, np.int64)
    ham = np.full(n, 1 << 30, np.int64)
    if m == 0:
        return best, ham
    x0, y0 = cur_uv[:, 0].min(), cur_uv[:, 1].min()
    gw = int((cur_uv[:, 0].max() - x0) / radius) + 1
    gh = int((cur_uv[:, 1].max() - y0) / radius) + 1
    cell = np.empty(m, np.int64)
    for j in range(m):
        cell[j] = int((cur_uv[j, 1] - y0) / radius) * gw + int((cur_uv[j, 0] - x0) / radius)
    order = np.argsort(cell, kind="mergesort")  # by cell, then index
    start = np.zeros(gw * gh + 1, np.int64)
    for j in range(m):
        start[cell[j] + 1] += 1
    for c in range(gw * gh):
        start[c + 1] += start[c]
    r2 = radius * radius
    for i in range(n):
        cx = int(math.floor((pred[i, 0] - x0) / radius))
        cy = int(math.floor((pred[i, 1] - y0) / radius))
        for yy in range(max(cy - 1, 0), min(cy + 2, gh)):
            for xx in range(max(cx - 1, 0), min(cx + 2, gw)):
                c = yy * gw + xx
                for t in range(start[c], start[c + 1]):
                    j = order[t]
                    dx, dy = pred[i, 0] - cur_uv[j, 0], pred[i, 1] - cur_uv[j, 1]
                    if dx * dx + dy * dy > r2:
                        continue
                    h = 0
                    for b in range(desc_cur.shape[1]):
                        h += popcount[desc_cur[j, b] ^ desc_pred[i, b]]
                    if h < ham[i] or (h == ham[i] and j < best[i]):
                        ham[i], best[i] = h, j
    return best, ham


def flow_jacobian(flow: np.ndarray, uv: np.ndarray, step_px: float = 2.0, jump_px: float = 0.05) -> np.ndarray:
    """(N, 2, 2) Jacobian d flow_i / d x_j of a dense flow at uv (N, 2): central differences,
    except where the flow jumps (its two one-sided differences over step_px disagree by more
    than jump_px of flow): there the one of smaller magnitude, or zero where they disagree in
    sign (a minmod limiter), that is the slope of the surface under uv rather than the jump
    between two surfaces.

    Most keypoints sit on a silhouette (a rock or bush against the ground far behind). With
    central differences everywhere the jump became the warp: on convoy seed 13 (ground-truth
    depth and flow, frames 44-56) LK put those keypoints 0.071 px (mean) short of their true
    motion of ~2.5 px along the camera's translation and the trajectory came out 0.11 % short;
    limited, 0.004 px (a throwaway script against the exact projections). The limiter
    everywhere instead biases the warp of a smooth but curved flow (it takes the flatter side):
    on air-threat's fast, far views the rotation then drifted more on 5 of 6 sequences. GT
    priors, the 24 sequences of `eval.sweep` (runs/evalset, runs/holdout), central / limited
    everywhere / limited at jumps of 0.05 px / 0.1 px: median ATE 7.0 / 4.3 / 4.2 / 4.7 mm,
    mean 19.4 / 23.1 / 18.4 / 18.5 mm, median rotation drift over the 60 frames 0.18 / 0.12 /
    0.11 / 0.11 deg (air-threat's 0.47 / 0.59 / 0.38 / 0.38 deg)."""
    c = sample_flow(flow, uv)
    cols = []
    for d in (np.array([step_px, 0.0]), np.array([0.0, step_px])):
        fwd = (sample_flow(flow, uv + d) - c) / step_px
        bwd = (c - sample_flow(flow, uv - d)) / step_px
        limited = np.where(np.sign(fwd) == np.sign(bwd), np.sign(fwd) * np.minimum(np.abs(fwd), np.abs(bwd)), 0.0)
        jump = np.abs(fwd - bwd) * step_px > jump_px
        cols.append(np.where(jump, limited, 0.5 * (fwd + bwd)))
    return np.stack(cols, axis=2)


def klt_refine(
    prev_gray: np.ndarray,
    cur_gray: np.ndarray,
    uv0: np.ndarray,
    uv1: np.ndarray,
    win_px: int = 9,
    max_px: float = 1.5,
    warp: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """(uv, ok): uv1 (N, 2), the positions in the current image of the points uv0 of the
    previous one, moved to where Lucas-Kanade on a win_px window (one level, started at uv1) puts
    them; ok (N,) bool, where it did. A dense flow is smooth by design and shrinks the motion of a
    textured point; DIS flow left the trajectory of the CI gate's `default` (30 frames) 0.37 %
    short. A point whose LK fails or moves more than max_px keeps uv1 (ok False).

    ``warp`` (N, 2, 2): the local affine map of each point's neighbourhood from the previous
    image into the current one (I + the flow's Jacobian, ``flow_jacobian``); the window is
    compared through it. A patch grows as the camera nears it, and a translation-only match
    follows the texture outwards: on convoy, OpenCV's LK put background keypoints 0.019 px
    (median) beyond their true motion of ~5.6 px, and with ground-truth depth the trajectory came
    out up to 0.5 % long; through the warp 0.011 px, and the median error 0.156 -> 0.131 px (a
    throwaway script against the ground-truth flow)."""
    if len(uv0) == 0:
        return uv1, np.zeros(0, bool)
    if warp is not None:
        out, ok = _warped_lk(prev_gray, cur_gray, uv0, uv1, warp, win_px // 2)
    else:
        p0 = uv0.astype(np.float32).reshape(-1, 1, 2)
        p1 = uv1.astype(np.float32).reshape(-1, 1, 2).copy()
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 0.01)
        out, st, _ = cv2.calcOpticalFlowPyrLK(
            prev_gray,
            cur_gray,
            p0,
            p1,
            winSize=(win_px, win_px),
            maxLevel=0,
            flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
            criteria=crit,
        )
        out = out.reshape(-1, 2).astype(np.float64)
        ok = st.ravel() == 1
    ok = ok & np.all(np.isfinite(out), 1) & (np.linalg.norm(out - uv1, axis=1) < max_px)
    res = uv1.astype(np.float64).copy()
    res[ok] = out[ok]
    return res, ok


def _warped_lk(
    prev_gray: np.ndarray,
    cur_gray: np.ndarray,
    uv0: np.ndarray,
    uv1: np.ndarray,
    warp: np.ndarray,
    radius: int,
    iters: int = 10,
) -> tuple[np.ndarray, np.ndarray]:
    """Gauss-Newton on each point's translation, the (2 radius + 1)^2 window of the previous image
    at uv0 against the current image at uv1 + warp (offsets). The Jacobian is the previous
    window's gradient carried through the warp (inverse compositional), so each step samples
    the current image once. Returns (uv (N, 2), converged)."""
    I0 = prev_gray.astype(np.float32)
    I1 = cur_gray.astype(np.float32)
    a = np.arange(-radius - 1, radius + 2, dtype=np.float64)  # one pixel more for the gradient
    ox, oy = (g.ravel() for g in np.meshgrid(a, a))
    side = len(a)
    big = sample_at(I0, uv0[:, :1] + ox[None], uv0[:, 1:] + oy[None]).reshape(-1, side, side)
    warp = np.ascontiguousarray(warp, np.float64)
    ref, jx, jy, hxx, hxy, hyy, ok, safe, wx, wy = _lk_prepare(np.ascontiguousarray(big), warp, radius)
    p = uv1.astype(np.float64).copy()
    act = np.flatnonzero(ok)  # the points still moving
    for _ in range(iters):
        x, y = _lk_at(p, act, wx, wy)
        act = _lk_step(sample_at(I1, x, y), act, ref, jx, jy, hxx, hxy, hyy, safe, p)
        if not len(act):
            break
    return p, ok


# _warped_lk's arithmetic compiled (the images are sampled by OpenCV's remap between), the same
# numbers as its numpy form (numpy's sums along each window's row: perception.numeric)
@njit(cache=True, nogil=True, error_model="numpy")
def _lk_prepare(big, warp, radius):
    """Per point, from its previous window one pixel larger (big, float32 (N, side, side)) and its
    warp (N, 2, 2): the window (ref), the current image's gradient through the warp (jx, jy: the
    previous one's central differences times A^-T), the Gauss-Newton matrix (hxx, hxy, hyy), where
    it can be inverted (ok: det > 1e-6; safe: det there, else 1) and the warped offsets (wx, wy)."""
    N, side = big.shape[0], big.shape[1]
    M = (side - 2) * (side - 2)
    ref = np.empty((N, M), np.float32)
    jx, jy, wx, wy = np.empty((N, M)), np.empty((N, M)), np.empty((N, M)), np.empty((N, M))
    hxx, hxy, hyy, safe = np.empty(N), np.empty(N), np.empty(N), np.empty(N)
    ok = np.empty(N, np.bool_)
    half = np.float32(0.5)
    xx, xy, yy = np.empty(M), np.empty(M), np.empty(M)
    for n in range(N):
        a00, a01, a10, a11 = warp[n, 0, 0], warp[n, 0, 1], warp[n, 1, 0], warp[n, 1, 1]
        det_a = a00 * a11 - a01 * a10
        i0, i1, i2, i3 = a11 / det_a, -a01 / det_a, -a10 / det_a, a00 / det_a
        m = 0
        for iy in range(1, side - 1):
            for ix in range(1, side - 1):
                ref[n, m] = big[n, iy, ix]
                gx = half * (big[n, iy, ix + 1] - big[n, iy, ix - 1])
                gy = half * (big[n, iy + 1, ix] - big[n, iy - 1, ix])
                jx[n, m] = i0 * gx + i2 * gy
                jy[n, m] = i1 * gx + i3 * gy
                ox, oy = float(ix - radius - 1), float(iy - radius - 1)
                wx[n, m] = a00 * ox + a01 * oy
                wy[n, m] = a10 * ox + a11 * oy
                xx[m], xy[m], yy[m] = jx[n, m] * jx[n, m], jx[n, m] * jy[n, m], jy[n, m] * jy[n, m]
                m += 1
        hxx[n], hxy[n], hyy[n] = pairwise_sum(xx, 0, M), pairwise_sum(xy, 0, M), pairwise_sum(yy, 0, M)
        det = hxx[n] * hyy[n] - hxy[n] * hxy[n]
        ok[n] = det > 1e-6
        safe[n] = det if ok[n] else 1.0
    return ref, jx, jy, hxx, hxy, hyy, ok, safe, wx, wy


@njit(cache=True, nogil=True, error_model="numpy")
def _lk_at(p, act, wx, wy):
    """Where the moving points' windows fall in the current image: p + the warped offsets."""
    n, M = len(act), wx.shape[1]
    x, y = np.empty((n, M)), np.empty((n, M))
    for i in range(n):
        k = act[i]
        for m in range(M):
            x[i, m] = p[k, 0] + wx[k, m]
            y[i, m] = p[k, 1] + wy[k, m]
    return x, y


@njit(cache=True, nogil=True, error_model="numpy")
def _lk_step(sampled, act, ref, jx, jy, hxx, hxy, hyy, safe, p):
    """One Gauss-Newton step of the moving points from their windows sampled in the current image
    (float32 (len(act), M)): p moves in place; the points whose step was at least 0.01 px (OpenCV's
    LK stops at the same) are returned, to move again."""
    n, M = len(act), ref.shape[1]
    ex, ey = np.empty(M), np.empty(M)
    keep = np.empty(n, np.int64)
    nk = 0
    for i in range(n):
        k = act[i]
        for m in range(M):
            e = sampled[i, m] - ref[k, m]
            ex[m], ey[m] = jx[k, m] * e, jy[k, m] * e
        bx, by = -pairwise_sum(ex, 0, M), -pairwise_sum(ey, 0, M)
        sx = (hyy[k] * bx - hxy[k] * by) / safe[k]
        sy = (hxx[k] * by - hxy[k] * bx) / safe[k]
        p[k, 0] += sx
        p[k, 1] += sy
        if max(abs(sx), abs(sy)) >= 0.01:
            keep[nk] = k
            nk += 1
    return keep[:nk]


def descriptor_matches(prev: Features, cur: Features, ratio: float = 0.8):
    """Brute-force Hamming matching with Lowe's ratio test (the no-flow path)."""
    if len(prev.uv) < 2 or len(cur.uv) < 2:
        return np.zeros(0, int), np.zeros((0, 2)), np.zeros(0, int)
    bf = cv2.BFMatcher(cv2.NORM_HAMMING)
    pairs = bf.knnMatch(prev.desc, cur.desc, k=2)
    idx, uv, ci = [], [], []
    for p in pairs:
        if len(p) == 2 and p[0].distance < ratio * p[1].distance:
            idx.append(p[0].queryIdx)
            uv.append(cur.uv[p[0].trainIdx])
            ci.append(p[0].trainIdx)
    return np.array(idx, int), np.array(uv, float).reshape(-1, 2), np.array(ci, int)


def pnp(
    K: np.ndarray,
    P: np.ndarray,
    uv: np.ndarray,
    T_guess: np.ndarray | None = None,
    reproj_px: float = 2.0,
    iters: int = 200,
    seed: int = 0,
    inlier_sigmas: float = 0.0,
    min_inlier_px: float = 0.05,
):
    """T (4x4, maps P's frame into the camera) and inlier mask from 3D points P (N, 3) and their
    pixels uv (N, 2): RANSAC on P3P, then LM refinement on the inliers. With ``inlier_sigmas``
    the inliers are then those within that many robust sigmas of the fit (1.4826 times the median
    residual, at least ``min_inlier_px``), and LM runs again on them: points whose depth or match
    errs by a few tenths of a pixel (a keypoint on a silhouette, whose depth is the one side's
    and whose motion the other's) are well inside the RANSAC threshold and bias the motion."""
    if len(P) < 6:
        return None, np.zeros(len(P), bool)
    cv2.setRNGSeed(seed)
    guess = T_guess is not None
    rvec = cv2.Rodrigues(T_guess[:3, :3])[0] if guess else None
    tvec = T_guess[:3, 3].reshape(3, 1).copy() if guess else None
    ok, rvec, tvec, inl = cv2.solvePnPRansac(
        P.astype(np.float64),
        uv.astype(np.float64),
        K,
        None,
        rvec,
        tvec,
        useExtrinsicGuess=guess,
        iterationsCount=iters,
        reprojectionError=reproj_px,
        confidence=0.999,
        flags=cv2.SOLVEPNP_ITERATIVE if guess else cv2.SOLVEPNP_AP3P,
    )
    if not ok or inl is None or len(inl) < 6:
        return None, np.zeros(len(P), bool)
    mask = np.zeros(len(P), bool)
    mask[inl.ravel()] = True
    T = make_T(cv2.Rodrigues(rvec)[0], tvec.ravel())
    T = refine_lm(K, P[mask], uv[mask], T)
    err = reprojection_errors(K, P, uv, T)
    if inlier_sigmas > 0:
        tau = inlier_threshold(err[mask], inlier_sigmas, reproj_px, min_inlier_px)
        tight = err < tau
        if tight.sum() >= 12:
            T = refine_lm(K, P[tight], uv[tight], T)
            return T, reprojection_errors(K, P, uv, T) < tau
    return T, err < reproj_px


def inlier_threshold(
    inlier_err: np.ndarray, inlier_sigmas: float, reproj_px: float, min_inlier_px: float = 0.05
) -> float:
    """pnp's inlier bound (px): ``inlier_sigmas`` robust sigmas (1.4826 times the median) of the
    fit's inlier residuals, within [min_inlier_px, reproj_px]; reproj_px when inlier_sigmas is 0."""
    if inlier_sigmas <= 0 or len(inlier_err) == 0:
        return reproj_px
    return min(max(inlier_sigmas * 1.4826 * float(np.median(inlier_err)), min_inlier_px), reproj_px)


def reprojection_errors(K, P, uv, T) -> np.ndarray:
    X = P @ T[:3, :3].T + T[:3, 3]
    z = np.maximum(X[:, 2], 1e-6)
    proj = np.column_stack([K[0, 0] * X[:, 0] / z + K[0, 2], K[1, 1] * X[:, 1] / z + K[1, 2]])
    e = np.linalg.norm(proj - uv, axis=1)
    return np.where(X[:, 2] > 1e-6, e, np.inf)


def refine_lm(K, P, uv, T, iters: int = 10, huber_px: float = 1.5, prior: tuple | None = None) -> np.ndarray:
    """Levenberg-Marquardt on SE(3), left-perturbation T <- Exp(xi) T, Huber-weighted pixel errors.
    ``prior``: optional (T_prior, information 6x6 on (rho, phi)) pulling the pose towards T_prior
    (the IMU prediction). Compiled (``_lm``): the normal equations and the cost summed point by
    point; against its numpy form (2N x 6 products) the pose agrees to 1e-9
    (tests/unit/test_slam_parts.py)."""
    P, uv = np.ascontiguousarray(P, np.float64), np.ascontiguousarray(uv, np.float64)
    cam = (float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), float(huber_px))
    Tp, info = (np.eye(4), np.zeros((6, 6))) if prior is None else prior
    Tp, info = np.ascontiguousarray(Tp, np.float64), np.ascontiguousarray(info, np.float64)
    return _lm(P, uv, np.ascontiguousarray(T, np.float64), *cam, int(iters), Tp, info, prior is not None)


@njit(cache=True, nogil=True, error_model="numpy")
def _lm(P, uv, T, fx, fy, cx, cy, huber_px, iters, Tp, info, has_prior):
    """refine_lm compiled, each step as numpy took it."""
    lam = 1e-3
    for _ in range(iters):
        H, g, cost = _lm_system(P, uv, T[:3, :3], T[:3, 3], fx, fy, cx, cy, huber_px)
        if has_prior:
            d = _se3_log(Tp @ _inv_T(T))  # error of T w.r.t. the prior, left-perturbation
            H = H + info
            g = g - info @ d
            cost += d @ (info @ d)
        A = H.copy()
        for a in range(6):
            A[a, a] += lam * (H[a, a] + 1e-9)
        xi = np.linalg.solve(A, -g)
        T_new = _se3_exp(xi) @ T
        c_new = _lm_cost(P, uv, T_new[:3, :3], T_new[:3, 3], fx, fy, cx, cy, huber_px)
        if has_prior:
            d = _se3_log(Tp @ _inv_T(T_new))
            c_new += d @ (info @ d)
        if c_new < cost:
            T, lam = T_new, lam * 0.3
            if math.sqrt(np.sum(xi * xi)) < 1e-9:  # nanometres, nanoradians: converged
                break
        else:
            lam *= 10
    return T


@njit(cache=True, nogil=True, error_model="numpy")
def _inv_T(T):
    out = np.eye(4)
    R = T[:3, :3].T.copy()
    out[:3, :3] = R
    out[:3, 3] = -(R @ T[:3, 3].copy())
    return out


@njit(cache=True, nogil=True, error_model="numpy")
def _skew3(a):
    return np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])


@njit(cache=True, nogil=True, error_model="numpy")
def _V(phi):
    """V(phi) of SE(3) (_left_jacobian)."""
    th = math.sqrt(phi[0] * phi[0] + phi[1] * phi[1] + phi[2] * phi[2])
    if th < 1e-9:
        return np.eye(3)
    A = _skew3(phi / th)
    return np.eye(3) + (1 - math.cos(th)) / th * A + (th - math.sin(th)) / th * (A @ A)


@njit(cache=True, nogil=True, error_model="numpy")
def _se3_exp(xi):
    """se3_exp compiled: (rho, phi) -> 4x4."""
    T = np.eye(4)
    phi = xi[3:].copy()
    th = math.sqrt(phi[0] * phi[0] + phi[1] * phi[1] + phi[2] * phi[2])
    if th < 1e-12:
        T[:3, :3] = np.eye(3) + _skew3(phi)
    else:
        A = _skew3(phi / th)
        T[:3, :3] = np.eye(3) + math.sin(th) * A + (1 - math.cos(th)) * (A @ A)
    T[:3, 3] = _V(phi) @ xi[:3].copy()
    return T


@njit(cache=True, nogil=True, error_model="numpy")
def _se3_log(T):
    """se3_log compiled (sim.geometry.so3_log's rotation vector, robust near pi)."""
    R = T[:3, :3]
    v = 0.5 * np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    s = math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    c = 0.5 * (R[0, 0] + R[1, 1] + R[2, 2] - 1.0)
    th = math.atan2(s, c)
    phi = v * (th / max(s, 1e-300) if s > 1e-12 else 1.0)
    if s < 1e-2 and c < 0:  # near pi: the axis from the symmetric part, its sign from v
        A = (0.5 * (R + R.T) - c * np.eye(3)) / (1.0 - c)
        k = int(np.argmax(np.diag(A).copy()))
        axis = A[:, k] / math.sqrt(max(A[k, k], 1e-300))
        axis = axis / math.sqrt(np.sum(axis * axis))
        if axis @ v < 0:
            axis = -axis
        phi = th * axis
    out = np.empty(6)
    out[:3] = np.linalg.solve(_V(phi), T[:3, 3].copy())
    out[3:] = phi
    return out


@njit(cache=True, nogil=True, error_model="numpy")
def _pixel_error(R, t, P, uv, i, fx, fy, cx, cy):
    """Point i of P moved by (R, t) into the camera, and its pixel error against uv[i] (inf where
    the point is not more than 1e-6 m in front)."""
    x = R[0, 0] * P[i, 0] + R[0, 1] * P[i, 1] + R[0, 2] * P[i, 2] + t[0]
    y = R[1, 0] * P[i, 0] + R[1, 1] * P[i, 1] + R[1, 2] * P[i, 2] + t[1]
    z = R[2, 0] * P[i, 0] + R[2, 1] * P[i, 1] + R[2, 2] * P[i, 2] + t[2]
    if not z > 1e-6:
        return x, y, z, np.inf, np.inf
    return x, y, z, fx * x / z + cx - uv[i, 0], fy * y / z + cy - uv[i, 1]


@njit(cache=True, nogil=True, error_model="numpy")
def _lm_system(P, uv, R, t, fx, fy, cx, cy, huber_px):
    """refine_lm's Gauss-Newton system at (R, t): H = sum w J^T J, g = sum w J^T r over the points
    more than 1 mm in front (J: pixel_jacobian's rows, r: the pixel error, w: Huber on its norm)
    and the cost sum w |r|^2."""
    H, g = np.zeros((6, 6)), np.zeros(6)
    cost = 0.0
    J = np.empty((2, 6))
    for i in range(P.shape[0]):
        x, y, z, ru, rv = _pixel_error(R, t, P, uv, i, fx, fy, cx, cy)
        if not z > 1e-3:
            continue
        n = math.sqrt(ru * ru + rv * rv)
        w = huber_weight(n, huber_px)
        iz = 1.0 / z
        xz, yz = x * iz, y * iz
        J[0, 0], J[0, 1], J[0, 2] = fx * iz, 0.0, -fx * xz * iz
        J[0, 3], J[0, 4], J[0, 5] = -fx * xz * yz, fx * (1 + xz * xz), -fx * yz
        J[1, 0], J[1, 1], J[1, 2] = 0.0, fy * iz, -fy * yz * iz
        J[1, 3], J[1, 4], J[1, 5] = -fy * (1 + yz * yz), fy * xz * yz, fy * xz
        for a in range(6):
            g[a] += w * (J[0, a] * ru + J[1, a] * rv)
            for b in range(a, 6):
                H[a, b] += w * (J[0, a] * J[0, b] + J[1, a] * J[1, b])
        cost += w * n * n
    for a in range(6):
        for b in range(a):
            H[a, b] = H[b, a]
    return H, g, cost


@njit(cache=True, nogil=True, error_model="numpy")
def _lm_cost(P, uv, R, t, fx, fy, cx, cy, huber_px):
    """The Huber cost sum w e^2 of the pixel errors e of the points in front of the camera."""
    cost = 0.0
    for i in range(P.shape[0]):
        _, _, _, ru, rv = _pixel_error(R, t, P, uv, i, fx, fy, cx, cy)
        e = math.sqrt(ru * ru + rv * rv)
        if math.isfinite(e):  # in front of the camera
            cost += huber_weight(e, huber_px) * e * e
    return cost


def pixel_jacobian(K: np.ndarray, X: np.ndarray) -> np.ndarray:
    """(N, 2, 6) d pixel / d xi of camera-frame points X (N, 3) under the left perturbation
    X <- X + rho + phi x X, xi = (rho, phi) (d X / d phi = -[X]x)."""
    fx, fy = K[0, 0], K[1, 1]
    iz = 1.0 / X[:, 2]
    xz, yz = X[:, 0] * iz, X[:, 1] * iz
    J = np.empty((len(X), 2, 6))
    J[:, 0, 0], J[:, 0, 1], J[:, 0, 2] = fx * iz, 0.0, -fx * xz * iz
    J[:, 0, 3], J[:, 0, 4], J[:, 0, 5] = -fx * xz * yz, fx * (1 + xz * xz), -fx * yz
    J[:, 1, 0], J[:, 1, 1], J[:, 1, 2] = 0.0, fy * iz, -fy * yz * iz
    J[:, 1, 3], J[:, 1, 4], J[:, 1, 5] = -fy * (1 + yz * yz), fy * xz * yz, fy * xz
    return J


def _left_jacobian(phi: np.ndarray) -> np.ndarray:
    """V(phi) of SE(3): the translation part of Exp((rho, phi)) is V rho."""
    th = np.linalg.norm(phi)
    if th < 1e-9:
        return np.eye(3)
    A = _skew(phi / th)
    return np.eye(3) + (1 - np.cos(th)) / th * A + (th - np.sin(th)) / th * (A @ A)


def se3_exp(xi: np.ndarray) -> np.ndarray:
    """(rho, phi) -> 4x4 rigid transform."""
    return make_T(so3_exp(xi[3:]), _left_jacobian(xi[3:]) @ xi[:3])


def se3_log(T: np.ndarray) -> np.ndarray:
    """4x4 rigid transform -> (rho, phi)."""
    phi = so3_log(T[:3, :3])
    return np.concatenate([np.linalg.solve(_left_jacobian(phi), T[:3, 3]), phi])


def _skew(v):
    return np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
