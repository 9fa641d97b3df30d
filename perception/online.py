"""Perception in the loop: priors and SLAM frame by frame, as the frames of an agent arrive.

    live = OnlinePerception(meta, SlamConfig(), priors="learned")   # or priors="gt"
    est = live.step(left, right, t_ns, imu_t_ns, gyro, accel)      # -> slam.system.FrameEstimate

``learned``: the shipped Mask R-CNN on the left image, DIS flow from the previous left image to
this one (de-rotated by the gyro of the interval), SGBM depth inside SLAM. ``gt``: the caller
passes the ground-truth instance image of the frame and the GT flow from the previous frame (the
simulator knows both), and detections come from the instances with the classes of ``meta``.
Either way SLAM sees the same inputs as `bfm slam` on a recorded sequence, in the same order, so
an online run and an offline run of the recording agree.

:class:`PerceptionWrapper` adds the estimate to a Gymnasium environment's observation
("pose_estimate": T_world_cam0 4x4, "targets": up to ``max_targets`` rows [track id, class id,
x, y, z, vx, vy, vz, moving, valid] in SLAM's world frame) and rewards what perception achieved:
+1 for each true target the first time an estimate of the right class lies within
``localise_m`` of its true position (estimates mapped into the map frame with the launch pose),
plus the environment's collision penalty. ``info["localised_estimates"]`` lists those targets.
"""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np

from perception.priors import DEFAULT_SEG_WEIGHTS, FramePriors, PriorsComputer, gt_detections, gyro_rotation
from perception.slam.system import DynamicSLAM, FrameEstimate, SlamConfig
from sim import format as fmt
from sim.geometry import inv_T

PRIORS_KINDS = ("learned", "gt")


class OnlinePerception:
    def __init__(
        self,
        meta: fmt.Meta,
        cfg: SlamConfig | None = None,
        priors: str = "learned",
        seg_weights: str | Path | None = DEFAULT_SEG_WEIGHTS,
        flow: str = "dis",
        feed=None,
        device: str | None = None,
    ):
        if priors not in PRIORS_KINDS:
            raise ValueError(f"priors must be one of {', '.join(PRIORS_KINDS)}, got {priors!r}")
        self.meta, self.kind = meta, priors
        self.cfg = (cfg or SlamConfig()).resolved()
        self.slam = DynamicSLAM(meta, self.cfg, feed)
        self.computer = None
        if priors == "learned" and self.cfg.mode == "full":
            self.computer = PriorsComputer(meta.K, meta.baseline_m, seg_weights, flow, device)
        self.R_imu_cam = (np.linalg.inv(meta.T_body_imu) @ meta.T_body_cam0)[:3, :3]
        self._gyro_t = np.zeros(0, np.int64)
        self._gyro = np.zeros((0, 3))
        self._prev_left: np.ndarray | None = None
        self._prev_t: int | None = None

    @property
    def frames(self) -> int:
        return len(self.slam.X)

    def step(
        self,
        left: np.ndarray,
        right: np.ndarray,
        t_ns: int,
        imu_t_ns=(),
        gyro=(),
        accel=(),
        instance: np.ndarray | None = None,
        gt_flow_prev: np.ndarray | None = None,
    ) -> FrameEstimate:
        """One frame. imu_*: the IMU samples since the previous frame (up to and including t_ns);
        instance / gt_flow_prev: the ground truth of this frame, needed with priors="gt"."""
        imu_t_ns = np.asarray(imu_t_ns, np.int64).reshape(-1)
        gyro = np.asarray(gyro, float).reshape(-1, 3)
        self.slam.add_imu(imu_t_ns, gyro, np.asarray(accel, float).reshape(-1, 3))
        self._keep_gyro(imu_t_ns, gyro)
        pri, flow_prev = None, None
        if self.cfg.mode == "full":
            pri = FramePriors(self.frames, int(t_ns))
            if self.kind == "gt":
                if instance is None:
                    raise ValueError("priors='gt' needs the frame's ground-truth instance image (instance=)")
                if self.frames > 0 and gt_flow_prev is None:
                    raise ValueError("priors='gt' needs the ground-truth flow from the previous frame (gt_flow_prev=)")
                pri.instance = instance
                pri.detections = gt_detections(instance, self.meta.class_of)
                flow_prev = gt_flow_prev
            else:
                if self.computer.segmenter is not None:
                    pri = self.computer.frame(self.frames, int(t_ns), left, None, None)
                if self._prev_left is not None:
                    R = gyro_rotation(self._gyro_t, self._gyro, self._prev_t, int(t_ns), self.R_imu_cam)
                    flow_prev = self.computer.flow_between(self._prev_left, left, R)
        est = self.slam.step(left, right, int(t_ns), pri, flow_prev)
        self._prev_left, self._prev_t = left, int(t_ns)
        return est

    def _keep_gyro(self, t: np.ndarray, w: np.ndarray) -> None:
        """Gyro samples of the current interval (and the one sample before it) for de-rotation."""
        self._gyro_t = np.concatenate([self._gyro_t, t])
        self._gyro = np.concatenate([self._gyro, w])
        if self._prev_t is not None:
            i = max(int(np.searchsorted(self._gyro_t, self._prev_t, "right")) - 1, 0)
            self._gyro_t, self._gyro = self._gyro_t[i:], self._gyro[i:]

    def timing_ms(self) -> dict[str, float]:
        out = {f"slam_{k}": float(np.median(v)) for k, v in self.slam.timing.items() if v}
        if self.computer is not None:
            out.update({f"priors_{k}": v for k, v in self.computer.ms_per_frame().items()})
        return out

    def settings(self) -> dict:
        return {"priors": self.kind, **({"priors_settings": self.computer.settings()} if self.computer else {})}


