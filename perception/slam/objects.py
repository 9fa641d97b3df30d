"""Dynamic objects: the moving-object test by scene flow (eq. 7), persistent tracks, class by
vote, centroid position and velocity in the world frame.

Scene flow of a pixel of frame k-1: its 3D world point from the stereo depth and the camera pose
at k-1, minus the world point of the pixel it flows to at k (depth at k, camera pose at k). A
static structure has zero scene flow. A target is *moving* when more than ``moving_share``
(50 %) of its sampled mask pixels have a scene flow above ``threshold_m`` (0.15 m per frame
interval, i.e. 1.5 m/s at 10 Hz; the paper's 0.15 with its unit made explicit). Stereo depth is
noisy (sigma_z = z^2 sigma_d / (f b), about 2 m at 40 m here), so the component of the scene flow
along the viewing ray must also exceed three times its noise; across the ray the flow is precise.

Position: a first estimate from the target's visible 3D points (their depth from the mask's
fitted disparity plane, perception/stereo/refine.py), the centre of their box pushed back along
the viewing direction by half the class's typical depth (the visible surface is in front of the
rigid-body centre) and corrected by the learned per-class offsets (shapes.py); then the class's
whole body fitted to the mask (bodies.py). Filtered per track by a constant-velocity Kalman
filter (velocity zero while the target is static; a body fit is trusted more across the viewing
ray than along it); the filter's velocity is the target's velocity. The global map gets the
states smoothed backwards over a fixed lag (LagSmoother, RTS), and a parked target the place its
settled heading's body fits triangulate, all of them at once (StaticLandmarks).
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import linear_sum_assignment  # here, not in the first frame's timing (1 s)

from perception.slam.frontend import sample_flow
from perception.stereo.refine import bbox

#: typical half size (m) of each class seen from the side: the visible surface's offset from the centre
HALF_DEPTH_M = {1: 1.3, 2: 1.7, 3: 1.3, 4: 1.0, 5: 0.4, 6: 0.9, 7: 1.3, 8: 1.25}


CHI2_3DOF_999 = 16.3  # the chi-square of 3 degrees of freedom at 99.9 %: a gate on 3D innovations


@dataclass
class Track:
    id: int
    votes: Counter = field(default_factory=Counter)
    last_mask: np.ndarray | None = None
    last_frame: int = -1
    filter: CVFilter | None = None
    hits: int = 0  # position measurements the filter took
    yaw: float | None = None  # heading (rad, world) the body fit uses
    heading: object | None = None  # bodies.HeadingSearch while the heading is being searched
    flip: list = field(default_factory=list)  # (the heading's fit cost, the half turn's) per view
    research: object | None = None  # bodies.HeadingSearch run again on a grown mask, while it runs
    rebased: bool = False  # the second search turned its heading this frame: its filter is to forget its place
    # while no mask of its own matches it: its last mask carried on by each frame's flow (where a
    # merged mask may hold its pixels; SLAM's _split_merged parts such a mask by it)
    ghost: np.ndarray | None = None
    young_rows: list = field(default_factory=list)  # its rows while not yet confirmed (SlamConfig.young_restart)
    # the class it takes instead of its votes' (SLAM sets it: a target seen flying high above the
    # ground that its masks call a ground vehicle; SlamConfig.airborne_height_m)
    aloft: int | None = None

    @property
    def class_id(self) -> int:
        return self.aloft if self.aloft is not None else self.votes.most_common(1)[0][0]


def _nonzero(mask: np.ndarray, depth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rows and columns of the mask's pixels with depth (row-major), found in its bounding box."""
    box = bbox(mask)
    if box is None:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    y0, y1, x0, x1 = box
    ys, xs = np.nonzero(mask[y0:y1, x0:x1] & (depth[y0:y1, x0:x1] > 0))
    return ys + y0, xs + x0


