"""Back end: a GTSAM sliding window over the last ``size`` (15) frames.

Variables: the camera poses X_k (T_world_cam, gtsam.Pose3) of the window and the static
landmarks seen in at least two of its frames. Factors:
- e_m, static point observations: GenericStereoFactor3D of each tracked static keypoint
  (uL, uR = uL - fx b / z, v) with a Huber-robust 1 px noise;
- e_x, camera motion: BetweenFactorPose3 between consecutive frames with the front end's
  (visual, or IMU-predicted when vision failed) relative motion;
- the window's oldest pose is held by a tight prior at its current estimate: frames leave the
  window with their estimate frozen (a fixed-lag window; the information of the frames that left
  is not yet carried as a marginal prior).
Tight IMU mode (``imu=True``): the variables are the body (= IMU) poses, each frame after the IMU
is initialised also has a velocity V_k and a bias B_k, and consecutive frames are linked by a
CombinedImuFactor over their preintegrated IMU (bias random walk included) instead of the
front end's relative motion; the stereo factors see the camera through body_P_sensor. The oldest
velocity and bias get priors at their estimates (velocity 0.05 m/s, bias at the sequence's
initial bias spread when they come straight from the initialisation).
Dynamic objects (``WindowFrame.dyn``: (point id, object id, u, v, z) of keypoints on moving
targets, point ids carried across frames by the flow): every observation is a point variable
M of that frame (the point moves) with its stereo factor; each moving object o has a motion
H_o,k in SE(3) per frame (world frame, frame k-1 -> k, eq. 5-6) and
- e_mo, dynamic point motion: m_k - H_o,k m_(k-1) = 0 for a point seen at k-1 and k
  (a CustomFactor, analytic Jacobians; 0.1 m noise), which ties the object's points together;
- e_o, object motion smoothness: BetweenFactorPose3(H_o,k-1, H_o,k, identity) (constant motion,
  0.1 rad / 0.2 m per frame).
The refined motions come back from ``optimize`` in ``object_motions``: {(object id, k): H}.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np


@dataclass
class WindowFrame:
    k: int
    X: np.ndarray  # T_world_cam estimate
    obs: list = field(default_factory=list)  # (landmark id, u, v, z) of static keypoints
    rel_sigma: tuple = (0.05, 0.01)  # (translation m, rotation rad) of the link to the previous frame
    # tight mode: preintegrated IMU from the previous frame (PreintegratedCombinedMeasurements),
    # the body's world velocity and the bias estimate (gtsam.imuBias.ConstantBias); None before
    # the IMU is initialised
    pim: object | None = None
    v: np.ndarray | None = None
    bias: object | None = None
    fresh: bool = False  # v and bias come straight from the initialisation (loose priors)
    dyn: list = field(default_factory=list)  # (point id, object id, u, v, z) on moving targets
    motion_guess: dict = field(default_factory=dict)  # object id -> initial H (4x4) of k-1 -> k


def point_motion_factor(noise, h_key: int, m0_key: int, m1_key: int):
    """e_mo: m1 - H m0 (3,), H in SE(3) (GTSAM's right perturbation H Exp([w, v])), as a
    CustomFactor: d/dw = R [m0]x, d/dv = -R, d/dm0 = -R, d/dm1 = I."""
    import gtsam

    def error(this, values, jac):
        Hp = values.atPose3(this.keys()[0])
        m0 = values.atPoint3(this.keys()[1])
        m1 = values.atPoint3(this.keys()[2])
        R = Hp.rotation().matrix()
        e = m1 - (R @ m0 + Hp.translation())
        if jac is not None:
            mx = np.array([[0.0, -m0[2], m0[1]], [m0[2], 0.0, -m0[0]], [-m0[1], m0[0], 0.0]])
            jac[0] = np.hstack([R @ mx, -R])
            jac[1] = -R
            jac[2] = np.eye(3)
        return e

    return gtsam.CustomFactor(noise, [h_key, m0_key, m1_key], error)


class WindowSmoother:
    def __init__(
        self,
        K: np.ndarray,
        baseline_m: float,
        size: int = 15,
        pixel_sigma: float = 1.0,
        min_observations: int = 2,
        iterations: int = 8,
        T_body_cam: np.ndarray | None = None,
        imu: bool = False,
        bias_sigma: tuple[float, float] = (2e-3, 0.03),
    ):
        import gtsam

        self.gtsam = gtsam
        self.cal = gtsam.Cal3_S2Stereo(K[0, 0], K[1, 1], 0.0, K[0, 2], K[1, 2], baseline_m)
        self.fb = K[0, 0] * baseline_m
        self.K = K
        self.size = size
        self.frames: deque[WindowFrame] = deque(maxlen=size)
        self.noise = gtsam.noiseModel.Robust.Create(
            gtsam.noiseModel.mEstimator.Huber.Create(1.345), gtsam.noiseModel.Isotropic.Sigma(3, pixel_sigma)
        )
        self.min_obs = min_observations
        self.iterations = iterations
        self.imu = imu
        self.T_bc = np.eye(4) if T_body_cam is None else np.asarray(T_body_cam, float)
        self.T_cb = np.linalg.inv(self.T_bc)
        self.bias_sigma = bias_sigma
        self.imu_factors = 0  # IMU factors in the last optimisation
        self.object_motions: dict[tuple[int, int], np.ndarray] = {}
        self.point_sigma_m = 0.1
        self.motion_sigma = (0.1, 0.2)  # (rotation rad, translation m) of the change per frame

    def reset(self) -> None:
        self.frames.clear()

    def add(self, frame: WindowFrame) -> None:
        self.frames.append(frame)

    def optimize(self) -> dict[int, np.ndarray]:
        """Refined T_world_cam of every frame in the window (empty when too little to do)."""
        gtsam = self.gtsam
        if len(self.frames) < 3:
            return {}
        X = gtsam.symbol_shorthand.X
        L = gtsam.symbol_shorthand.L
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        frames = list(self.frames)
        counts: dict[int, int] = {}
        for f in frames:
            for lid, *_ in f.obs:
                counts[lid] = counts.get(lid, 0) + 1
        V = gtsam.symbol_shorthand.V
        B = gtsam.symbol_shorthand.B
        body = self.imu  # variables are body poses; camera = body @ T_body_cam
        n_imu = 0
        for n, f in enumerate(frames):
            Xb = f.X @ self.T_cb if body else f.X
            values.insert(X(f.k), gtsam.Pose3(Xb))
            if body and f.v is not None:
                values.insert(V(f.k), np.asarray(f.v, float))
                values.insert(B(f.k), f.bias)
            p = frames[n - 1] if n > 0 else None
            imu_link = body and p is not None and f.pim is not None and f.v is not None and p.v is not None
            if n == 0:
                graph.add(gtsam.PriorFactorPose3(X(f.k), gtsam.Pose3(Xb), gtsam.noiseModel.Isotropic.Sigma(6, 1e-4)))
            elif not imu_link:
                rel = gtsam.Pose3(np.linalg.inv(p.X) @ f.X)
                if body:
                    rel = gtsam.Pose3(self.T_bc @ rel.matrix() @ self.T_cb)
                st, sr = f.rel_sigma
                graph.add(
                    gtsam.BetweenFactorPose3(
                        X(p.k), X(f.k), rel, gtsam.noiseModel.Diagonal.Sigmas(np.array([sr] * 3 + [st] * 3))
                    )
                )
            if imu_link:
                graph.add(gtsam.CombinedImuFactor(X(p.k), V(p.k), X(f.k), V(f.k), B(p.k), B(f.k), f.pim))
                n_imu += 1
            if body and f.v is not None and (p is None or p.v is None):  # the oldest velocity and bias
                sv = 0.5 if f.fresh else 0.05
                sg, sa = self.bias_sigma
                v_noise = gtsam.noiseModel.Isotropic.Sigma(3, sv)
                graph.add(gtsam.PriorFactorVector(V(f.k), np.asarray(f.v, float), v_noise))
                graph.add(
                    gtsam.PriorFactorConstantBias(
                        B(f.k), f.bias, gtsam.noiseModel.Diagonal.Sigmas(np.array([sa] * 3 + [sg] * 3))
                    )
                )
        landmarks = 0
        for f in frames:
            for lid, u, v, z in f.obs:
                if counts[lid] < self.min_obs:
                    continue
                if not values.exists(L(lid)):
                    P = np.array([(u - self.K[0, 2]) / self.K[0, 0] * z, (v - self.K[1, 2]) / self.K[1, 1] * z, z])
                    values.insert(L(lid), f.X[:3, :3] @ P + f.X[:3, 3])
                    landmarks += 1
                meas = gtsam.StereoPoint2(u, u - self.fb / z, v)
                extra = (gtsam.Pose3(self.T_bc),) if body else ()
                graph.add(gtsam.GenericStereoFactor3D(meas, self.noise, X(f.k), L(lid), self.cal, *extra))
        if landmarks < 10:
            return {}
        self.imu_factors = n_imu
        hkeys = self._add_objects(graph, values, frames, body)
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(self.iterations)
        try:
            result = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
        except RuntimeError:  # an indeterminate system: keep the front end's poses
            return {}
        out = {}
        for f in frames:
            Xr = result.atPose3(X(f.k)).matrix()
            f.X = Xr @ self.T_bc if body else Xr
            if body and f.v is not None:
                f.v = np.asarray(result.atVector(V(f.k)))
                f.bias = result.atConstantBias(B(f.k))
                f.fresh = False
            out[f.k] = f.X
        self.object_motions = {ok: result.atPose3(key).matrix() for ok, key in hkeys.items()}
        return out

    def _add_objects(self, graph, values, frames: list[WindowFrame], body: bool) -> dict:
        """Point variables, stereo factors, e_mo and e_o of the moving objects; returns
        {(object id, k): key of H}."""
        gtsam = self.gtsam
        if not any(f.dyn for f in frames):
            return {}
        M = gtsam.symbol_shorthand.M
        H = gtsam.symbol_shorthand.H
        X = gtsam.symbol_shorthand.X
        Kc = self.K
        mkeys: dict[tuple[int, int], int] = {}  # (point id, k) -> key
        hkeys: dict[tuple[int, int], int] = {}
        pt_noise = gtsam.noiseModel.Isotropic.Sigma(3, self.point_sigma_m)
        sr, st = self.motion_sigma
        smooth = gtsam.noiseModel.Diagonal.Sigmas(np.array([sr] * 3 + [st] * 3))
        weak = gtsam.noiseModel.Diagonal.Sigmas(np.array([0.5] * 3 + [5.0] * 3))
        counter = 0
        prev_obs: dict[int, tuple] = {}
        for n, f in enumerate(frames):
            cur = {pid: (oid, u, v, z) for pid, oid, u, v, z in f.dyn}
            links: dict[int, list[int]] = {}  # object id -> point ids seen at k-1 and k
            for pid, (oid, *_) in cur.items():
                if pid in prev_obs and prev_obs[pid][0] == oid:
                    links.setdefault(oid, []).append(pid)
            for oid, pids in links.items():
                if len(pids) < 4:  # too few to fix a motion
                    continue
                hk = H(len(hkeys))
                hkeys[(oid, f.k)] = hk
                guess = gtsam.Pose3(f.motion_guess.get(oid, np.eye(4)))
                values.insert(hk, guess)
                graph.add(gtsam.PriorFactorPose3(hk, guess, weak))
                before = hkeys.get((oid, frames[n - 1].k))
                if before is not None:
                    graph.add(gtsam.BetweenFactorPose3(before, hk, gtsam.Pose3(), smooth))
                for pid in pids:
                    for kk, fr, (_, u, v, z) in ((frames[n - 1].k, frames[n - 1], prev_obs[pid]), (f.k, f, cur[pid])):
                        if (pid, kk) in mkeys:
                            continue
                        key = M(counter)
                        counter += 1
                        P = np.array([(u - Kc[0, 2]) / Kc[0, 0] * z, (v - Kc[1, 2]) / Kc[1, 1] * z, z])
                        values.insert(key, fr.X[:3, :3] @ P + fr.X[:3, 3])
                        meas = gtsam.StereoPoint2(u, u - self.fb / z, v)
                        extra = (gtsam.Pose3(self.T_bc),) if body else ()
                        graph.add(gtsam.GenericStereoFactor3D(meas, self.noise, X(kk), key, self.cal, *extra))
                        mkeys[(pid, kk)] = key
                    graph.add(point_motion_factor(pt_noise, hk, mkeys[(pid, frames[n - 1].k)], mkeys[(pid, f.k)]))
            prev_obs = cur
        return hkeys
