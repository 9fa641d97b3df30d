"""Unit tests of the motion model (sim/motion.py), the IMU synthesis (sim.groundtruth.imu_measurements)
and the determinism of the world builder (sim/world.py).

No MuJoCo / OpenGL here: build_world only plans motions, and the IMU is computed from geometry.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.interpolate import CubicSpline

from sim import config
from sim.geometry import GRAVITY_W, rpy_to_rot, skew, so3_log
from sim.groundtruth import imu_measurements
from sim.motion import Motion, dense_grid, integrate_planar
from sim.terrain import Terrain
from sim.world import build_world

IMU_HZ = 200.0
RK4_SUBSTEPS = 5  # 200 Hz samples -> 1 kHz RK4 steps


def _imu(cfg: config.Scenario, **fields) -> config.ImuConfig:
    """cfg.imu at IMU_HZ with every noise density, bias walk and bias init set to 0, then ``fields``."""
    zero = dict.fromkeys(
        (
            "gyro_noise_density",
            "gyro_bias_random_walk",
            "accel_noise_density",
            "accel_bias_random_walk",
            "gyro_bias_init",
            "accel_bias_init",
        ),
        0.0,
    )
    return dataclasses.replace(cfg.imu, hz=IMU_HZ, **{**zero, **fields})


def _imu_times(t0: float, t1: float, hz: float = IMU_HZ) -> np.ndarray:
    n = int(round((t1 - t0) * hz)) + 1
    return t0 + np.arange(n) / hz


def _rot_err_deg(Ra: np.ndarray, Rb: np.ndarray) -> np.ndarray:
    return np.degrees(np.linalg.norm(so3_log(np.swapaxes(Ra, -1, -2) @ Rb), axis=-1))


def _dead_reckon(motion: Motion, t: np.ndarray, gyro: np.ndarray, accel: np.ndarray, substeps: int = RK4_SUBSTEPS):
    """Strapdown integration of IMU samples from the true state at t[0].

    The samples are interpolated with cubic splines and the ODE dR/dt = R [w]x, dv/dt = R f + g,
    dp/dt = v is integrated with classical RK4 at ``substeps`` steps per sample interval (R is
    re-orthonormalised after each step). Returns (p (N, 3), R (N, 3, 3)) at the sample times.
    """
    h = (t[1] - t[0]) / substeps
    m = (len(t) - 1) * substeps
    tt = t[0] + np.arange(2 * m + 1) * (h / 2)  # RK4 needs the inputs at t, t + h/2, t + h
    W = CubicSpline(t, gyro, axis=0)(tt)
    F = CubicSpline(t, accel, axis=0)(tt)
    p0, R0 = motion.pose(t[0])
    p, R, v = p0[0].copy(), R0[0].copy(), motion.velocity(t[0])[0].copy()

    def deriv(R, v, w, f):
        return R @ skew(w), R @ f + GRAVITY_W, v

    P, Rs = [p.copy()], [R.copy()]
    for k in range(m):
        i = 2 * k
        dR1, dv1, dp1 = deriv(R, v, W[i], F[i])
        dR2, dv2, dp2 = deriv(R + 0.5 * h * dR1, v + 0.5 * h * dv1, W[i + 1], F[i + 1])
        dR3, dv3, dp3 = deriv(R + 0.5 * h * dR2, v + 0.5 * h * dv2, W[i + 1], F[i + 1])
        dR4, dv4, dp4 = deriv(R + h * dR3, v + h * dv3, W[i + 2], F[i + 2])
        R = R + h / 6 * (dR1 + 2 * dR2 + 2 * dR3 + dR4)
        v = v + h / 6 * (dv1 + 2 * dv2 + 2 * dv3 + dv4)
        p = p + h / 6 * (dp1 + 2 * dp2 + 2 * dp3 + dp4)
        u, _, vt = np.linalg.svd(R)
        R = u @ vt
        if (k + 1) % substeps == 0:
            P.append(p.copy())
            Rs.append(R.copy())
    return np.array(P), np.array(Rs)


# =========================================================================== 1. noiseless IMU -> poses
# Measured maxima over the 5 s windows (RK4 at 1 kHz on spline-interpolated 200 Hz samples):
#   default ground agent, t in [0, 5]:     position 2.4e-5 m, rotation 1.9e-6 deg (peak |w| 127 deg/s)
#   air-threat UAV agent, t in [0.5, 5.5]: position 3.2e-4 m, rotation 4.2e-3 deg (the -110 deg/s turn
#                                          banks the UAV to 69 deg; peak |w| 251 deg/s, mostly roll rate)
#   urban ground agent, t in [2.4, 7.4]:   position 2.3e-5 m, rotation 3.5e-6 deg (both turns; peak
#                                          |w| 149 deg/s)
# Bounds: 1 cm and 0.1 deg. (With a 1 % accelerometer scale error the position error is 1.25 m; with a
# 0.05 deg/s gyro offset the rotation error is 0.25 deg: see test_dead_reckoning_detects_a_wrong_imu.)
@pytest.mark.parametrize(
    "preset, overrides, t0, mode, turns_dps",
    [
        # the 130 deg/s burst at 3.2-4.2 s plus roll/pitch vibration; frames=60 -> 5.9 s of motion
        ("default", {"frames": 60}, 0.0, "ground", (130.0,)),
        # UAV agent: the -110 deg/s turn at 4.0-5.2 s with a coordinated bank
        ("air-threat", {}, 0.5, "air", (-110.0,)),
        # both fast turns (2.5-3.3 s at 140 deg/s, 6.5-7.3 s at -150 deg/s)
        ("urban", {}, 2.4, "ground", (140.0, -150.0)),
    ],
)
def test_noiseless_imu_integrates_to_true_pose(preset, overrides, t0, mode, turns_dps):
    cfg = config.load(preset, overrides)
    t1 = t0 + 5.0
    assert cfg.duration_s >= t1 + 0.5
    world = build_world(cfg, cfg.seed)
    agent = world.agent
    assert agent.mode == mode
    if mode == "ground":
        assert agent.vibration, "the preset's ground agent should vibrate in roll and pitch"
    t = _imu_times(t0, t1)
    gyro, accel, bg, ba = imu_measurements(agent, t, _imu(cfg), np.random.default_rng(0))
    assert np.all(bg == 0) and np.all(ba == 0)
    # the window really contains the fast turns (world yaw rate reaches 90 % of each peak)
    yaw_rate_dps = np.degrees(np.gradient(agent.planar(t)[1], t))
    for peak in turns_dps:
        assert (yaw_rate_dps * np.sign(peak)).max() > 0.9 * abs(peak), f"no {peak} deg/s turn in the window"
    P, Rs = _dead_reckon(agent, t, gyro, accel)
    p_true, R_true = agent.pose(t)
    pos_err = np.linalg.norm(P - p_true, axis=1).max()
    rot_err = _rot_err_deg(R_true, Rs).max()
    assert pos_err < 0.01, f"{preset}: position error {pos_err:.3g} m"
    assert rot_err < 0.1, f"{preset}: rotation error {rot_err:.3g} deg"


def test_dead_reckoning_detects_a_wrong_imu():
    """The check above has teeth: a 1 % accelerometer scale error or a 0.05 deg/s gyro offset
    breaks it (the reference integrator is not so forgiving that anything passes)."""
    cfg = config.load("default", {"frames": 60})
    agent = build_world(cfg, cfg.seed).agent
    t = _imu_times(0.0, 5.0)
    gyro, accel, _, _ = imu_measurements(agent, t, _imu(cfg), np.random.default_rng(0))
    p_true, R_true = agent.pose(t)
    P, _ = _dead_reckon(agent, t, gyro, accel * 1.01)
    assert np.linalg.norm(P - p_true, axis=1).max() > 0.05
    _, Rs = _dead_reckon(agent, t, gyro + np.radians([0.0, 0.0, 0.05]), accel)
    assert _rot_err_deg(R_true, Rs).max() > 0.2


# =========================================================================== 2. noise statistics
N_NOISE = 40_000


@pytest.fixture(scope="module")
def static_motion() -> Motion:
    terrain = Terrain.random(np.random.default_rng(0), (0.0, 0.0), 500.0, 5.0)
    R = rpy_to_rot(0.1, -0.2, 0.7)  # tilted, so gravity shows on every accelerometer axis
    return Motion.fixed([3.0, -2.0, 1.5], R, terrain)


def _static_truth(motion: Motion) -> tuple[np.ndarray, np.ndarray]:
    R = motion.fixed_pose[1]
    return np.zeros(3), R.T @ -GRAVITY_W


def test_static_truth(static_motion):
    cfg = config.load("default")
    t = _imu_times(0.0, 1.0)
    gyro, accel, _, _ = imu_measurements(static_motion, t, _imu(cfg), np.random.default_rng(1))
    w_true, f_true = _static_truth(static_motion)
    np.testing.assert_array_equal(gyro, np.broadcast_to(w_true, gyro.shape))
    np.testing.assert_allclose(accel, np.broadcast_to(f_true, accel.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(accel, axis=1), 9.81, atol=1e-12)


def test_white_noise_std(static_motion):
    cfg = config.load("default")
    noise = _imu(cfg, gyro_noise_density=cfg.imu.gyro_noise_density, accel_noise_density=cfg.imu.accel_noise_density)
    assert noise.gyro_noise_density > 0 and noise.accel_noise_density > 0
    t = np.arange(N_NOISE) / IMU_HZ
    dt = 1.0 / IMU_HZ
    gyro, accel, bg, ba = imu_measurements(static_motion, t, noise, np.random.default_rng(2))
    assert np.all(bg == 0) and np.all(ba == 0)
    w_true, f_true = _static_truth(static_motion)
    g_std = (gyro - w_true).std(axis=0)
    a_std = (accel - f_true).std(axis=0)
    np.testing.assert_allclose(g_std, noise.gyro_noise_density / np.sqrt(dt), rtol=0.03)
    np.testing.assert_allclose(a_std, noise.accel_noise_density / np.sqrt(dt), rtol=0.03)
    # zero mean
    assert np.all(np.abs((gyro - w_true).mean(axis=0)) < 5 * g_std / np.sqrt(N_NOISE))
    assert np.all(np.abs((accel - f_true).mean(axis=0)) < 5 * a_std / np.sqrt(N_NOISE))


def test_bias_random_walk_increments(static_motion):
    cfg = config.load("default")
    noise = _imu(
        cfg, gyro_bias_random_walk=cfg.imu.gyro_bias_random_walk, accel_bias_random_walk=cfg.imu.accel_bias_random_walk
    )
    assert noise.gyro_bias_random_walk > 0 and noise.accel_bias_random_walk > 0
    t = np.arange(N_NOISE) / IMU_HZ
    dt = 1.0 / IMU_HZ
    gyro, accel, bg, ba = imu_measurements(static_motion, t, noise, np.random.default_rng(3))
    np.testing.assert_array_equal(bg[0], 0.0)  # bias_init = 0: the walk starts at 0
    np.testing.assert_array_equal(ba[0], 0.0)
    np.testing.assert_allclose(np.diff(bg, axis=0).std(axis=0), noise.gyro_bias_random_walk * np.sqrt(dt), rtol=0.03)
    np.testing.assert_allclose(np.diff(ba, axis=0).std(axis=0), noise.accel_bias_random_walk * np.sqrt(dt), rtol=0.03)
    # white noise is 0: the measurements are truth + bias exactly
    w_true, f_true = _static_truth(static_motion)
    np.testing.assert_allclose(gyro - w_true, bg, atol=1e-15)
    np.testing.assert_allclose(accel - f_true, ba, atol=1e-12)


def test_initial_bias_std(static_motion):
    cfg = config.load("default")
    noise = _imu(cfg, gyro_bias_init=cfg.imu.gyro_bias_init, accel_bias_init=cfg.imu.accel_bias_init)
    assert noise.gyro_bias_init > 0 and noise.accel_bias_init > 0
    t = _imu_times(0.0, 0.05)
    w_true, f_true = _static_truth(static_motion)
    g0, a0 = [], []
    for seed in range(300):
        gyro, accel, bg, ba = imu_measurements(static_motion, t, noise, np.random.default_rng(seed))
        # no walk: the bias is constant over the run, and it is all the measurement error
        np.testing.assert_array_equal(bg, np.broadcast_to(bg[0], bg.shape))
        np.testing.assert_array_equal(ba, np.broadcast_to(ba[0], ba.shape))
        np.testing.assert_allclose(gyro - w_true, bg, atol=1e-15)
        np.testing.assert_allclose(accel - f_true, ba, atol=1e-12)
        g0.append(bg[0])
        a0.append(ba[0])
    g0, a0 = np.array(g0), np.array(a0)
    # 300 seeds x 3 axes pooled: the std estimate has a relative spread of ~2.4 %
    assert np.sqrt(np.mean(g0**2)) == pytest.approx(noise.gyro_bias_init, rel=0.10)
    assert np.sqrt(np.mean(a0**2)) == pytest.approx(noise.accel_bias_init, rel=0.10)
    for x, s in ((g0, noise.gyro_bias_init), (a0, noise.accel_bias_init)):
        np.testing.assert_allclose(np.sqrt(np.mean(x**2, axis=0)), s, rtol=0.2)  # per axis, looser
        assert np.all(np.abs(x.mean(axis=0)) < 5 * s / np.sqrt(len(x)))


def test_bias_is_measured_minus_truth_on_a_moving_agent():
    """With white noise 0 the returned biases are exactly measured - noiseless measurement."""
    cfg = config.load("default", {"frames": 60})
    agent = build_world(cfg, cfg.seed).agent
    t = _imu_times(0.0, 5.0)
    g_true, a_true, _, _ = imu_measurements(agent, t, _imu(cfg), np.random.default_rng(0))
    noise = dataclasses.replace(cfg.imu, hz=IMU_HZ, gyro_noise_density=0.0, accel_noise_density=0.0)
    assert noise.gyro_bias_init > 0 and noise.gyro_bias_random_walk > 0
    gyro, accel, bg, ba = imu_measurements(agent, t, noise, np.random.default_rng(4))
    assert np.abs(bg).max() > 0 and np.abs(ba).max() > 0
    np.testing.assert_allclose(gyro - g_true, bg, rtol=0, atol=1e-12)
    np.testing.assert_allclose(accel - a_true, ba, rtol=0, atol=1e-12)


# =========================================================================== 3. motion sanity
@pytest.fixture(scope="module")
def default_world():
    cfg = config.load("default")
    return build_world(cfg, cfg.seed)


def _fd_velocity(motion: Motion, t: np.ndarray, h: float = 1e-3) -> np.ndarray:
    """Central difference of pose() positions over h (t - h/2 .. t + h/2)."""
    return (motion.pose(t + h / 2)[0] - motion.pose(t - h / 2)[0]) / h


def _times(world) -> np.ndarray:
    return np.linspace(0.0, world.scenario.duration_s, 400)


def test_agent_velocity_matches_finite_difference(default_world):
    t = _times(default_world)
    v = default_world.agent.velocity(t)
    assert np.linalg.norm(v, axis=1).min() > 0.5  # it moves
    np.testing.assert_allclose(v, _fd_velocity(default_world.agent, t), rtol=0, atol=1e-4)


def test_target_velocities(default_world):
    t = _times(default_world)
    assert len(default_world.targets) == 6
    moving = static = 0
    for tg in default_world.targets:
        m = tg.motion
        v = m.velocity(t)
        assert v.shape == (len(t), 3)
        if tg.behaviour in ("parked", "hover"):
            assert m.mode == "static", tg.name
            assert np.all(v == 0.0), tg.name
            p, R = m.pose(t)
            assert np.all(p == p[0]) and np.all(R == R[0]), tg.name
            static += 1
        else:
            assert m.mode != "static", tg.name
            assert np.linalg.norm(v, axis=1).min() > 1.0, tg.name
            moving += 1
        np.testing.assert_allclose(v, _fd_velocity(m, t), rtol=0, atol=1e-4, err_msg=tg.name)
    assert moving == 3 and static == 3


def test_rotations_are_orthonormal(default_world):
    t = _times(default_world)
    for name, m in [("agent", default_world.agent)] + [(tg.name, tg.motion) for tg in default_world.targets]:
        _, R = m.pose(t)
        np.testing.assert_allclose(np.swapaxes(R, 1, 2) @ R, np.broadcast_to(np.eye(3), R.shape), atol=1e-9)
        np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-9, err_msg=name)


def _flat_terrain(height: float = 0.0) -> Terrain:
    hills = np.array([[0.0, 0.0, 30.0, 0.0], [50.0, -20.0, 40.0, 0.0]])  # amplitude 0
    swells = np.array([[0.05, 0.02, 0.3, 0.0]])
    t = Terrain(np.zeros(2), 500.0, hills, swells)
    assert np.all(t.height(np.linspace(-100, 100, 7), np.linspace(-50, 80, 7)) == height)
    return t


@pytest.mark.parametrize("rate", [0.3, -1.2, np.radians(130)])
def test_constant_yaw_rate_angular_velocity(rate):
    t = dense_grid(-1.0, 6.0, 0.005)
    xy, yaw = integrate_planar(t, np.full(len(t), 7.0), np.full(len(t), rate), (10.0, -5.0), 0.4)
    m = Motion("ground", t, xy, yaw, _flat_terrain(), ride_height=0.0, vibration=())
    ts = np.linspace(0.0, 5.0, 301)
    w = m.angular_velocity_body(ts)
    np.testing.assert_allclose(w, np.broadcast_to([0.0, 0.0, rate], w.shape), rtol=0, atol=1e-6)
    # and the body stays level on the flat ground, at z = 0, heading = yaw
    p, R = m.pose(ts)
    np.testing.assert_allclose(p[:, 2], 0.0, atol=1e-12)
    np.testing.assert_allclose(R[:, :, 2], np.broadcast_to([0.0, 0.0, 1.0], (len(ts), 3)), atol=1e-12)
    np.testing.assert_allclose(np.unwrap(np.arctan2(R[:, 1, 0], R[:, 0, 0])), m.planar(ts)[1], atol=1e-9)


def _check_on_terrain(m: Motion, ts: np.ndarray) -> None:
    p, R = m.pose(ts)
    xy, yaw = m.planar(ts)
    n = m.terrain.normal(xy[:, 0], xy[:, 1])
    np.testing.assert_allclose(R[:, :, 2], n, rtol=0, atol=1e-12)
    # the centre rides along the normal above the contact point
    h = m.terrain.height(xy[:, 0], xy[:, 1])
    np.testing.assert_allclose(p, np.column_stack([xy, h]) + m.ride_height * n, atol=1e-9)
    # the forward axis is the heading (cos yaw, sin yaw, 0) projected onto the tangent plane: it
    # lies in the plane of heading and normal, on the heading's side
    f = np.column_stack([np.cos(yaw), np.sin(yaw), np.zeros_like(yaw)])
    np.testing.assert_allclose(np.sum(R[:, :, 0] * np.cross(f, n), axis=1), 0.0, atol=1e-12)
    assert np.all(np.sum(R[:, :, 0] * f, axis=1) > 0.9)


def test_ground_body_z_is_terrain_normal():
    terrain = Terrain.random(np.random.default_rng(7), (0.0, 0.0), 500.0, 12.0)
    t = dense_grid(-1.0, 8.0, 0.005)
    speed = 9.0 + 2.0 * np.sin(t)
    xy, yaw = integrate_planar(t, speed, 0.6 * np.sin(0.7 * t), (-20.0, 15.0), 1.0)
    m = Motion("ground", t, xy, yaw, terrain, ride_height=0.9, vibration=())
    ts = np.linspace(0.0, 7.0, 500)
    # the terrain is not flat along the path: the test means something
    assert np.degrees(np.arccos(m.terrain.normal(*m.planar(ts)[0].T)[:, 2])).max() > 2.0
    _check_on_terrain(m, ts)


def test_default_agent_without_vibration_follows_terrain_normal(default_world):
    agent = default_world.agent
    assert agent.mode == "ground" and agent.vibration
    _check_on_terrain(dataclasses.replace(agent, vibration=()), _times(default_world))
    for tg in default_world.targets:
        if tg.motion.mode == "ground":
            _check_on_terrain(dataclasses.replace(tg.motion, vibration=()), _times(default_world))


# =========================================================================== 4. world determinism
def _fingerprint(world):
    t = world.times
    return (
        world.agent.T(t),
        [tg.motion.T(t) for tg in world.targets],
        [tg.motion.velocity(t) for tg in world.targets],
        np.array([c.pos for c in world.clutter]),
        np.array([c.size for c in world.clutter]),
        [c.kind for c in world.clutter],
        world.terrain.hills,
        world.terrain.swells,
    )


def test_world_is_deterministic():
    cfg = config.load("default")
    a, b = build_world(cfg, 5), build_world(cfg, 5)
    assert len(a.times) == cfg.frames
    np.testing.assert_array_equal(a.times, b.times)
    fa, fb = _fingerprint(a), _fingerprint(b)
    np.testing.assert_array_equal(fa[0], fb[0])
    assert len(fa[1]) == len(fb[1]) == len(cfg.targets)
    for x, y in zip(fa[1], fb[1], strict=True):
        np.testing.assert_array_equal(x, y)
    for x, y in zip(fa[2], fb[2], strict=True):
        np.testing.assert_array_equal(x, y)
    assert len(a.clutter) > 0
    np.testing.assert_array_equal(fa[3], fb[3])
    np.testing.assert_array_equal(fa[4], fb[4])
    assert fa[5] == fb[5]
    np.testing.assert_array_equal(fa[6], fb[6])
    np.testing.assert_array_equal(fa[7], fb[7])
    assert [(tg.name, tg.unit, tg.paint) for tg in a.targets] == [(tg.name, tg.unit, tg.paint) for tg in b.targets]
    # the same world twice gives the same IMU with the same noise seed
    t = _imu_times(0.0, 2.0)
    for x, y in zip(
        imu_measurements(a.agent, t, cfg.imu, np.random.default_rng(9)),
        imu_measurements(b.agent, t, cfg.imu, np.random.default_rng(9)),
        strict=True,
    ):
        np.testing.assert_array_equal(x, y)


def test_different_seed_gives_different_world():
    cfg = config.load("default")
    a, c = build_world(cfg, 5), build_world(cfg, 6)
    fa, fc = _fingerprint(a), _fingerprint(c)
    assert not np.array_equal(fa[0], fc[0])  # agent path
    assert any(not np.array_equal(x, y) for x, y in zip(fa[1], fc[1], strict=True))  # targets
    assert fa[3].shape != fc[3].shape or not np.array_equal(fa[3], fc[3])  # clutter
    assert not np.array_equal(fa[6], fc[6])  # terrain