def imu_grid_ns(t_s: np.ndarray, imu_hz: float) -> np.ndarray:
    """Integer ns of IMU sample times that lie on the IMU grid n / imu_hz (the environment's
    float32 observation times, rounded back to their grid point)."""
    n = np.rint(np.asarray(t_s, np.float64) * imu_hz)
    return np.rint(n * (1e9 / imu_hz)).astype(np.int64)


def targets_array(est: FrameEstimate, max_targets: int) -> np.ndarray:
    """Rows [track id, class id, x, y, z, vx, vy, vz, moving, valid] (float32), nearest first."""
    out = np.zeros((max_targets, 10), np.float32)
    cam = est.T_world_cam0[:3, 3]
    rows = sorted(est.targets, key=lambda t: float(np.linalg.norm(np.subtract(t["position"], cam))))
    for i, t in enumerate(rows[:max_targets]):
        out[i] = [t["id"], t["class_id"], *t["position"], *t["velocity"], float(t["moving"]), 1.0]
    return out


class PerceptionWrapper(gym.Wrapper):
    """Adds SLAM's online estimate to the observation of ``bfm/Recon-v0`` (see the module doc).
    priors="gt" needs the environment to record (``record=DIR``): that is where the
    ground-truth instances and flow come from."""

    def __init__(
        self,
        env,
        priors: str = "learned",
        cfg: SlamConfig | None = None,
        max_targets: int = 16,
        localise_m: float = 5.0,
        **kw,
    ):
        from gymnasium import spaces

        super().__init__(env)
        self.priors, self.cfg, self.max_targets, self.kw = priors, cfg, max_targets, kw
        self.localise_m = localise_m
        self.observation_space = spaces.Dict(
            {
                **env.observation_space.spaces,
                "pose_estimate": spaces.Box(-np.inf, np.inf, (4, 4), np.float64),
                "targets": spaces.Box(-np.inf, np.inf, (max_targets, 10), np.float32),
            }
        )
        self.live: OnlinePerception | None = None
        self.last: FrameEstimate | None = None

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        base = self.env.unwrapped
        meta = base.sensor_meta()
        self.live = OnlinePerception(meta, self.cfg, self.priors, **self.kw)
        self._imu_hz = meta.imu_hz
        self._launch = np.asarray(info["T_world_cam0"], float)
        self.localised: set[int] = set()
        obs = self._add(obs, info)
        info["localised_estimates"] = []  # scored from the first step on: reset returns no reward
        return obs, info

    def step(self, action):
        obs, _, terminated, truncated, info = self.env.step(action)
        obs = self._add(obs, info)
        reward = self._score(info) + float(info.get("collision_penalty", 0.0))
        return obs, reward, terminated, truncated, info

    def to_map(self) -> np.ndarray:
        """SLAM world -> map frame (anchored at the launch pose, the first camera's)."""
        return self._launch @ inv_T(self.live.slam.X[0])

    def _score(self, info) -> float:
        A = self.to_map()
        new = 0
        for t in self.last.targets:
            p = A[:3, :3] @ np.asarray(t["position"]) + A[:3, 3]
            for tid, g in info["targets"].items():
                if tid in self.localised or g["class_id"] != t["class_id"]:
                    continue
                if np.linalg.norm(p - np.asarray(g["position"])) <= self.localise_m:
                    self.localised.add(tid)
                    new += 1
        info["localised_estimates"] = sorted(self.localised)
        return float(new)

    def _add(self, obs, info):
        imu = obs["imu"]
        est = self.live.step(
            obs["left"],
            obs["right"],
            int(round(info["t_s"] * 1e9)),
            imu_grid_ns(imu[:, 0], self._imu_hz),
            imu[:, 1:4],
            imu[:, 4:7],
            info.get("instance"),
            info.get("gt_flow_prev"),
        )
        self.last = est
        return {**obs, "pose_estimate": est.T_world_cam0.copy(), "targets": targets_array(est, self.max_targets)}
