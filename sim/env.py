"""Gymnasium environment ``bfm/Recon-v0``: drive the stereo + IMU agent through a scenario.

    env = gymnasium.make("bfm/Recon-v0", scenario="default", render_mode="rgb_array")
    obs, info = env.reset(seed=0)

Action: Box [forward speed, yaw rate] (plus climb rate for a UAV agent) as fractions of the
physical limits ``env.action_limits`` (m/s, rad/s, m/s: 20, 2.5, 5 by default); the command
holds for one camera period and the agent integrates it at
the IMU rate (a ground agent follows the terrain). Observation: Dict of the stereo pair
("left", "right": uint8 (H, W, 3)) and "imu": float32 (N, 7) rows [t_s, wx, wy, wz, ax, ay, az]
of the samples since the last step (specific force, IMU frame, with the scenario's noise).
Reward: +1 for each target localised for the first time (seen in the left image with at least
``min_pixels`` pixels within ``localise_range_m``), -10 on a collision (also in
``info["collision_penalty"]``). With perception in the loop, perception.online.PerceptionWrapper
instead rewards targets whose *estimated* position lies within 5 m of the truth. ``terminated`` on a
collision (within ``collision_m`` of a target or on leaving the map), ``truncated`` at the
scenario's frame count (or ``max_steps``). ``info`` carries the ground truth: agent pose,
target poses, velocities, which targets are localised. Seeding only through ``reset(seed=...)``.
The observation of ``reset`` holds the IMU samples of the camera period up to t = 0 (the agent
stands still before the episode).

``record=DIR`` writes the episode in the sequence format (sim.format, the layout of `bfm
generate`: images, depth, instances, GT flow, objects, COCO, the IMU the agent received) as it
runs; it is complete once the environment is closed. One episode per folder: a second
``reset`` of a recording environment is refused. ``info["instance"]`` (uint16 tags of the left
image) and ``info["gt_flow_prev"]`` (GT flow from the previous frame to this one, or None) then
carry the ground-truth perception, e.g. for SLAM on ground-truth priors in the loop.
"""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from sim import config
from sim.geometry import GRAVITY_W, rot_to_quat
from sim.motion import Motion
from sim.world import build_world


class ReconEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(
        self,
        scenario: str = "default",
        render_mode: str | None = None,
        size: tuple[int, int] | None = None,
        max_speed_mps: float = 20.0,
        max_yaw_rate: float = 2.5,
        max_climb_mps: float = 5.0,
        min_pixels: int = 200,
        localise_range_m: float = 150.0,
        collision_m: float = 4.0,
        max_steps: int | None = None,
        record: str | None = None,
    ):
        over = {"camera": {"width": size[0], "height": size[1]}} if size else None
        self.cfg = config.load(scenario, over)
        self.render_mode = render_mode
        self.metadata = {**self.metadata, "render_fps": self.cfg.camera.hz}
        self.uav = self.cfg.agent.kind == "uav"
        # the action is a fraction of the physical limits (Gymnasium's checker asks for normalised
        # boxes): command = action * action_limits, i.e. speed in [0, 1] x max speed, yaw (and
        # climb) rate in [-1, 1] x their maxima
        self.action_limits = np.array([max_speed_mps, max_yaw_rate] + ([max_climb_mps] if self.uav else []))
        lo = [0.0, -1.0] + ([-1.0] if self.uav else [])
        self.action_space = spaces.Box(np.array(lo, np.float32), np.ones(len(lo), np.float32), dtype=np.float32)
        W, H = self.cfg.camera.width, self.cfg.camera.height
        self.ratio = int(round(self.cfg.imu.hz / self.cfg.camera.hz))
        self.observation_space = spaces.Dict(
            {
                "left": spaces.Box(0, 255, (H, W, 3), np.uint8),
                "right": spaces.Box(0, 255, (H, W, 3), np.uint8),
                # rows [t_s, gyro (rad/s, a 2000 deg/s MEMS range), accel (m/s^2, a 16 g range)]
                "imu": spaces.Box(
                    np.tile(np.float32([-1.0] + [-35.0] * 3 + [-160.0] * 3), (self.ratio, 1)),
                    np.tile(np.float32([1e6] + [35.0] * 3 + [160.0] * 3), (self.ratio, 1)),
                    dtype=np.float32,
                ),
            }
        )
        self.min_pixels, self.localise_range_m, self.collision_m = min_pixels, localise_range_m, collision_m
        self.max_steps = max_steps if max_steps is not None else self.cfg.frames - 1
        self._renderer = self._labeller = None
        self._world = None
        self.record = record
        self._writer = None
        self._recorded = False

    # ------------------------------------------------------------------ episode
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        from sim.mjcf import compile_world
        from sim.render import SceneRenderer, import_mujoco, rgb_renderer

        if self.record is not None and (self._writer is not None or self._recorded):
            raise RuntimeError(f"record={self.record} holds one episode: make a new environment per recorded episode")
        self.close()
        mujoco = import_mujoco()
        world_seed = int(self.np_random.integers(0, 2**31 - 1))
        self._world_seed = world_seed
        self._world = build_world(self.cfg, world_seed)
        self._comp = compile_world(self._world)
        self._data = mujoco.MjData(self._comp.model)
        w = self._world
        self._renderer = rgb_renderer(self._comp.model, w, self.cfg.render)
        self._labeller = SceneRenderer(self._comp.model, w.rig.width, w.rig.height, multisample=False)
        xy, yaw = w.agent.planar(0.0)
        self._t = 0.0
        self._step = 0
        # the agent's (t, x, y, yaw, z offset) at the IMU rate, at rest over the period before t = 0;
        # times are whole IMU periods (n / imu_hz), so recorded timestamps fall on the IMU grid
        self._n_imu = 0
        self._hist_t = [n / self.cfg.imu.hz for n in range(-self.ratio, 1)]
        self._hist = [np.array([xy[0, 0], xy[0, 1], yaw[0], 0.0])] * (self.ratio + 1)
        self._alt = w.agent.ride_height
        self._localised: set[int] = set()
        self._imu_rng = np.random.default_rng([world_seed, 2])
        self._bias = (
            self._imu_rng.normal(0, self.cfg.imu.gyro_bias_init, 3),
            self._imu_rng.normal(0, self.cfg.imu.accel_bias_init, 3),
        )
        if self.record is not None:
            from sim.generate import SequenceWriter, prepare_output

            prepare_output(Path(self.record), overwrite=False)
            self._writer = SequenceWriter(Path(self.record), w, self._comp, "full", {"closed_loop": True})
            self._imu_log = []
        imu = self._imu_samples()
        obs, _ = self._observe(imu)
        return obs, self._info()

    def step(self, action):
        a = np.clip(np.asarray(action, np.float64), self.action_space.low, self.action_space.high) * self.action_limits
        dt = 1.0 / self.cfg.imu.hz
        x, y, yaw, dz = self._hist[-1]
        for _ in range(self.ratio):  # hold the command for one camera period, integrate at the IMU rate
            x, y = x + a[0] * np.cos(yaw) * dt, y + a[0] * np.sin(yaw) * dt
            yaw = yaw + a[1] * dt
            if self.uav:
                dz = dz + a[2] * dt
            self._n_imu += 1
            self._hist_t.append(self._n_imu / self.cfg.imu.hz)
            self._hist.append(np.array([x, y, yaw, dz]))
        self._t = self._hist_t[-1]
        self._step += 1
        imu = self._imu_samples()
        obs, pixels = self._observe(imu)
        reward, terminated = 0.0, False
        T = self._agent_T(self._t)
        for tg in self._world.targets:
            p = tg.motion.pose(self._t)[0][0]
            d = float(np.linalg.norm(p - T[:3, 3]))
            if d < self.collision_m:
                terminated = True
            if tg.id not in self._localised and pixels.get(tg.id, 0) >= self.min_pixels and d <= self.localise_range_m:
                self._localised.add(tg.id)
                reward += 1.0
        if not self._world.terrain.contains(T[0, 3], T[1, 3], margin=5.0):
            terminated = True
        if terminated:
            reward -= 10.0
        truncated = self._step >= self.max_steps
        info = self._info()
        info["collision_penalty"] = -10.0 if terminated else 0.0
        return obs, reward, terminated, truncated, info

    # ------------------------------------------------------------------ internals
    def _motion(self) -> Motion:
        h = np.array(self._hist[-400:])
        t = np.array(self._hist_t[-400:])
        m = Motion(
            "air" if self.uav else "ground",
            t,
            h[:, :2],
            h[:, 2],
            self._world.terrain,
            ride_height=(self._alt + h[-1, 3]) if self.uav else self._world.agent.ride_height,
            ref_z=self._world.agent.ref_z,
            vibration=() if self.uav else self._world.agent.vibration,
        )
        return m

    def _agent_T(self, t: float) -> np.ndarray:
        return self._motion().T(t)[0]

    def _imu_samples(self) -> np.ndarray:
        m = self._motion()
        t = np.array(self._hist_t[-self.ratio :])
        _, R = m.pose(t)
        w = m.angular_velocity_body(t)
        acc = m.acceleration(t, h=1.0 / self.cfg.imu.hz)
        f = np.einsum("nji,nj->ni", R, acc - GRAVITY_W)
        c, dt = self.cfg.imu, 1.0 / self.cfg.imu.hz
        n = len(t)
        bg = self._bias[0] + np.cumsum(self._imu_rng.normal(0, c.gyro_bias_random_walk * np.sqrt(dt), (n, 3)), 0)
        ba = self._bias[1] + np.cumsum(self._imu_rng.normal(0, c.accel_bias_random_walk * np.sqrt(dt), (n, 3)), 0)
        self._bias = (bg[-1], ba[-1])
        gyro = w + bg + self._imu_rng.normal(0, c.gyro_noise_density / np.sqrt(dt), (n, 3))
        accel = f + ba + self._imu_rng.normal(0, c.accel_noise_density / np.sqrt(dt), (n, 3))
        out = np.column_stack([t, gyro, accel]).astype(np.float32)
        lo, hi = self.observation_space["imu"].low[0], self.observation_space["imu"].high[0]
        out = np.clip(out, lo, hi)  # a real IMU saturates at its range
        if self._writer is not None:  # the recording holds what the agent received, from t = 0 on
            keep = t >= -1e-12
            self._imu_log.append((t[keep], out[keep, 1:4], out[keep, 4:7], bg[keep], ba[keep]))
        return out

    def _observe(self, imu: np.ndarray):
        snap = self._world.sample(np.array([self._t]))
        snap.T_world_body[0] = self._agent_T(self._t)
        body_T = self._comp.pose(self._data, snap, 0)
        left = self._renderer.rgb(self._data, self._comp.cam_ids[0])
        right = self._renderer.rgb(self._data, self._comp.cam_ids[1])
        geom, depth = self._labeller.geom_ids_depth(
            self._data, self._comp.cam_ids[0], with_depth=self._writer is not None
        )
        if self._writer is not None:
            targets = {tid: (v[0][0], v[1][0]) for tid, v in snap.targets.items()}
            t_ns = int(self._world.t_ns[0]) + int(round(self._t * 1e9))
            inst, self._gt_flow_prev = self._writer.frame(
                t_ns, snap.T_world_body[0], body_T, left, right, geom, depth, targets
            )
            self._instance = inst
        else:
            inst = np.where(geom >= 0, self._comp.geom_instance[np.maximum(geom, 0)], 0)
        ids, counts = np.unique(inst[inst > 0], return_counts=True)
        self._last = left
        return {"left": left, "right": right, "imu": imu}, dict(zip(ids.tolist(), counts.tolist(), strict=True))

    def _info(self) -> dict:
        T = self._agent_T(self._t)
        q = rot_to_quat(T[:3, :3])
        targets = {}
        for tg in self._world.targets:
            p, R = tg.motion.pose(self._t)
            targets[tg.id] = {
                "class_id": tg.class_id,
                "name": tg.name,
                "position": p[0].tolist(),
                "velocity": tg.motion.velocity(self._t)[0].tolist(),
            }
        return {
            "t_s": self._t,
            "agent_position": T[:3, 3].tolist(),
            "agent_quat_wxyz": q.tolist(),
            "T_world_cam0": (T @ self._world.rig.T_body_cam0).tolist(),
            "targets": targets,
            "localised": sorted(self._localised),
            **({"instance": self._instance, "gt_flow_prev": self._gt_flow_prev} if self._writer is not None else {}),
        }

    def planned_route(self, step_m: float = 1.0) -> np.ndarray:
        """The scenario's planned route on the ground plane, (N, 2) map metres about ``step_m``
        apart: the path its scripted agent drives over the scenario's duration (what ``patrol``
        follows)."""
        if self._world is None:
            raise RuntimeError("call reset() first: the world is built there")
        agent = self._world.agent
        T = (self.cfg.frames - 1) / self.cfg.camera.hz
        n = max(2, int(T * max(self.cfg.agent.speed_mps, 1.0) / step_m) + 1)
        xy, _ = agent.planar(np.linspace(0.0, T, n))
        return np.asarray(xy, float)

    def sensor_meta(self):
        """The episode's sensor description as sim.format.Meta (what a sequence's meta.json holds:
        K, baseline, T_body_cam0, rates, IMU noise, the instances), for perception in the loop."""
        from sim import format as fmt
        from sim.generate import sequence_meta

        if self._world is None:
            raise RuntimeError("call reset() first: the world is built there")
        return fmt.meta_from_dict(sequence_meta(self._world, self._world_seed, "full", self._step + 1), "env")

    def render(self):
        if self.render_mode == "rgb_array":
            return None if self._renderer is None else self._last.copy()
        return None

    def close(self):
        if self._writer is not None:
            self._finish_recording()
        for r in (self._renderer, self._labeller):
            if r is not None:
                r.close()
        self._renderer = self._labeller = None

    def _finish_recording(self) -> None:
        w, self._writer = self._writer, None
        try:
            cols = [np.concatenate([x[i] for x in self._imu_log]) for i in range(5)]
            imu_ns = int(self._world.t_ns[0]) + np.rint(cols[0] * 1e9).astype(np.int64)  # times n / imu_hz
            w.finish(self._world_seed, imu_ns, *cols[1:])
        finally:
            w.close()
            self._recorded = True
