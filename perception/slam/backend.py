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
Not built yet: the dynamic point motion e_mo and object smoothness e_o terms (CustomFactor) and
IMU factors in the window (the tight mode).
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


class WindowSmoother:
    def __init__(
        self,
        K: np.ndarray,
        baseline_m: float,
        size: int = 15,
        pixel_sigma: float = 1.0,
        min_observations: int = 2,
        iterations: int = 8,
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
        for n, f in enumerate(frames):
            values.insert(X(f.k), gtsam.Pose3(f.X))
            if n == 0:
                graph.add(gtsam.PriorFactorPose3(X(f.k), gtsam.Pose3(f.X), gtsam.noiseModel.Isotropic.Sigma(6, 1e-4)))
            else:
                p = frames[n - 1]
                rel = gtsam.Pose3(np.linalg.inv(p.X) @ f.X)
                st, sr = f.rel_sigma
                graph.add(
                    gtsam.BetweenFactorPose3(
                        X(p.k), X(f.k), rel, gtsam.noiseModel.Diagonal.Sigmas(np.array([sr] * 3 + [st] * 3))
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
                graph.add(
                    gtsam.GenericStereoFactor3D(
                        gtsam.StereoPoint2(u, u - self.fb / z, v), self.noise, X(f.k), L(lid), self.cal
                    )
                )
        if landmarks < 10:
            return {}
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(self.iterations)
        try:
            result = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
        except RuntimeError:  # an indeterminate system: keep the front end's poses
            return {}
        out = {}
        for f in frames:
            f.X = result.atPose3(X(f.k)).matrix()
            out[f.k] = f.X
        return out