def scene_flow_points(
    mask: np.ndarray,
    depth0: np.ndarray,
    depth1: np.ndarray,
    flow: np.ndarray,
    K: np.ndarray,
    T_w_c0: np.ndarray,
    T_w_c1: np.ndarray,
    max_pixels: int = 400,
    rng=None,
) -> tuple[np.ndarray, np.ndarray] | None:
    """World points of a mask at t (depth0) and where the flow carries them at t+1 (depth1):
    (P0, P1), each (N, 3); None when fewer than 10 pixels have depth at both ends."""
    ys, xs = _nonzero(mask, depth0)
    if len(xs) < 10:
        return None
    if len(xs) > max_pixels:
        sel = (rng or np.random.default_rng(0)).choice(len(xs), max_pixels, replace=False)
        ys, xs = ys[sel], xs[sel]
    uv0 = np.column_stack([xs, ys]).astype(np.float64)
    uv1 = uv0 + sample_flow(flow, uv0)
    H, W = depth1.shape
    inside = (uv1[:, 0] >= 0) & (uv1[:, 0] <= W - 1) & (uv1[:, 1] >= 0) & (uv1[:, 1] <= H - 1)
    ij = np.clip(np.rint(uv1).astype(int), 0, [W - 1, H - 1])
    z1 = depth1[ij[:, 1], ij[:, 0]]
    ok = inside & (z1 > 0)
    if ok.sum() < 10:
        return None
    z0 = depth0[ys[ok], xs[ok]]

    def world(uv, z, T):
        P = np.column_stack([(uv[:, 0] - K[0, 2]) / K[0, 0] * z, (uv[:, 1] - K[1, 2]) / K[1, 1] * z, z])
        return P @ T[:3, :3].T + T[:3, 3]

    return world(uv0[ok], z0, T_w_c0), world(uv1[ok], z1[ok], T_w_c1)


def flow_velocity(points: tuple[np.ndarray, np.ndarray], dt: float, max_speed: float) -> np.ndarray | None:
    """A target's velocity (world, m/s) from its scene flow over ``dt`` s: the median, axis by
    axis, of its points' displacements (``scene_flow_points``' (P0, P1)), or None when that is
    faster than ``max_speed`` over the ground (m/s): the flow then carried most of the pixels off
    the target, onto a background metres or tens of metres away."""
    P0, P1 = points
    v = np.median(P1 - P0, axis=0) / max(dt, 1e-9)
    return v if np.hypot(v[0], v[1]) <= max_speed else None


