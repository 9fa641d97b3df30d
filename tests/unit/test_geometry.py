"""Unit tests of sim/geometry.py: rotations, SE(3) and the pinhole-camera conventions."""

from __future__ import annotations

import numpy as np
import pytest

from sim import geometry as g

N_RANDOM = 200


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(20240611)


def _random_quats(rng: np.random.Generator, n: int = N_RANDOM) -> np.ndarray:
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[:, :1] < 0, -q, q)  # w >= 0, the rot_to_quat convention


def _random_axes(rng: np.random.Generator, n: int) -> np.ndarray:
    a = rng.normal(size=(n, 3))
    return a / np.linalg.norm(a, axis=-1, keepdims=True)


def _Rx(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _Ry(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _Rz(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def _assert_rotation(R: np.ndarray, tol: float = 1e-12) -> None:
    I = np.broadcast_to(np.eye(3), R.shape)
    np.testing.assert_allclose(np.swapaxes(R, -1, -2) @ R, I, atol=tol, rtol=0)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=tol, rtol=0)


# =========================================================================== quaternions
def test_quat_to_rot_orthonormal(rng):
    R = g.quat_to_rot(_random_quats(rng))
    assert R.shape == (N_RANDOM, 3, 3)
    _assert_rotation(R)


def test_quat_rot_quat_round_trip(rng):
    q = _random_quats(rng)
    q_back = g.rot_to_quat(g.quat_to_rot(q))
    assert q_back.shape == q.shape
    np.testing.assert_allclose(q_back, q, atol=1e-12, rtol=0)
    assert np.all(q_back[:, 0] >= 0)
    np.testing.assert_allclose(np.linalg.norm(q_back, axis=-1), 1.0, atol=1e-14)


def test_rot_quat_rot_round_trip(rng):
    R = np.stack([g.so3_exp(phi) for phi in rng.uniform(-np.pi, np.pi, size=(N_RANDOM, 3))])
    np.testing.assert_allclose(g.quat_to_rot(g.rot_to_quat(R)), R, atol=1e-12, rtol=0)


@pytest.mark.parametrize("axis", [0, 1, 2])
@pytest.mark.parametrize("angle", [np.pi, np.pi - 1e-9, 0.0, 1e-9, 3.0])
def test_rot_to_quat_every_branch(axis: int, angle: float):
    """Angles near pi exercise the three non-trace branches of rot_to_quat."""
    a = np.zeros(3)
    a[axis] = 1.0
    q = np.concatenate([[np.cos(angle / 2)], np.sin(angle / 2) * a])
    R = g.quat_to_rot(q)
    q_back = g.rot_to_quat(R)
    assert q_back[0] >= 0
    np.testing.assert_allclose(g.quat_to_rot(q_back), R, atol=1e-12, rtol=0)
    np.testing.assert_allclose(min(np.abs(q_back - q).max(), np.abs(q_back + q).max()), 0.0, atol=1e-12)


def test_quat_to_rot_normalises_and_is_sign_invariant(rng):
    q = _random_quats(rng, 20)
    R = g.quat_to_rot(q)
    np.testing.assert_allclose(g.quat_to_rot(3.7 * q), R, atol=1e-14)
    np.testing.assert_allclose(g.quat_to_rot(-q), R, atol=1e-14)


def test_quat_known_values():
    np.testing.assert_allclose(g.quat_to_rot([1, 0, 0, 0]), np.eye(3), atol=0)
    s = np.sqrt(0.5)
    np.testing.assert_allclose(g.quat_to_rot([s, 0, 0, s]), _Rz(np.pi / 2), atol=1e-15)
    np.testing.assert_allclose(g.quat_to_rot([s, s, 0, 0]), _Rx(np.pi / 2), atol=1e-15)


def test_quat_batch_shapes(rng):
    q = _random_quats(rng, 12).reshape(3, 4, 4)
    R = g.quat_to_rot(q)
    assert R.shape == (3, 4, 3, 3)
    assert g.rot_to_quat(R).shape == (3, 4, 4)
    np.testing.assert_allclose(g.rot_to_quat(R), q, atol=1e-12)


# =========================================================================== so(3)
def test_so3_exp_orthonormal_and_matches_quaternion(rng):
    for phi in rng.uniform(-4, 4, size=(50, 3)):
        R = g.so3_exp(phi)
        _assert_rotation(R)
        th = np.linalg.norm(phi)
        q = np.concatenate([[np.cos(th / 2)], np.sin(th / 2) * phi / th])
        np.testing.assert_allclose(R, g.quat_to_rot(q), atol=1e-12)


def test_so3_log_exp_random(rng):
    axes = _random_axes(rng, N_RANDOM)
    angles = rng.uniform(0, np.pi - 1e-3, size=N_RANDOM)
    phi = axes * angles[:, None]
    R = np.stack([g.so3_exp(p) for p in phi])
    np.testing.assert_allclose(g.so3_log(R), phi, atol=1e-9, rtol=0)  # batched
    for p, Ri in zip(phi, R, strict=True):
        np.testing.assert_allclose(g.so3_log(Ri), p, atol=1e-9, rtol=0)  # single
        np.testing.assert_allclose(g.so3_exp(g.so3_log(Ri)), Ri, atol=1e-12, rtol=0)


@pytest.mark.parametrize("angle", [0.0, 1e-15, 1e-12, 1e-10, 1e-8, 1e-6, 1e-4])
def test_so3_near_zero(rng, angle: float):
    for a in _random_axes(rng, 10):
        phi = angle * a
        R = g.so3_exp(phi)
        _assert_rotation(R)
        np.testing.assert_allclose(g.so3_log(R), phi, atol=1e-15 + 1e-9 * angle, rtol=0)


def test_so3_exp_zero_is_identity():
    np.testing.assert_array_equal(g.so3_exp(np.zeros(3)), np.eye(3))
    np.testing.assert_array_equal(g.so3_log(np.eye(3)), np.zeros(3))


@pytest.mark.parametrize("eps", [0.0, 1e-5, 1e-4, 1e-3])
def test_so3_near_pi(rng, eps: float):
    for a in _random_axes(rng, 20):
        phi = (np.pi - eps) * a
        R = g.so3_exp(phi)
        _assert_rotation(R)
        log = g.so3_log(R)
        np.testing.assert_allclose(g.so3_exp(log), R, atol=1e-9, rtol=0)
        np.testing.assert_allclose(np.linalg.norm(log), np.pi - eps, atol=1e-9)
        if eps == 0.0:  # at exactly pi, +axis and -axis are the same rotation
            err = min(np.abs(log - phi).max(), np.abs(log + phi).max())
        else:
            err = np.abs(log - phi).max()
        assert err < 1e-9


@pytest.mark.parametrize("axis", np.eye(3))
def test_so3_log_exact_half_turns(axis: np.ndarray):
    R = 2 * np.outer(axis, axis) - np.eye(3)  # rotation by pi about a coordinate axis
    log = g.so3_log(R)
    np.testing.assert_allclose(np.abs(log), np.pi * axis, atol=1e-12)
    np.testing.assert_allclose(g.so3_exp(log), R, atol=1e-12)


@pytest.mark.parametrize("eps", [1e-7, 5e-7])
def test_so3_log_precise_just_below_pi(eps: float):
    a = np.array([1.0, 2.0, 3.0]) / np.sqrt(14.0)
    R = g.so3_exp((np.pi - eps) * a)
    np.testing.assert_allclose(g.so3_exp(g.so3_log(R)), R, atol=1e-10, rtol=0)


def test_rot_angle_deg(rng):
    for a in _random_axes(rng, 10):
        assert g.rot_angle_deg(g.so3_exp(np.radians(33.0) * a)) == pytest.approx(33.0, abs=1e-9)
    assert g.rot_angle_deg(g.so3_exp(1e-9 * np.array([1.0, 0, 0]))) == pytest.approx(np.degrees(1e-9))


def test_skew_is_cross_product(rng):
    a, b = rng.normal(size=(2, 3))
    np.testing.assert_allclose(g.skew(a) @ b, np.cross(a, b), atol=1e-15)
    np.testing.assert_array_equal(g.skew(a), -g.skew(a).T)


# =========================================================================== roll, pitch, yaw
def test_rpy_matches_elementary_rotations(rng):
    for roll, pitch, yaw in rng.uniform(-np.pi, np.pi, size=(50, 3)):
        expected = _Rz(yaw) @ _Ry(pitch) @ _Rx(roll)
        np.testing.assert_allclose(g.rpy_to_rot(roll, pitch, yaw), expected, atol=1e-14, rtol=0)


@pytest.mark.parametrize("which", [0, 1, 2])
def test_rpy_single_angles(which: int):
    a = 0.7
    angles = [0.0, 0.0, 0.0]
    angles[which] = a
    expected = [_Rx, _Ry, _Rz][which](a)
    np.testing.assert_allclose(g.rpy_to_rot(*angles), expected, atol=1e-15)


def test_rpy_vectorised_and_broadcast(rng):
    roll = rng.uniform(-1, 1, size=(4, 5))
    pitch = rng.uniform(-1, 1, size=(4, 5))
    yaw = 0.3  # scalar broadcast
    R = g.rpy_to_rot(roll, pitch, yaw)
    assert R.shape == (4, 5, 3, 3)
    _assert_rotation(R)
    for i in range(4):
        for j in range(5):
            np.testing.assert_allclose(R[i, j], g.rpy_to_rot(roll[i, j], pitch[i, j], yaw), atol=0)


# =========================================================================== SE(3)
def _random_T(rng: np.random.Generator, n: int) -> np.ndarray:
    return g.make_T(g.quat_to_rot(_random_quats(rng, n)), rng.uniform(-100, 100, size=(n, 3)))


def test_make_T_layout():
    R = _Rz(0.4)
    T = g.make_T(R, [1.0, 2.0, 3.0])
    assert T.shape == (4, 4)
    np.testing.assert_array_equal(T[:3, :3], R)
    np.testing.assert_array_equal(T[:3, 3], [1, 2, 3])
    np.testing.assert_array_equal(T[3], [0, 0, 0, 1])


def test_inv_T_times_T_is_identity(rng):
    T = _random_T(rng, N_RANDOM)
    Ti = g.inv_T(T)  # batched
    np.testing.assert_allclose(Ti @ T, np.broadcast_to(np.eye(4), T.shape), atol=1e-12, rtol=0)
    np.testing.assert_allclose(T @ Ti, np.broadcast_to(np.eye(4), T.shape), atol=1e-12, rtol=0)
    for k in range(5):  # single
        np.testing.assert_allclose(g.inv_T(T[k]) @ T[k], np.eye(4), atol=1e-12, rtol=0)
        np.testing.assert_allclose(g.inv_T(T[k]), np.linalg.inv(T[k]), atol=1e-10)
    np.testing.assert_allclose(g.inv_T(Ti), T, atol=1e-12)


def test_transform_points_and_pose_from_quat(rng):
    q = _random_quats(rng, 1)[0]
    t = rng.normal(size=3)
    T = g.pose_from_quat(t, q)
    np.testing.assert_allclose(T, g.make_T(g.quat_to_rot(q), t), atol=0)
    X = rng.normal(size=(10, 3))
    Y = g.transform_points(T, X)
    Xh = np.c_[X, np.ones(10)]
    np.testing.assert_allclose(Y, (Xh @ T.T)[:, :3], atol=1e-12)
    np.testing.assert_allclose(g.transform_points(g.inv_T(T), Y), X, atol=1e-12)


def test_mujoco_camera_flip_is_involution():
    np.testing.assert_array_equal(g.R_MJCAM_CV @ g.R_MJCAM_CV, np.eye(3))
    _assert_rotation(g.R_MJCAM_CV)
    np.testing.assert_array_equal(g.GRAVITY_W, [0, 0, -g.GRAVITY_MPS2])


# =========================================================================== camera
@pytest.mark.parametrize("W, H", [(640, 480), (8, 6), (1920, 1080), (481, 321)])
@pytest.mark.parametrize("fovy_deg", [30.0, 60.0, 90.0, 120.0])
def test_intrinsics_from_fovy(W: int, H: int, fovy_deg: float):
    fovy = np.radians(fovy_deg)
    K = g.intrinsics_from_fovy(W, H, fovy)
    assert K.shape == (3, 3)
    f = 0.5 * H / np.tan(fovy / 2)
    assert K[0, 0] == pytest.approx(f, rel=1e-15)
    assert K[1, 1] == pytest.approx(f, rel=1e-15)
    assert K[0, 2] == (W - 1) / 2
    assert K[1, 2] == (H - 1) / 2
    np.testing.assert_array_equal(K[2], [0, 0, 1])
    assert K[0, 1] == 0 and K[1, 0] == 0


def test_intrinsics_top_and_bottom_edges_span_fovy():
    """The image's outer pixel edges (v = -0.5 and H - 0.5) lie at +-fovy/2."""
    W, H, fovy = 64, 48, np.radians(50.0)
    K = g.intrinsics_from_fovy(W, H, fovy)
    top = np.arctan((-0.5 - K[1, 2]) / K[1, 1])
    bottom = np.arctan((H - 0.5 - K[1, 2]) / K[1, 1])
    assert bottom - top == pytest.approx(fovy, abs=1e-12)


@pytest.mark.parametrize("W, H", [(640, 480), (1280, 720), (480, 640), (100, 100)])
@pytest.mark.parametrize("fovx_deg", [20.0, 80.0, 120.0, 150.0])
def test_fovy_from_fovx_consistent(W: int, H: int, fovx_deg: float):
    fovx = np.radians(fovx_deg)
    fovy = g.fovy_from_fovx(W, H, fovx)
    K = g.intrinsics_from_fovy(W, H, fovy)
    assert K[0, 0] == pytest.approx(0.5 * W / np.tan(fovx / 2), rel=1e-12)
    if W == H:
        assert fovy == pytest.approx(fovx, rel=1e-15)
    else:
        assert (fovy < fovx) == (H < W)


def test_project_backproject_round_trip(rng):
    K = g.intrinsics_from_fovy(640, 480, np.radians(60.0))
    n = 500
    u = rng.uniform(-50, 690, n)
    v = rng.uniform(-50, 530, n)
    z = rng.uniform(0.1, 500.0, n)
    X = g.backproject(K, u, v, z)
    assert X.shape == (n, 3)
    np.testing.assert_array_equal(X[:, 2], z)  # planar depth, not ray length
    uv = g.project(K, X)
    assert uv.shape == (n, 2)
    np.testing.assert_allclose(uv[:, 0], u, atol=1e-9, rtol=0)
    np.testing.assert_allclose(uv[:, 1], v, atol=1e-9, rtol=0)


def test_principal_point_projects_to_optical_axis():
    K = g.intrinsics_from_fovy(8, 6, np.radians(45.0))
    X = g.backproject(K, np.array([3.5]), np.array([2.5]), np.array([2.0]))
    np.testing.assert_allclose(X, [[0.0, 0.0, 2.0]], atol=1e-15)
    np.testing.assert_allclose(g.project(K, np.array([[0.0, 0.0, 7.0]])), [[3.5, 2.5]], atol=1e-15)
    # OpenCV frame: +x is right (larger u), +y is down (larger v)
    uv = g.project(K, np.array([[1.0, 1.0, 5.0]]))[0]
    assert uv[0] > 3.5 and uv[1] > 2.5


def test_pixel_grid():
    u, v = g.pixel_grid(4, 3)
    assert u.shape == v.shape == (3, 4)
    assert u.dtype == np.float64
    np.testing.assert_array_equal(u[0], [0, 1, 2, 3])
    np.testing.assert_array_equal(v[:, 0], [0, 1, 2])
    K = g.intrinsics_from_fovy(4, 3, np.radians(60.0))
    X = g.backproject(K, u.ravel(), v.ravel(), np.ones(12))
    np.testing.assert_allclose(g.project(K, X), np.c_[u.ravel(), v.ravel()], atol=1e-12)
