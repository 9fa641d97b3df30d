"""IMU: GTSAM preintegration between frames, visual-inertial initialisation, loose fusion.

The IMU frame is the body frame; poses here are T_world_body. GTSAM's PreintegrationParams use
gravity -9.81 m/s^2 along world z (MakeSharedU), the convention of the simulator.

Initialisation (needed because the agent is moving from the first frame): over the first frames,
visual odometry gives metric body poses in the first camera's frame; with the preintegrated
dv, dp of each interval, the velocities v_i and the gravity vector g solve the linear system
    p_j = p_i + v_i dt + 1/2 g dt^2 + R_i dp_ij,   v_j = v_i + g dt + R_i dv_ij
in least squares. The world is then rotated so that g points down (-z).
"""

from __future__ import annotations

import numpy as np

from sim.geometry import GRAVITY_MPS2, make_T


def preint_params(noise: dict):
    import gtsam

    p = gtsam.PreintegrationParams.MakeSharedU(GRAVITY_MPS2)
    g = noise.get("gyro_noise_density_rad_s_sqrt_hz", 1.7e-4)
    a = noise.get("accel_noise_density_m_s2_sqrt_hz", 2.0e-3)
    p.setGyroscopeCovariance(np.eye(3) * max(g, 1e-6) ** 2)
    p.setAccelerometerCovariance(np.eye(3) * max(a, 1e-5) ** 2)
    p.setIntegrationCovariance(np.eye(3) * 1e-8)
    return p


def combined_params(noise: dict):
    """PreintegrationCombinedParams for the tight mode: the white noise of ``preint_params`` plus
    the bias random walk (the sequence's imu_noise, per sqrt(Hz))."""
    import gtsam

    p = gtsam.PreintegrationCombinedParams.MakeSharedU(GRAVITY_MPS2)
    g = noise.get("gyro_noise_density_rad_s_sqrt_hz", 1.7e-4)
    a = noise.get("accel_noise_density_m_s2_sqrt_hz", 2.0e-3)
    bg = noise.get("gyro_bias_random_walk_rad_s2_sqrt_hz", 1.9e-5)
    ba = noise.get("accel_bias_random_walk_m_s3_sqrt_hz", 3.0e-3)
    p.setGyroscopeCovariance(np.eye(3) * max(g, 1e-6) ** 2)
    p.setAccelerometerCovariance(np.eye(3) * max(a, 1e-5) ** 2)
    p.setIntegrationCovariance(np.eye(3) * 1e-8)
    p.setBiasOmegaCovariance(np.eye(3) * max(bg, 1e-7) ** 2)
    p.setBiasAccCovariance(np.eye(3) * max(ba, 1e-6) ** 2)
    return p