def scene_flow_moving(
    mask: np.ndarray,
    depth0: np.ndarray,
    depth1: np.ndarray,
    flow: np.ndarray,
    K: np.ndarray,
    T_w_c0: np.ndarray,
    T_w_c1: np.ndarray,
    threshold_m: float = 0.15,
    share: float = 0.5,
    max_pixels: int = 400,
    rng=None,
    baseline_m: float = 0.0,
    disparity_sigma_px: float = 0.25,
    points: tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[bool | None, float]:
    """(moving, share of pixels above the threshold) of one mask; None when too few pixels have
    depth at both ends. ``points``: the (P0, P1) of scene_flow_points, when already computed."""
    pts = points or scene_flow_points(mask, depth0, depth1, flow, K, T_w_c0, T_w_c1, max_pixels, rng)
    if pts is None:
        return None, 0.0
    P0, P1 = pts
    d = P1 - P0  # scene flow (eq. 7), world frame, m per frame interval
    # stereo measures depth far less precisely than the image position: split the scene flow into
    # its part along the viewing ray and across it, and hold the ray part to the depth noise
    ray = P1 - T_w_c1[:3, 3]
    ray /= np.linalg.norm(ray, axis=1, keepdims=True)
    along_signed = (d * ray).sum(1)
    across = np.linalg.norm(d - along_signed[:, None] * ray, axis=1)
    z = np.maximum(((P0 - T_w_c0[:3, 3]) @ T_w_c0[:3, 2]), ((P1 - T_w_c1[:3, 3]) @ T_w_c1[:3, 2]))
    sigma_z = z * z * disparity_sigma_px / (K[0, 0] * baseline_m) if baseline_m > 0 else np.zeros_like(z)
    exceed = (across > threshold_m) | (np.abs(along_signed) > np.maximum(threshold_m, 3.0 * np.sqrt(2.0) * sigma_z))
    s = float(exceed.mean())
    return s > share, s


def kabsch(P: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """The rigid motion H (4x4) minimising sum |H P_i - Q_i|^2."""
    cp, cq = P.mean(0), Q.mean(0)
    U, _, Vt = np.linalg.svd((P - cp).T @ (Q - cq))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    H = np.eye(4)
    H[:3, :3], H[:3, 3] = R, cq - R @ cp
    return H


def object_motion(
    P0: np.ndarray, P1: np.ndarray, threshold_m: float = 0.5, iterations: int = 48, rng=None
) -> tuple[np.ndarray, np.ndarray] | None:
    """An object's SE(3) motion in the world, ^kH_(k-1) with P1 ~ H P0 (eq. 5-6: the points of its
    mask at k-1 and where the flow carries them at k), by 3-point RANSAC and a Kabsch refit on the
    inliers. Returns (H, inlier mask) or None when fewer than 6 points agree."""
    n = len(P0)
    if n < 6:
        return None
    rng = rng or np.random.default_rng(0)
    best = None
    for _ in range(iterations):
        idx = rng.choice(n, 3, replace=False)
        H = kabsch(P0[idx], P1[idx])
        inl = np.linalg.norm(P0 @ H[:3, :3].T + H[:3, 3] - P1, axis=1) < threshold_m
        if best is None or inl.sum() > best.sum():
            best = inl
    if best.sum() < 6:
        return None
    H = kabsch(P0[best], P1[best])
    return H, best


def centroid(mask: np.ndarray, depth: np.ndarray, K: np.ndarray, T_w_c: np.ndarray, class_id: int):
    """World position of the target's centre from its visible points, or None: the centre of the
    5-95 % box of the visible points, pushed back horizontally along the viewing direction by half
    the class's typical depth (the camera sees the near side)."""
    ys, xs = _nonzero(mask, depth)
    if len(xs) < 5:
        return None
    z = depth[ys, xs]
    zm = np.median(z)
    keep = np.abs(z - zm) < max(3.0, 0.15 * zm)  # drop background leaking through the mask edge
    if keep.sum() < 5:
        return None
    P = np.column_stack([(xs[keep] - K[0, 2]) / K[0, 0] * z[keep], (ys[keep] - K[1, 2]) / K[1, 1] * z[keep], z[keep]])
    W = P @ T_w_c[:3, :3].T + T_w_c[:3, 3]
    box = 0.5 * (np.percentile(W, 5, axis=0) + np.percentile(W, 95, axis=0))
    ray = box - T_w_c[:3, 3]
    ray[2] = 0.0
    n = np.linalg.norm(ray)
    return box + (ray / n if n > 1e-6 else ray) * HALF_DEPTH_M.get(class_id, 1.0)


def position_sigma_m(distance_m: float, fx: float, baseline_m: float, disparity_sigma_px: float = 0.25) -> float:
    """Noise of one centroid measurement: the model's error (~1 m) plus a share of the stereo depth
    noise z^2 sigma_d / (f b) (the median over many pixels averages much of it)."""
    return 1.0 + 0.5 * distance_m**2 * disparity_sigma_px / (fx * max(baseline_m, 1e-6))


class CVFilter:
    """Constant-velocity Kalman filter of a target's centre (world, m and m/s)."""

    def __init__(self, p0: np.ndarray, sigma0: float, accel_sigma: float = 2.0, speed_sigma: float = 5.0):
        self.x = np.concatenate([p0, np.zeros(3)])
        self.P = np.diag([sigma0**2] * 3 + [speed_sigma**2] * 3)
        self.speed_var = speed_sigma**2
        self.q = accel_sigma**2
        self.t = None
        self.predicted = None  # (F, x, P) of the last prediction, for the smoother
        self.forget_var = 0.0  # added to the position's prior variance at the next update (forget)

    def predict(self, t: float, forget: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(F, x, P) of the state predicted to time t (s), the filter itself unchanged; with
        ``forget``, a pending ``forget`` loosens the position."""
        dt = max(t - self.t, 1e-6)
        F = np.eye(6)
        F[:3, 3:] = np.eye(3) * dt
        G = np.vstack([np.eye(3) * 0.5 * dt * dt, np.eye(3) * dt])
        P = F @ self.P @ F.T + G @ G.T * self.q
        if forget and self.forget_var > 0:
            P[:3, :3] += np.eye(3) * self.forget_var
        return F, F @ self.x, P

    def forget(self, var: float) -> None:
        """The position measurements so far were of a wrong model of the target (a parked target's
        heading turned out wrong, and with it where its body fit put the centre): at the next
        update the position's prior variance grows by ``var`` (m^2), so the new measurements place
        it. The smoother is not told: the rows of a target held static are one place, and at the
        track's end they all take the new one."""
        self.forget_var = float(var)

    def update(self, t: float, z: np.ndarray, sigma: float, moving: bool | None, cov: np.ndarray | None = None) -> None:
        """moving: the moving test's verdict (None = not tested yet: the velocity stays free);
        cov: the measurement's 3x3 covariance (default sigma^2 I)."""
        F = None
        if self.t is not None:
            F, self.x, self.P = self.predict(t, forget=False)
        stops = moving is False and getattr(self, "_was_moving", True)  # its velocity was free until now
        plain = (F, self.x.copy(), self.P.copy()) if F is not None and moving is False and not stops else None
        self.t = t
        if moving and not getattr(self, "_was_moving", True):  # it started to move: free the velocity
            self.P[3:, 3:] = np.eye(3) * self.speed_var
        self._was_moving = moving is not False
        if moving is False:  # a static target: its velocity is zero, not merely small
            self.x[3:] = 0.0
            self.P[3:, :] = 0.0
            self.P[:, 3:] = 0.0
            self.P[3:, 3:] = np.eye(3) * 1e-6
        # the prior this update started from, for the smoother. From one static state to the next
        # the plain prediction: its velocity's noise and the position's cancel, so the smoother
        # gives every row of a static stretch the one place of its last state (a landmark). Where
        # the moving test changed the prediction (velocity dropped or freed), the changed prior:
        # else a target that stops, or is tested static on its last frame, is pulled back metres
        # by the velocity it dropped
        if F is None or plain is not None:
            self.predicted = plain
        else:
            if moving is False:
                F = F.copy()
                F[3:, :] = 0.0  # the transition drops the velocity
            self.predicted = (F, self.x.copy(), self.P.copy())
        if self.forget_var > 0:
            self.P[:3, :3] += np.eye(3) * self.forget_var
            self.forget_var = 0.0
        H = np.hstack([np.eye(3), np.zeros((3, 3))])
        S = H @ self.P @ H.T + (np.eye(3) * sigma**2 if cov is None else cov)
        Kg = self.P @ H.T @ np.linalg.inv(S)
        self.x = self.x + Kg @ (z - H @ self.x)
        self.P = (np.eye(6) - Kg @ H) @ self.P

    def update_velocity(self, v: np.ndarray, sigma: float, gate: float = CHI2_3DOF_999) -> bool:
        """A direct velocity measurement (m/s, world), e.g. from the object's SE(3) motion; refused
        (False) when its innovation fails the chi-square gate (3 dof, 99.9 %)."""
        H = np.hstack([np.zeros((3, 3)), np.eye(3)])
        S = H @ self.P @ H.T + np.eye(3) * sigma**2
        y = v - H @ self.x
        Si = np.linalg.inv(S)
        if float(y @ Si @ y) > gate:
            return False
        Kg = self.P @ H.T @ Si
        self.x = self.x + Kg @ y
        self.P = (np.eye(6) - Kg @ H) @ self.P
        return True

    @property
    def position(self) -> np.ndarray:
        return self.x[:3].copy()

    @property
    def velocity(self) -> np.ndarray:
        return self.x[3:].copy()


class LagSmoother:
    """Fixed-lag Rauch-Tung-Striebel smoothing of the tracks' Kalman filters for the global map.

    After each frame's filter updates, ``add`` the track's state; an estimate is final once
    ``lag`` newer states of its track exist (or at ``flush``), and comes back as (row, state):
    the filtered state corrected backwards by the later measurements,
    x_s(k) = x(k) + C(k) (x_s(k+1) - x_pred(k+1)), C(k) = P(k) F^T P_pred(k+1)^-1.
    The online estimate of a frame stays the causal filter's; the map gets the smoothed one,
    which removes most of the filter's lag when a moving target is first seen. A target that
    stands still is a landmark of the map: ``add(..., hold=N)`` keeps up to N of its states, so
    that at the track's end (or when it moves) one backward pass gives every row the estimate
    of all its measurements, not just of the ``lag`` after it. Memory is bounded: ``lag`` states
    per live track, ``hold`` per held one.
    """

    def __init__(self, lag: int = 15):
        self.lag = lag
        self.hist: dict[int, list[dict]] = {}

    def add(self, tid: int, row: int, f: CVFilter, hold: int = 0) -> list[tuple[int, np.ndarray]]:
        out = []
        if self.hist.get(tid) and f.predicted is None:  # no prediction links it to the last state
            out = self._finish(tid)
        h = self.hist.setdefault(tid, [])
        if h:
            F, xp, Pp = f.predicted
            h[-1]["C"] = h[-1]["P"] @ F.T @ np.linalg.pinv(Pp)
            h[-1]["x_next_pred"] = xp
        h.append({"row": row, "x": f.x.copy(), "P": f.P.copy()})
        excess = len(h) - max(self.lag, hold)
        if excess > 0:  # one backward pass finalises every state past the lag
            xs = self._backward(h)
            out += [(e["row"], x) for e, x in zip(h[:excess], xs[:excess], strict=True)]
            del h[:excess]
        return out

    @staticmethod
    def _backward(h: list[dict]) -> list[np.ndarray]:
        xs = [None] * len(h)
        xs[-1] = h[-1]["x"]
        for i in range(len(h) - 2, -1, -1):
            xs[i] = h[i]["x"] + h[i]["C"] @ (xs[i + 1] - h[i]["x_next_pred"])
        return xs

    def _finish(self, tid: int) -> list[tuple[int, np.ndarray]]:
        h = self.hist.pop(tid, [])
        return [(e["row"], x) for e, x in zip(h, self._backward(h), strict=True)] if h else []

    def end(self, tids) -> list[tuple[int, np.ndarray]]:
        """Final estimates of tracks that can never be updated again."""
        return [r for t in list(tids) if t in self.hist for r in self._finish(t)]

    def flush(self) -> list[tuple[int, np.ndarray]]:
        return self.end(list(self.hist))

    def transform(self, R6: np.ndarray) -> None:
        """The world frame turned by R6 (6x6, the rotation on position and velocity)."""
        for h in self.hist.values():
            for e in h:
                e["x"] = R6 @ e["x"]
                e["P"] = R6 @ e["P"] @ R6.T
                if "C" in e:
                    e["C"] = R6 @ e["C"] @ R6.T
                    e["x_next_pred"] = R6 @ e["x_next_pred"]


class StaticLandmarks:
    """A parked target's place in the global map from all its body fits at once, each weighted by
    a covariance tight across its viewing ray (``across_sigma_m``) and the fit's own along it.

    The filter claims BODY_SIGMA_M (1 m) across the ray: its fits' errors across are correlated
    from frame to frame, and a causal filter that believed them would refuse the next fit after a
    heading changes. The map's place of a target held static is one point for all its rows (the
    smoother's landmark), and there the fits' rays, turning as the agent passes, triangulate it:
    across a ray a fit errs by ~0.2-0.3 m, where a wrong heading moves it along the ray by metres,
    and the stereo's depth errs by metres 70 m away. The weighted least
    squares of a stretch's fits, sum(W) p = sum(W z) with W the inverse covariance, keeps only
    the sums, so a stretch costs a 3x3 and a 3-vector and its rows' indices. A stretch is one
    track's consecutive static rows: it ends when the target moves or its track starts again,
    and a fit of another heading (turned round, mirrored, searched again) starts its sums afresh
    while its rows stay in it, as the smoother gives a held track's rows the place its last
    fits say. A stretch with fewer than ``min_fits`` fits of its heading is left to the smoother.
    """

    def __init__(self, across_sigma_m: float, min_fits: int = 3):
        self.across_var = float(across_sigma_m) ** 2
        self.min_fits = min_fits
        self.open: dict[int, dict] = {}
        self.closed: list[dict] = []

    def add(
        self, tid: int, row: int, z: np.ndarray, cov: np.ndarray | None, ray: np.ndarray | None, yaw: float | None
    ) -> None:
        """A static row of track ``tid`` and its measurement ``z`` (world); ``cov``: the filter's
        covariance of a body fit seen along ``ray`` (camera to centre), whose along-ray variance
        is kept and whose across-ray one becomes ``across_sigma_m``; None (no body fit, a
        centroid): the row takes the stretch's place but its measurement adds nothing. ``yaw``:
        the heading the fit was made with (None: still searched, and the fit adds nothing). A
        fit of another heading than the stretch's starts its sums again, its rows kept: the
        earlier fits placed a body turned another way."""
        s = self.open.setdefault(tid, {"rows": [], "W": np.zeros((3, 3)), "Wz": np.zeros(3), "fits": 0, "yaw": None})
        s["rows"].append(row)
        if cov is None or ray is None or yaw is None:
            return
        if s["yaw"] is None or abs(np.angle(np.exp(1j * (yaw - s["yaw"])))) > 1e-6:
            s["W"], s["Wz"], s["fits"], s["yaw"] = np.zeros((3, 3)), np.zeros(3), 0, yaw
        u = ray / max(float(np.linalg.norm(ray)), 1e-9)
        along = float(u @ cov @ u)
        # the inverse of across_var (I - u u^T) + along u u^T
        W = (np.eye(3) - np.outer(u, u)) / self.across_var + np.outer(u, u) / along
        s["W"] += W
        s["Wz"] += W @ z
        s["fits"] += 1

    def close(self, tid: int) -> None:
        s = self.open.pop(tid, None)
        if s is not None and s["fits"] >= self.min_fits:
            self.closed.append(s)

    def drop(self, tid: int) -> None:
        """Track ``tid``'s open stretch is not of its target (a young track started again)."""
        self.open.pop(tid, None)

    def transform(self, R: np.ndarray) -> None:
        """The world frame turned by R (3x3)."""
        for s in [*self.open.values(), *self.closed]:
            s["W"] = R @ s["W"] @ R.T
            s["Wz"] = R @ s["Wz"]

    def solve(self) -> list[tuple[list[int], np.ndarray]]:
        """Every stretch of at least ``min_fits`` fits (the open ones closed): its rows and its
        place. The stretches are emptied."""
        for tid in list(self.open):
            self.close(tid)
        out = [(s["rows"], np.linalg.solve(s["W"], s["Wz"])) for s in self.closed]
        self.closed = []
        return out


def boxes_overlap(a: tuple | None, b: tuple | None) -> bool:
    """Whether two (y0, y1, x0, x1) boxes (``bbox``'s; None: an empty mask) overlap."""
    return a is not None and b is not None and a[0] < b[1] and b[0] < a[1] and a[2] < b[3] and b[2] < a[3]


def warp_mask(mask: np.ndarray, flow: np.ndarray) -> np.ndarray:
    """The mask moved forward by its flow (nearest pixel), for association with frame k."""
    out = np.zeros_like(mask)
    box = bbox(mask)
    if box is None:
        return out
    y0, y1, x0, x1 = box  # its pixels found in its bounding box (a 640x480 mask's nonzero: ~1 ms)
    ys, xs = np.nonzero(mask[y0:y1, x0:x1])
    ys, xs = ys + y0, xs + x0
    f = flow[ys, xs]
    u = np.clip(np.rint(xs + f[:, 0]).astype(int), 0, mask.shape[1] - 1)
    v = np.clip(np.rint(ys + f[:, 1]).astype(int), 0, mask.shape[0] - 1)
    out[v, u] = True
    return out


class Tracker:
    """Persistent track ids: each instance of frame k takes the track whose flow-warped mask of
    frame k-1 overlaps it most (IoU >= ``min_iou``, Hungarian); else a new track."""

    def __init__(self, min_iou: float = 0.2, max_gap: int = 5):
        self.tracks: dict[int, Track] = {}
        self.next_id = 1
        self.min_iou = min_iou
        self.max_gap = max_gap

    def associate(self, frame: int, masks: dict[int, np.ndarray], flow_prev: np.ndarray | None) -> dict[int, Track]:
        live = [t for t in self.tracks.values() if frame - t.last_frame <= self.max_gap and t.last_mask is not None]
        tags = list(masks)
        M = np.zeros((len(tags), len(live)))
        boxes = {tag: bbox(m) for tag, m in masks.items()}
        areas = {tag: int(m.sum()) for tag, m in masks.items()}
        for b, t in enumerate(live):
            prev = t.last_mask
            if flow_prev is not None and t.last_frame == frame - 1:
                prev = warp_mask(prev, flow_prev)
            pb = bbox(prev)
            if pb is None:
                continue
            n_prev = int(prev.sum())
            for a, tag in enumerate(tags):
                mb = boxes[tag]
                if not boxes_overlap(mb, pb):
                    continue  # the boxes do not overlap: neither do the masks
                y0, y1, x0, x1 = max(pb[0], mb[0]), min(pb[1], mb[1]), max(pb[2], mb[2]), min(pb[3], mb[3])
                inter = int(np.logical_and(prev[y0:y1, x0:x1], masks[tag][y0:y1, x0:x1]).sum())
                if inter:
                    M[a, b] = inter / (n_prev + areas[tag] - inter)
        out: dict[int, Track] = {}
        if M.size:
            ra, rb = linear_sum_assignment(-M)
            for a, b in zip(ra, rb, strict=True):
                if M[a, b] >= self.min_iou:
                    out[tags[a]] = live[b]
        for tag in tags:
            if tag not in out:
                t = Track(self.next_id)
                self.next_id += 1
                self.tracks[t.id] = t
                out[tag] = t
        matched = {t.id for t in out.values()}
        for t in live:
            if t.id not in matched:  # carried on by the flow into this frame
                g = t.ghost if t.ghost is not None else t.last_mask
                t.ghost = warp_mask(g, flow_prev) if flow_prev is not None else g
        for tag, t in out.items():
            t.last_mask = masks[tag]
            t.last_frame = frame
            t.ghost = None
        for t in self.tracks.values():  # a track past the gap can never match again: free its mask
            if t.last_mask is not None and frame - t.last_frame > self.max_gap:
                t.last_mask = t.ghost = None
        return out
