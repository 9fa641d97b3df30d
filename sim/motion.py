"""Smooth trajectories of the agent and the targets.

Every moving thing is a :class:`Motion`: cubic splines (C2) of its ground-plane position and yaw
over time, turned into a full pose by a mode: ``ground`` (z, pitch and roll follow the terrain,
plus a small vibration), ``air`` (constant height, coordinated bank in turns) or ``static``.
Because positions and rotations are twice differentiable, the IMU computed from them (sim.imu)
integrates back to the same poses. Joint angles of moving parts are smooth functions of time.

Body frame of a vehicle: x forward, y left, z up; its origin is the rigid-body centre.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.interpolate import CubicSpline

from sim.geometry import GRAVITY_MPS2, rpy_to_rot, so3_log
from sim.terrain import Terrain

FD_STEP_S = 1e-4  # central-difference step for velocities and angular rates
MAX_BANK_RAD = np.radians(35.0)


@dataclass
class JointMotion:
    """angle(t) = offset + amp * sin(2 pi t / period + phase) + rate * t   (radians)."""

    part: str
    offset: float = 0.0
    amp: float = 0.0
    period: float = 10.0
    phase: float = 0.0
    rate: float = 0.0

    def angle(self, t) -> np.ndarray:
        t = np.asarray(t, float)
        return self.offset + self.amp * np.sin(2 * np.pi * t / self.period + self.phase) + self.rate * t


@dataclass
class Motion:
    mode: str  # "ground" | "air" | "static"
    t_knots: np.ndarray
    xy: np.ndarray  # (N, 2) samples at t_knots
    yaw: np.ndarray  # (N,) unwrapped
    terrain: Terrain
    ride_height: float = 0.0  # ground: centre above the contact plane; air: height above ref_z
    ref_z: float = 0.0  # air: ground height the altitude is measured from
    vibration: tuple = ()  # ((amp_rad, freq_hz, phase, axis 0=roll 1=pitch), ...)
    pitch_bias: float = 0.0
    bank: bool = True
    joints: list[JointMotion] = field(default_factory=list)
    fixed_pose: tuple | None = None  # static: (p (3,), R (3, 3))

    @staticmethod
    def fixed(p, R, terrain: Terrain) -> Motion:
        """A motion that stays at one pose (parked, or hovering in place)."""
        p = np.asarray(p, float)
        yaw = float(np.arctan2(R[1, 0], R[0, 0]))
        return Motion("static", np.zeros(1), p[None, :2], np.array([yaw]), terrain, fixed_pose=(p, np.asarray(R)))

    def __post_init__(self):
        if self.mode == "static" and self.fixed_pose is None:
            raise ValueError("a static Motion needs fixed_pose; use Motion.fixed(p, R, terrain)")
        if self.mode != "static":
            self._sxy = CubicSpline(self.t_knots, self.xy, axis=0)
            self._syaw = CubicSpline(self.t_knots, self.yaw)

    # ------------------------------------------------------------------ pose
    def planar(self, t) -> tuple[np.ndarray, np.ndarray]:
        t = np.atleast_1d(np.asarray(t, float))
        if self.mode == "static":
            return np.repeat(self.xy[:1], len(t), 0), np.full(len(t), self.yaw[0])
        return self._sxy(t), self._syaw(t)

    def pose(self, t) -> tuple[np.ndarray, np.ndarray]:
        """World position (N, 3) of the body origin and rotation R_world_body (N, 3, 3)."""
        t = np.atleast_1d(np.asarray(t, float))
        if self.mode == "static":
            p, R = self.fixed_pose
            return np.repeat(p[None], len(t), 0), np.repeat(R[None], len(t), 0)
        xy, yaw = self.planar(t)
        x, y = xy[:, 0], xy[:, 1]
        if self.mode == "air":
            roll = np.zeros_like(t)
            if self.bank:
                v = np.linalg.norm(self._sxy(t, 1), axis=1)
                # coordinated turn, softly limited to MAX_BANK_RAD (a quad-rotor yaws without it)
                roll = MAX_BANK_RAD * np.tanh(np.arctan(v * self._syaw(t, 1) / GRAVITY_MPS2) / MAX_BANK_RAD)
            roll, pitch = self._vibrate(t, roll, np.full_like(t, self.pitch_bias))
            R = rpy_to_rot(roll, pitch, yaw)
            z = np.full_like(t, self.ref_z + self.ride_height)
            return np.column_stack([x, y, z]), R
        h = self.terrain.height(x, y)
        n = self.terrain.normal(x, y)
        f = np.column_stack([np.cos(yaw), np.sin(yaw), np.zeros_like(yaw)])
        xb = f - np.sum(f * n, axis=1, keepdims=True) * n
        xb /= np.linalg.norm(xb, axis=1, keepdims=True)
        yb = np.cross(n, xb)
        R = np.stack([xb, yb, n], axis=-1)
        # the centre rides along the terrain normal; vibration (suspension) only rocks the body
        p = np.column_stack([x, y, h]) + n * self.ride_height
        if self.vibration:
            roll, pitch = self._vibrate(t, np.zeros_like(t), np.zeros_like(t))
            R = R @ rpy_to_rot(roll, pitch, np.zeros_like(t))
        return p, R

    def _vibrate(self, t, roll, pitch):
        roll, pitch = roll.copy(), pitch.copy()
        for amp, freq, ph, axis in self.vibration:
            d = amp * np.sin(2 * np.pi * freq * t + ph)
            if axis == 0:
                roll += d
            else:
                pitch += d
        return roll, pitch

    def T(self, t) -> np.ndarray:
        """T_world_body (N, 4, 4)."""
        p, R = self.pose(t)
        T = np.zeros((len(p), 4, 4))
        T[:, :3, :3] = R
        T[:, :3, 3] = p
        T[:, 3, 3] = 1
        return T

    # ------------------------------------------------------------------ derivatives
    def velocity(self, t) -> np.ndarray:
        """World velocity of the origin (N, 3), m/s; exactly 0 for static motion."""
        t = np.atleast_1d(np.asarray(t, float))
        if self.mode == "static":
            return np.zeros((len(t), 3))
        h = FD_STEP_S
        return (self.pose(t + h)[0] - self.pose(t - h)[0]) / (2 * h)

    def acceleration(self, t, h: float = 1e-3) -> np.ndarray:
        """World acceleration of the origin (N, 3), m/s^2 (central second difference)."""
        t = np.atleast_1d(np.asarray(t, float))
        if self.mode == "static":
            return np.zeros((len(t), 3))
        return (self.pose(t + h)[0] - 2 * self.pose(t)[0] + self.pose(t - h)[0]) / (h * h)

    def angular_velocity_body(self, t) -> np.ndarray:
        """Angular rate in the body frame (N, 3), rad/s: vee(R^T dR/dt)."""
        t = np.atleast_1d(np.asarray(t, float))
        if self.mode == "static":
            return np.zeros((len(t), 3))
        h = FD_STEP_S
        R0 = self.pose(t - h)[1]
        R1 = self.pose(t + h)[1]
        return so3_log(np.swapaxes(R0, 1, 2) @ R1) / (2 * h)

    def joint_angles(self, t: float) -> dict[str, float]:
        return {j.part: float(j.angle(t)) for j in self.joints}


def smooth_bump(s: np.ndarray) -> np.ndarray:
    """sin^2(pi s) on [0, 1], 0 outside: a C1 pulse of unit peak."""
    s = np.asarray(s, float)
    return np.where((s > 0) & (s < 1), np.sin(np.pi * np.clip(s, 0, 1)) ** 2, 0.0)


def dense_grid(t0: float, t1: float, dt: float = 0.01) -> np.ndarray:
    n = int(np.ceil((t1 - t0) / dt)) + 1
    return t0 + np.arange(n) * dt


def integrate_planar(t: np.ndarray, speed: np.ndarray, yaw_rate: np.ndarray, xy0, yaw0: float):
    """xy (N, 2) and yaw (N,) from speed and yaw rate sampled on a fine grid t (trapezoid)."""
    dt = np.diff(t)
    yaw = yaw0 + np.concatenate([[0.0], np.cumsum(0.5 * (yaw_rate[1:] + yaw_rate[:-1]) * dt)])
    vx, vy = speed * np.cos(yaw), speed * np.sin(yaw)
    x = xy0[0] + np.concatenate([[0.0], np.cumsum(0.5 * (vx[1:] + vx[:-1]) * dt)])
    y = xy0[1] + np.concatenate([[0.0], np.cumsum(0.5 * (vy[1:] + vy[:-1]) * dt)])
    return np.column_stack([x, y]), yaw


def path_motion_samples(
    t: np.ndarray,
    anchor,
    direction: float,
    speed: float,
    t_anchor: float,
    weave_amp: float,
    weave_len: float,
    phase: float,
):
    """Samples (xy, yaw) of a vehicle passing ``anchor`` at ``t_anchor`` with ``speed`` along a
    gently weaving line of heading ``direction``."""
    s = speed * (t - t_anchor)
    d = np.array([np.cos(direction), np.sin(direction)])
    nrm = np.array([-d[1], d[0]])
    k = 2 * np.pi / weave_len
    w = weave_amp * (np.sin(k * s + phase) - np.sin(phase))
    dw = weave_amp * k * np.cos(k * s + phase)
    xy = np.asarray(anchor, float) + s[:, None] * d + w[:, None] * nrm
    tangent = d[None, :] + dw[:, None] * nrm[None, :]
    yaw = np.unwrap(np.arctan2(tangent[:, 1], tangent[:, 0]))
    return xy, yaw