class ImuStream:
    """The IMU samples of a sequence (t_ns, gyro, accel), cut into frame intervals. Online, samples
    are appended as they arrive (``extend``) and the ones no interval needs any more are dropped
    (``drop_before``), so the stream stays bounded over any run length."""

    def __init__(self, imu: dict[str, np.ndarray]):
        self.t = np.asarray(imu["t_ns"], np.int64)
        self.w = np.column_stack([imu["wx"], imu["wy"], imu["wz"]]).reshape(-1, 3)
        self.a = np.column_stack([imu["ax"], imu["ay"], imu["az"]]).reshape(-1, 3)

    def extend(self, t_ns: np.ndarray, gyro: np.ndarray, accel: np.ndarray) -> None:
        t_ns = np.asarray(t_ns, np.int64).reshape(-1)
        if len(t_ns) == 0:
            return
        if np.any(np.diff(t_ns) <= 0) or (len(self.t) and t_ns[0] <= self.t[-1]):
            raise ValueError("IMU samples must come in strictly increasing time order")
        self.t = np.concatenate([self.t, t_ns])
        self.w = np.concatenate([self.w, np.asarray(gyro, float).reshape(-1, 3)])
        self.a = np.concatenate([self.a, np.asarray(accel, float).reshape(-1, 3)])

    def drop_before(self, t_ns: int, keep: int = 256) -> None:
        """Forget samples before the last one at or before t_ns (amortised: only once more than
        ``keep`` samples are droppable, so an offline stream is not copied every frame)."""
        i = max(int(np.searchsorted(self.t, t_ns, side="right")) - 1, 0)
        if i > keep:
            self.t, self.w, self.a = self.t[i:], self.w[i:], self.a[i:]

    def preintegrate(self, params, t0_ns: int, t1_ns: int, bias=None):
        """PreintegratedImuMeasurements over [t0, t1) (PreintegratedCombinedMeasurements where
        ``params`` are combined_params). The samples are instantaneous rates: between two of them
        the rate is taken as linear, and each piece integrates the value at its middle (second
        order; past the last sample it holds). Holding each sample until the next instead (first
        order) errs where the rate changes: over a 0.1 s frame of a yaw rate ramping at 20 rad/s^2
        by 5e-3 rad, against 1e-6 rad (tests/unit/test_slam_parts.py). On `default`'s 130 deg/s
        turn the gyro's worst frame against the ground truth went 0.10 -> 0.013 deg (true bias
        removed; measured with a throwaway script, not in the repo)."""
        import gtsam

        bias = bias or gtsam.imuBias.ConstantBias()
        if isinstance(params, gtsam.PreintegrationCombinedParams):
            pim = gtsam.PreintegratedCombinedMeasurements(params, bias)
        else:
            pim = gtsam.PreintegratedImuMeasurements(params, bias)
        i0 = max(int(np.searchsorted(self.t, t0_ns, side="right")) - 1, 0)
        i1 = int(np.searchsorted(self.t, t1_ns, side="left"))
        for i in range(i0, i1):
            a = max(self.t[i], t0_ns)
            b = min(self.t[i + 1] if i + 1 < len(self.t) else t1_ns, t1_ns)
            if b <= a:
                continue
            acc, gyro = self.a[i], self.w[i]
            if i + 1 < len(self.t):
                f = (0.5 * (a + b) - self.t[i]) / (self.t[i + 1] - self.t[i])
                acc = acc + f * (self.a[i + 1] - acc)
                gyro = gyro + f * (self.w[i + 1] - gyro)
            pim.integrateMeasurement(acc, gyro, (b - a) * 1e-9)
        return pim


def predict(pim, T_wb: np.ndarray, v_w: np.ndarray, bias=None) -> tuple[np.ndarray, np.ndarray]:
    """(T_wb, v_w) at the end of the interval from the state at its start."""
    import gtsam

    bias = bias or gtsam.imuBias.ConstantBias()
    ns = pim.predict(gtsam.NavState(gtsam.Pose3(T_wb), v_w), bias)
    return ns.pose().matrix(), np.asarray(ns.velocity())


def init_gravity_velocity(T_wb: list[np.ndarray], pims: list) -> tuple[np.ndarray, np.ndarray]:
    """Gravity (3,) and velocities (N, 3) in the frame of the poses T_wb (N,) from the
    preintegrations of the N-1 intervals (linear least squares, see the module doc)."""
    n = len(T_wb)
    A, b = [], []
    nv = 3 * n + 3
    for i, pim in enumerate(pims):
        j = i + 1
        dt = pim.deltaTij()
        Ri = T_wb[i][:3, :3]
        # position: p_j - p_i - R_i dp = v_i dt + 1/2 g dt^2
        row = np.zeros((3, nv))
        row[:, 3 * i : 3 * i + 3] = np.eye(3) * dt
        row[:, 3 * n :] = 0.5 * np.eye(3) * dt * dt
        A.append(row)
        b.append(T_wb[j][:3, 3] - T_wb[i][:3, 3] - Ri @ np.asarray(pim.deltaPij()))
        # velocity: v_j - v_i - g dt = R_i dv
        row = np.zeros((3, nv))
        row[:, 3 * j : 3 * j + 3] = np.eye(3)
        row[:, 3 * i : 3 * i + 3] = -np.eye(3)
        row[:, 3 * n :] = -np.eye(3) * dt
        A.append(row)
        b.append(Ri @ np.asarray(pim.deltaVij()))
    x, *_ = np.linalg.lstsq(np.vstack(A), np.concatenate(b), rcond=None)
    return x[3 * n :], x[: 3 * n].reshape(n, 3)


def gravity_alignment(g: np.ndarray) -> np.ndarray:
    """T (4x4 rotation) taking the frame where gravity is ``g`` to one where it is (0, 0, -|g|)."""
    a = g / np.linalg.norm(g)
    b = np.array([0.0, 0.0, -1.0])
    v = np.cross(a, b)
    s, c = np.linalg.norm(v), float(a @ b)
    if s < 1e-12:
        R = np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    else:
        K = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
        R = np.eye(3) + K + K @ K * ((1 - c) / s**2)
    return make_T(R, np.zeros(3))
