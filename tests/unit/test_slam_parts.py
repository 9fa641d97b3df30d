"""SLAM parts against synthetic truth (GTSAM-style: make truth, add noise, estimate, compare)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from perception.slam import frontend as fe
from perception.slam.imu import ImuStream, gravity_alignment, init_gravity_velocity, predict, preint_params
from perception.slam.objects import Tracker, scene_flow_moving
from sim.geometry import inv_T, make_T, rot_angle_deg, so3_exp

K = np.array([[380.0, 0, 319.5], [0, 380.0, 239.5], [0, 0, 1]])


def _scene(rng, n=300):
    P = np.column_stack([rng.uniform(-20, 20, n), rng.uniform(-5, 3, n), rng.uniform(5, 60, n)])
    T = make_T(so3_exp([0.02, -0.15, 0.01]), [0.4, -0.05, 1.2])  # camera k-1 -> k
    X = P @ T[:3, :3].T + T[:3, 3]
    uv = np.column_stack([K[0, 0] * X[:, 0] / X[:, 2] + K[0, 2], K[1, 1] * X[:, 1] / X[:, 2] + K[1, 2]])
    return P, T, uv


def test_pnp_lm_recovers_a_known_pose_under_noise_and_outliers():
    rng = np.random.default_rng(0)
    P, T, uv = _scene(rng)
    uv_n = uv + rng.normal(0, 0.5, uv.shape)
    bad = rng.choice(len(uv), 60, replace=False)  # 20 % outliers
    uv_n[bad] += rng.uniform(20, 80, (60, 2)) * rng.choice([-1, 1], (60, 2))
    T_est, inl = fe.pnp(K, P, uv_n)
    assert T_est is not None
    assert rot_angle_deg(T_est[:3, :3].T @ T[:3, :3]) < 0.1
    assert np.linalg.norm(T_est[:3, 3] - T[:3, 3]) < 0.05
    assert not inl[bad].any() and inl.sum() > 0.9 * (len(P) - 60)


def test_lm_converges_from_a_perturbed_start_and_the_prior_pulls():
    rng = np.random.default_rng(1)
    P, T, uv = _scene(rng)
    start = make_T(so3_exp([0.03, 0.02, -0.04]), [0.3, -0.2, 0.1]) @ T
    T_est = fe.refine_lm(K, P, uv, start, iters=20)
    assert rot_angle_deg(T_est[:3, :3].T @ T[:3, :3]) < 1e-4 and np.linalg.norm(T_est[:3, 3] - T[:3, 3]) < 1e-5
    # a strong prior elsewhere moves the estimate towards it
    other = make_T(np.eye(3), [0.5, 0, 0]) @ T
    T_p = fe.refine_lm(K, P, uv, T, prior=(other, np.eye(6) * 1e9), iters=20)
    assert np.linalg.norm(T_p[:3, 3] - other[:3, 3]) < np.linalg.norm(T[:3, 3] - other[:3, 3]) / 2


def _lm_reference(K, P, uv, T, iters=10, huber_px=1.5, prior=None):
    """refine_lm's numpy form (session 35): the (2N, 6) Jacobian and its products."""

    def cost(T):
        e = fe.reprojection_errors(K, P, uv, T)
        e = e[np.isfinite(e)]
        c = float(np.sum(np.where(e <= huber_px, 1.0, huber_px / np.maximum(e, 1e-12)) * e**2))
        if prior is not None:
            d = fe.se3_log(prior[0] @ np.linalg.inv(T))
            c += float(d @ prior[1] @ d)
        return c

    lam = 1e-3
    for _ in range(iters):
        X = P @ T[:3, :3].T + T[:3, 3]
        ok = X[:, 2] > 1e-3
        Xo = X[ok]
        r = np.column_stack([K[0, 0] * Xo[:, 0] / Xo[:, 2] + K[0, 2], K[1, 1] * Xo[:, 1] / Xo[:, 2] + K[1, 2]])
        r = r - uv[ok]
        n = np.linalg.norm(r, axis=1)
        w = np.repeat(np.where(n <= huber_px, 1.0, huber_px / np.maximum(n, 1e-12)), 2)
        J = fe.pixel_jacobian(K, Xo).reshape(-1, 6)
        H, g = J.T @ (J * w[:, None]), J.T @ (w * r.reshape(-1))
        c = float(np.sum(w[::2] * n**2))
        if prior is not None:
            d = fe.se3_log(prior[0] @ np.linalg.inv(T))
            H, g, c = H + prior[1], g - prior[1] @ d, c + float(d @ prior[1] @ d)
        xi = np.linalg.solve(H + lam * np.diag(np.diag(H) + 1e-9), -g)
        T_new = fe.se3_exp(xi) @ T
        if cost(T_new) < c:
            T, lam = T_new, lam * 0.3
            if np.linalg.norm(xi) < 1e-9:
                break
        else:
            lam *= 10
    return T


@pytest.mark.parametrize("with_prior", [False, True])
def test_the_compiled_lm_takes_the_steps_of_its_numpy_form(with_prior):
    """refine_lm (compiled) against its numpy form on noisy views with outliers and points behind
    the camera: the same pose to 1e-9 (the sums only run in another order)."""
    rng = np.random.default_rng(11)
    for _ in range(30):
        P, T, uv = _scene(rng, int(rng.integers(8, 400)))
        uv = uv + rng.normal(0, 0.5, uv.shape)
        out = rng.random(len(uv)) < 0.15
        uv[out] += rng.normal(0, 30, (out.sum(), 2))
        P[: int(rng.integers(0, 3))] *= [1, 1, -1]  # behind the camera: left out
        start = make_T(so3_exp(rng.normal(0, 0.02, 3)), rng.normal(0, 0.2, 3)) @ T
        prior = (make_T(so3_exp(rng.normal(0, 0.01, 3)), T[:3, 3]), np.diag(rng.uniform(1, 1e4, 6)))
        prior = prior if with_prior else None
        ref = _lm_reference(K, P, uv, start, prior=prior)
        np.testing.assert_allclose(fe.refine_lm(K, P, uv, start, prior=prior), ref, atol=1e-9)


def test_the_compiled_se3_exp_and_log_are_the_numpy_ones():
    rng = np.random.default_rng(12)
    xis = [np.concatenate([rng.normal(0, 2, 3), rng.normal(0, s, 3)]) for s in (1e-13, 1e-10, 1e-6, 0.3, 1.5)]
    axis = rng.normal(size=3)
    xis.append(np.concatenate([[1.0, 2.0, 3.0], (np.pi - 1e-4) * axis / np.linalg.norm(axis)]))  # near pi
    for xi in xis:
        np.testing.assert_allclose(fe._se3_exp(xi), fe.se3_exp(xi), atol=1e-12)
        T = fe.se3_exp(xi)
        np.testing.assert_allclose(fe._se3_log(T), fe.se3_log(T), atol=1e-9)
        np.testing.assert_allclose(fe._inv_T(T), inv_T(T), atol=1e-12)


def test_se3_exp_log_inverse():
    rng = np.random.default_rng(2)
    for _ in range(20):
        xi = np.concatenate([rng.normal(0, 2, 3), rng.normal(0, 0.8, 3)])
        np.testing.assert_allclose(fe.se3_log(fe.se3_exp(xi)), xi, atol=1e-9)


def test_flow_matches_follow_the_flow_and_snap_to_keypoints():
    rng = np.random.default_rng(3)
    uv0 = rng.uniform(20, 300, (50, 2))
    desc = rng.integers(0, 256, (50, 32), dtype=np.uint8)
    prev = fe.Features(uv0, desc, np.full(50, 10.0), np.zeros(50, int))
    flow = np.zeros((480, 640, 2), np.float32)
    flow[..., 0] = 3.0
    flow[..., 1] = -2.0
    cur = fe.Features(uv0 + [3.3, -1.8], desc.copy(), np.full(50, 10.0), np.zeros(50, int))
    idx, uv, cur_idx = fe.flow_matches(prev, cur, flow)
    assert (cur_idx == np.arange(50)).all() and len(idx) == 50
    np.testing.assert_allclose(uv, uv0 + [3.3, -1.8])


def _flow_matches_reference(prev, cur, flow, radius=2.5, max_hamming=64):
    """flow_matches' numpy / scipy form (session 35): a k-d tree's ball query, then a lexsort."""
    from scipy.spatial import cKDTree

    pred = prev.uv + fe.sample_flow(flow, prev.uv)
    H, W = flow.shape[:2]
    idx = np.flatnonzero((pred[:, 0] >= 0) & (pred[:, 0] <= W - 1) & (pred[:, 1] >= 0) & (pred[:, 1] <= H - 1))
    uv, cur_idx = pred[idx].copy(), np.full(len(idx), -1)
    cand = cKDTree(cur.uv).query_ball_point(uv, radius)
    counts = np.array([len(c) for c in cand], np.int64)
    if counts.sum():
        n = np.repeat(np.arange(len(idx)), counts)
        c = np.concatenate([np.asarray(x, np.int64) for x in cand if x])
        ham = fe._POPCOUNT[np.bitwise_xor(cur.desc[c], prev.desc[idx[n]])].sum(1)
        o = np.lexsort((c, ham, n))
        first = o[np.r_[True, n[o][1:] != n[o][:-1]]]
        best = first[ham[first] <= max_hamming]
        uv[n[best]], cur_idx[n[best]] = cur.uv[c[best]], c[best]
    return idx, uv, cur_idx


def test_the_compiled_flow_matches_are_the_ball_querys():
    """flow_matches' grid of radius-wide cells finds what scipy's k-d tree ball query found, the
    radius itself included: keypoints and predictions on a half-pixel lattice put many candidates
    exactly 2.5 px away, and repeated descriptors make ties of the Hamming distance."""
    rng = np.random.default_rng(14)
    flow = np.zeros((101, 101, 2), np.float32)
    for _ in range(100):
        m, n = int(rng.integers(1, 400)), int(rng.integers(1, 300))
        cu = rng.uniform(0, 100, (m, 2))
        cu[: m // 3] = np.round(cu[: m // 3] * 2) / 2
        desc_c = rng.integers(0, 256, (m, 32), dtype=np.uint8)
        desc_c[::5] = desc_c[0]
        pu = np.round(rng.uniform(-2, 102, (n, 2)) * 2) / 2  # some outside the image
        desc_p = rng.integers(0, 256, (n, 32), dtype=np.uint8)
        desc_p[::7] = desc_c[0]
        prev = fe.Features(pu, desc_p, np.ones(n), np.zeros(n, np.int64))
        cur = fe.Features(cu, desc_c, np.ones(m), np.zeros(m, np.int64))
        for limit in (64, 128):
            got = fe.flow_matches(prev, cur, flow, max_hamming=limit)
            for a, b in zip(got, _flow_matches_reference(prev, cur, flow, max_hamming=limit), strict=True):
                np.testing.assert_array_equal(a, b)


def test_flow_matches_pick_the_least_hamming_candidate_and_respect_the_limit():
    """Three keypoints within the radius of one prediction: the one of least Hamming distance wins,
    the lower index on a tie; a prediction whose only candidate is too far in Hamming keeps the
    flow position."""
    flow = np.zeros((100, 100, 2), np.float32)
    d0 = np.zeros((2, 32), np.uint8)
    prev = fe.Features(np.array([[50.0, 50.0], [20.0, 20.0]]), d0, np.full(2, 5.0), np.zeros(2, int))
    cur_desc = np.zeros((5, 32), np.uint8)
    cur_desc[0, :2] = 0xFF  # 16 bits off
    cur_desc[1, :1] = 0x0F  # 4 bits off
    cur_desc[2, :1] = 0xF0  # 4 bits off too: a tie, the lower index (1) wins
    cur_desc[3] = 0xFF  # 256 bits off: beyond max_hamming, prediction 1 keeps the flow position
    cur_desc[4, :1] = 0x01  # out of the radius of both
    cur_uv = np.array([[51.0, 50.0], [50.0, 51.5], [49.0, 49.0], [21.0, 20.0], [80.0, 80.0]])
    cur = fe.Features(cur_uv, cur_desc, np.full(5, 5.0), np.zeros(5, int))
    idx, uv, cur_idx = fe.flow_matches(prev, cur, flow)
    assert idx.tolist() == [0, 1] and cur_idx.tolist() == [1, -1]
    np.testing.assert_allclose(uv, [[50.0, 51.5], [20.0, 20.0]])


def test_pixel_jacobian_matches_finite_differences():
    """refine_lm's closed-form d pixel / d xi (left perturbation) against central differences."""
    X = np.random.default_rng(5).uniform([-4, -3, 2], [4, 3, 30], (20, 3))

    def proj(T):
        Y = X @ T[:3, :3].T + T[:3, 3]
        return np.column_stack([K[0, 0] * Y[:, 0] / Y[:, 2] + K[0, 2], K[1, 1] * Y[:, 1] / Y[:, 2] + K[1, 2]])

    num = np.stack([(proj(fe.se3_exp(e * 1e-6)) - proj(fe.se3_exp(-e * 1e-6))) / 2e-6 for e in np.eye(6)], axis=2)
    np.testing.assert_allclose(fe.pixel_jacobian(K, X), num, rtol=1e-5, atol=1e-4)


def test_moving_rule_on_hand_made_scene_flow():
    """A target moving 0.5 m per frame across the view is moving; the static world is not."""
    H, W = 120, 160
    Kc = np.array([[100.0, 0, 79.5], [0, 100.0, 59.5], [0, 0, 1]])
    depth = np.full((H, W), 20.0, np.float32)
    mask = np.zeros((H, W), bool)
    mask[40:80, 60:100] = True
    T0 = np.eye(4)
    T1 = make_T(np.eye(3), [0.0, 0.0, 1.0])  # the camera moves 1 m forward
    depth1 = np.full((H, W), 19.0, np.float32)  # static world, 1 m closer
    # static: flow of the camera motion only (points at 20 m, camera +1 m along z)
    v, u = np.mgrid[0:H, 0:W].astype(np.float32)
    x, y = (u - 79.5) / 100 * 20, (v - 59.5) / 100 * 20
    flow_static = np.stack([100 * x / 19 + 79.5 - u, 100 * y / 19 + 59.5 - v], -1).astype(np.float32)
    m, share = scene_flow_moving(mask, depth, depth1, flow_static, Kc, T0, T1, baseline_m=0.4)
    assert m is False and share < 0.05
    flow_moving = flow_static.copy()
    flow_moving[mask, 0] += 100 * 0.5 / 19  # 0.5 m sideways at 19 m
    m, share = scene_flow_moving(mask, depth, depth1, flow_moving, Kc, T0, T1, baseline_m=0.4)
    assert m is True and share > 0.9
    # depth noise along the ray alone does not make it move
    noisy = depth1 + np.random.default_rng(0).normal(0, 0.8, depth1.shape).astype(np.float32)
    m, _ = scene_flow_moving(mask, depth, noisy, flow_static, Kc, T0, T1, baseline_m=0.4)
    assert m is False
    # the threshold is configurable and its unit is metres per frame interval
    m, _ = scene_flow_moving(mask, depth, depth1, flow_moving, Kc, T0, T1, threshold_m=0.6, baseline_m=0.4)
    assert m is False


def test_tracker_keeps_ids_through_motion():
    tr = Tracker()
    a = np.zeros((50, 50), bool)
    a[10:20, 10:20] = True
    b = np.zeros((50, 50), bool)
    b[30:40, 30:45] = True
    first = tr.associate(0, {1: a, 2: b}, None)
    flow = np.zeros((50, 50, 2), np.float32)
    flow[..., 0] = 3
    a2, b2 = np.roll(a, 3, axis=1), np.roll(b, 3, axis=1)
    second = tr.associate(1, {7: b2, 9: a2}, flow)  # tags change between frames, tracks do not
    assert second[9].id == first[1].id and second[7].id == first[2].id
    c = np.zeros((50, 50), bool)
    c[0:5, 40:50] = True
    third = tr.associate(2, {1: c}, flow)
    assert third[1].id not in (first[1].id, first[2].id)


def test_warp_mask_moves_each_pixel_by_its_flow_and_clips_at_the_border():
    from perception.slam.objects import warp_mask

    m = np.zeros((30, 40), bool)
    m[5:9, 30:38] = True
    m[20, 2] = True
    flow = np.zeros((30, 40, 2), np.float32)
    flow[..., 0], flow[..., 1] = 4.4, -1.6  # rounds to (+4, -2)
    ref = np.zeros_like(m)
    ref[3:7, 34:40] = True  # the columns past the border land on the last one
    ref[18, 6] = True
    np.testing.assert_array_equal(warp_mask(m, flow), ref)
    assert not warp_mask(np.zeros_like(m), flow).any()


def _scenario_imu(scenario, runner, t_end, hz=200.0):
    t = np.arange(0, t_end + 1e-9, 1 / hz)
    w = np.array([runner.actualAngularVelocity(x) for x in t])
    a = np.array([runner.actualSpecificForce(x) for x in t])
    d = {"t_ns": np.rint(t * 1e9).astype(np.int64)}
    for j, c in enumerate("xyz"):
        d[f"w{c}"] = w[:, j]
        d[f"a{c}"] = a[:, j]
    return ImuStream(d)


def test_preintegration_predicts_gtsam_scenario():
    import gtsam

    sc = gtsam.ConstantTwistScenario(np.array([0.1, -0.2, 0.6]), np.array([3.0, 0.2, 0.1]))
    params = preint_params({})
    runner = gtsam.ScenarioRunner(sc, params, 0.005, gtsam.imuBias.ConstantBias())
    imu = _scenario_imu(sc, runner, 2.0)
    T0, v0 = sc.pose(0.5).matrix(), sc.velocity_n(0.5)
    pim = imu.preintegrate(params, int(0.5e9), int(0.6e9))
    assert pim.deltaTij() == pytest.approx(0.1)
    T1, v1 = predict(pim, T0, v0)
    T_true = sc.pose(0.6).matrix()
    assert np.linalg.norm(T1[:3, 3] - T_true[:3, 3]) < 1e-4
    assert rot_angle_deg(T1[:3, :3].T @ T_true[:3, :3]) < 1e-3
    np.testing.assert_allclose(v1, sc.velocity_n(0.6), atol=2e-3)


def test_preintegration_follows_a_changing_rate():
    """A yaw rate ramping at 20 rad/s^2 (a turn's onset), sampled at 200 Hz, frames not on the
    samples: the rotation over a frame comes out to 1e-6 rad (holding each sample would err by
    alpha * dt_sample * T / 2 = 5e-3 rad)."""
    hz, alpha, w0 = 200.0, 20.0, 0.3
    t = np.arange(0, 1.0 + 1e-9, 1 / hz)
    d = {"t_ns": np.rint(t * 1e9).astype(np.int64), "wx": 0 * t, "wy": 0 * t, "wz": w0 + alpha * t}
    d.update({"ax": 0 * t, "ay": 0 * t, "az": 9.81 + 0 * t})
    imu = ImuStream(d)
    t0, t1 = 0.2013, 0.3013
    pim = imu.preintegrate(preint_params({}), int(t0 * 1e9), int(t1 * 1e9))
    yaw = np.asarray(pim.deltaRij().ypr())[0]
    expected = w0 * (t1 - t0) + 0.5 * alpha * (t1**2 - t0**2)
    assert abs(yaw - expected) < 1e-6


def test_first_pose_puts_the_world_up_along_gravity():
    """The first frame's pose has the world's z along the accelerometer's specific force (a body
    at rest, tilted), through the camera mount; without an IMU it is the camera's frame."""
    from types import SimpleNamespace

    from perception.slam.system import DynamicSLAM, SlamConfig

    R_wb = so3_exp([0.2, -0.3, 1.1])  # the body's true attitude (yaw is unobservable, any is fine)
    f_b = R_wb.T @ np.array([0.0, 0.0, 9.81])
    t = np.arange(0, 0.2, 0.005)
    imu = {"t_ns": np.rint(t * 1e9).astype(np.int64)}
    imu.update({f"w{c}": 0 * t for c in "xyz"})
    imu.update({f"a{c}": f_b[j] + 0 * t for j, c in enumerate("xyz")})
    T_body_cam = make_T(so3_exp([-np.pi / 2 + 0.2, 0.1, -np.pi / 2]), [0.3, 0.0, -0.2])
    meta = SimpleNamespace(K=K, baseline_m=0.4, T_body_cam0=T_body_cam, raw={})
    X0 = DynamicSLAM(meta, SlamConfig(class_offsets="", body_templates=""), imu=imu)._first_pose(0)
    np.testing.assert_allclose(X0[:3, 3], 0.0)
    R_wb_est = X0[:3, :3] @ T_body_cam[:3, :3].T
    np.testing.assert_allclose(R_wb_est @ f_b, [0, 0, 9.81], atol=1e-9)
    np.testing.assert_allclose(R_wb_est.T @ [0, 0, 1], R_wb.T @ [0, 0, 1], atol=1e-9)
    assert np.allclose(
        DynamicSLAM(meta, SlamConfig(imu="off", class_offsets="", body_templates=""))._first_pose(0), np.eye(4)
    )


def _imu_columns(sc, seconds: float) -> dict:
    """imu.csv-like columns (t_ns, wx.., ax..) of a GTSAM scenario's noise-free samples."""
    import gtsam

    runner = gtsam.ScenarioRunner(sc, preint_params({}), 0.005, gtsam.imuBias.ConstantBias())
    stream = _scenario_imu(sc, runner, seconds)
    imu = {"t_ns": stream.t, **{f"w{c}": stream.w[:, j] for j, c in enumerate("xyz")}}
    imu.update({f"a{c}": stream.a[:, j] for j, c in enumerate("xyz")})
    return imu


def test_imu_initialisation_waits_for_tracked_frames():
    """The visual-inertial initialisation takes ``init_frames`` consecutive tracked frames: a lost
    frame's pose (a guess) restarts it, so gravity and velocity never come from guesses."""
    from types import SimpleNamespace

    import gtsam

    from perception.slam.system import DynamicSLAM, SlamConfig

    sc = gtsam.ConstantTwistScenario(np.array([0.0, 0.05, 0.2]), np.array([4.0, 0.0, 0.3]))
    imu = _imu_columns(sc, 3.0)
    meta = SimpleNamespace(K=K, baseline_m=0.4, T_body_cam0=np.eye(4), raw={})
    slam = DynamicSLAM(meta, SlamConfig(class_offsets="", body_templates=""), imu=imu)
    ready_at = None
    for k in range(25):
        slam.t_ns.append(int(round(k * 0.1 * 1e9)))
        slam.X.append(sc.pose(k * 0.1).matrix())
        if k == 6:
            slam.lost.append(k)
        if k > 0:
            slam._imu_update(k)
        if slam.imu_ready and ready_at is None:
            ready_at = k
    assert ready_at == 6 + SlamConfig().init_frames


def test_keypoints_next_to_a_mask_are_neither_background_nor_target():
    """extract(margin_px): a background keypoint within the margin of a mask (a corner of the
    target's silhouette, which moves with it) gets the BORDER tag; the rest keep theirs."""
    rng = np.random.default_rng(3)
    img = cv2.GaussianBlur(rng.uniform(0, 255, (240, 320)).astype(np.float32), (0, 0), 1.0)
    rgb = np.repeat(img.astype(np.uint8)[..., None], 3, 2)
    labels = np.zeros((240, 320), np.uint16)
    labels[80:160, 100:220] = 7
    depth = np.full((240, 320), 10.0, np.float32)
    orb = cv2.ORB_create(1500)
    plain = fe.extract(rgb, depth, labels, orb)
    kept = fe.extract(rgb, depth, labels, orb, margin_px=4)
    np.testing.assert_array_equal(plain.uv, kept.uv)
    u, v = plain.uv[:, 0].round(), plain.uv[:, 1].round()
    dist = np.maximum(np.maximum(100 - u, u - 219), np.maximum(80 - v, v - 159))  # Chebyshev, outside > 0
    near = (dist > 0) & (dist <= 4)
    assert near.sum() > 10 and (dist > 4).sum() > 100
    assert np.all(kept.tag[near] == fe.BORDER)
    np.testing.assert_array_equal(kept.tag[~near], plain.tag[~near])
    assert np.all(plain.tag[dist <= 0] == 7)


@pytest.mark.parametrize("gain", [1.0, 0.2])
def test_the_velocity_filters_the_visual_position_noise(gain):
    """After the initialisation each frame's miss of the IMU's predicted position corrects the
    velocity by ``imu_velocity_gain`` of it; with a gain of 1 the velocity takes in every visual
    error (0.03 m at 10 Hz is 0.3 m/s), with 0.2 it stays within a fraction of that."""
    from types import SimpleNamespace

    import gtsam

    from perception.slam.system import DynamicSLAM, SlamConfig

    sc = gtsam.ConstantTwistScenario(np.array([0.0, 0.0, 0.1]), np.array([8.0, 0.0, 0.0]))
    imu = _imu_columns(sc, 4.2)
    meta = SimpleNamespace(K=K, baseline_m=0.4, T_body_cam0=np.eye(4), raw={})
    cfg = SlamConfig(class_offsets="", body_templates="", imu_velocity_gain=gain)
    slam = DynamicSLAM(meta, cfg, imu=imu)
    rng = np.random.default_rng(5)
    slam.imu_ready, slam.v = True, sc.velocity_n(0.0)
    errs = []
    for k in range(40):
        t = k * 0.1
        slam.t_ns.append(int(round(t * 1e9)))
        X = sc.pose(t).matrix()
        X[:3, 3] += rng.normal(0, 0.03, 3) if k > 0 else 0.0
        slam.X.append(X)
        if k > 0:
            slam._imu_update(k)
            errs.append(np.linalg.norm(slam.v - sc.velocity_n(t)))
    rms = float(np.sqrt(np.mean(np.square(errs[10:]))))
    assert rms > 0.4 if gain == 1.0 else rms < 0.2, rms


def test_klt_refine_takes_a_shrunk_flow_to_the_true_motion():
    """A smooth dense flow shrinks the motion of textured points; Lucas-Kanade started at the
    flow's guess finds the true sub-pixel position, and a point it cannot follow keeps the guess."""
    rng = np.random.default_rng(8)
    tex = cv2.GaussianBlur(rng.uniform(0, 255, (260, 340)).astype(np.float32), (0, 0), 1.5)
    shift = np.array([1.3, -0.7])
    M = np.float32([[1, 0, shift[0]], [0, 1, shift[1]]])
    prev = tex[10:250, 10:330].astype(np.uint8)
    cur = cv2.warpAffine(tex, M, (340, 260), flags=cv2.INTER_CUBIC)[10:250, 10:330].astype(np.uint8)
    uv0 = rng.uniform(30, [290, 210], (200, 2))
    guess = uv0 + 0.7 * shift  # the flow's guess, 30 % short
    out, ok = fe.klt_refine(prev, cur, uv0, guess)
    err = np.linalg.norm(out - (uv0 + shift), axis=1)
    assert np.median(err) < 0.05 and np.median(np.linalg.norm(guess - (uv0 + shift), axis=1)) > 0.4
    flat = np.full_like(prev, 90)
    kept, ok_flat = fe.klt_refine(flat, flat, uv0, guess)
    np.testing.assert_array_equal(kept, guess)  # nothing to follow
    assert ok.mean() > 0.9 and not ok_flat.any()


def _warped_lk_reference(I0, I1, uv0, uv1, warp, radius, iters=10):
    """_warped_lk's numpy form (session 35)."""
    from perception.stereo.refine import sample_at

    I0, I1 = I0.astype(np.float32), I1.astype(np.float32)
    a = np.arange(-radius - 1, radius + 2, dtype=np.float64)
    ox, oy = (g.ravel() for g in np.meshgrid(a, a))
    big = sample_at(I0, uv0[:, :1] + ox[None], uv0[:, 1:] + oy[None]).reshape(-1, len(a), len(a))
    ref = big[:, 1:-1, 1:-1].reshape(len(uv0), -1)
    g0x = (0.5 * (big[:, 1:-1, 2:] - big[:, 1:-1, :-2])).reshape(len(uv0), -1)
    g0y = (0.5 * (big[:, 2:, 1:-1] - big[:, :-2, 1:-1])).reshape(len(uv0), -1)
    inner = (np.abs(ox) <= radius) & (np.abs(oy) <= radius)
    ox, oy = ox[inner], oy[inner]
    det_a = warp[:, 0, 0] * warp[:, 1, 1] - warp[:, 0, 1] * warp[:, 1, 0]
    inv = np.stack([warp[:, 1, 1], -warp[:, 0, 1], -warp[:, 1, 0], warp[:, 0, 0]], 1) / det_a[:, None]
    jx = inv[:, :1] * g0x + inv[:, 2:3] * g0y
    jy = inv[:, 1:2] * g0x + inv[:, 3:4] * g0y
    hxx, hxy, hyy = (jx * jx).sum(1), (jx * jy).sum(1), (jy * jy).sum(1)
    det = hxx * hyy - hxy**2
    ok = det > 1e-6
    safe = np.where(ok, det, 1.0)
    wx = warp[:, 0, :1] * ox[None] + warp[:, 0, 1:] * oy[None]
    wy = warp[:, 1, :1] * ox[None] + warp[:, 1, 1:] * oy[None]
    p = uv1.astype(np.float64).copy()
    act = np.flatnonzero(ok)
    for _ in range(iters):
        e = sample_at(I1, p[act, :1] + wx[act], p[act, 1:] + wy[act]) - ref[act]
        bx, by = -(jx[act] * e).sum(1), -(jy[act] * e).sum(1)
        step = np.column_stack([hyy[act] * bx - hxy[act] * by, hxx[act] * by - hxy[act] * bx]) / safe[act, None]
        p[act] += step
        act = act[np.abs(step).max(1) >= 0.01]
        if not len(act):
            break
    return p, ok


def test_the_compiled_warped_lk_gives_its_numpy_forms_numbers():
    """_warped_lk (its arithmetic compiled) against its numpy form: the same positions to the bit,
    on a texture that moves and grows, with flat patches and points at the border."""
    rng = np.random.default_rng(13)
    tex = cv2.GaussianBlur(rng.uniform(0, 255, (240, 320)).astype(np.float32), (0, 0), 1.2)
    tex[:, 250:] = 90.0  # flat: no gradient there
    M = np.float32([[1.05, 0.01, -6.0], [-0.02, 1.04, -3.0]])
    prev, cur = tex.astype(np.uint8), cv2.warpAffine(tex, M, (320, 240), flags=cv2.INTER_CUBIC).astype(np.uint8)
    uv0 = rng.uniform([0, 0], [320, 240], (300, 2))
    uv1 = uv0 @ M[:, :2].T.astype(float) + M[:, 2] + rng.normal(0, 0.4, (300, 2))
    warp = np.broadcast_to(M[:, :2].astype(float), (300, 2, 2)) + rng.normal(0, 0.01, (300, 2, 2))
    for radius in (2, 4):
        p, ok = fe._warped_lk(prev, cur, uv0, uv1, warp, radius)
        p_ref, ok_ref = _warped_lk_reference(prev, cur, uv0, uv1, warp, radius)
        np.testing.assert_array_equal(ok, ok_ref)
        np.testing.assert_array_equal(p, p_ref)
        assert 50 < ok.sum() < 300  # some flat windows left out
    # a degenerate warp (no inverse) divides by zero as numpy does, without raising: that point
    # is not followed, the others are as before
    bad = warp.copy()
    bad[0] = 0.0
    with np.errstate(divide="ignore", invalid="ignore"):
        p, ok = fe._warped_lk(prev, cur, uv0, uv1, bad, 4)
        p_ref, ok_ref = _warped_lk_reference(prev, cur, uv0, uv1, bad, 4)
    assert not ok[0] and not ok_ref[0]
    np.testing.assert_array_equal(p, p_ref)


def test_warped_klt_follows_a_growing_patch_without_overshoot():
    """The camera nears a textured wall: the image grows by 8 % about a point off the window.
    Translation-only LK on keypoints (corners, texture on one side) follows the texture outwards;
    compared through the flow's local affine map it finds the true motion."""
    rng = np.random.default_rng(9)
    tex = cv2.GaussianBlur(rng.uniform(0, 255, (240, 320)).astype(np.float32), (0, 0), 1.2)
    c, s = np.array([160.0, 120.0]), 1.08
    M = np.float32([[s, 0, (1 - s) * c[0]], [0, s, (1 - s) * c[1]]])
    prev = tex.astype(np.uint8)
    cur = cv2.warpAffine(tex, M, (320, 240), flags=cv2.INTER_CUBIC).astype(np.uint8)
    orb = cv2.ORB_create(400)
    uv0 = np.array([k.pt for k in orb.detect(prev, None)])
    uv0 = uv0[np.all((uv0 > 40) & (uv0 < [280, 200]), 1)]
    truth = c + s * (uv0 - c)
    flow = np.zeros((240, 320, 2), np.float32)
    yy, xx = np.mgrid[0:240, 0:320].astype(np.float32)
    flow[..., 0], flow[..., 1] = (s - 1) * (xx - c[0]), (s - 1) * (yy - c[1])
    guess = truth + rng.normal(0, 0.3, truth.shape)
    J = fe.flow_jacobian(flow, uv0)
    np.testing.assert_allclose(J, np.broadcast_to((s - 1) * np.eye(2), J.shape), atol=1e-5)
    warped, _ = fe.klt_refine(prev, cur, uv0, guess, warp=np.eye(2) + J)
    plain, _ = fe.klt_refine(prev, cur, uv0, guess)
    e_w, e_p = (np.linalg.norm(x - truth, axis=1) for x in (warped, plain))
    assert len(uv0) > 50
    assert np.median(e_w) < 0.05 and np.median(e_w) < 0.5 * np.median(e_p)


def test_flow_jacobian_at_a_silhouette_is_the_slope_of_the_surface_under_the_point():
    """A near surface (x < 160: the image grows by 8 % about (100, 120)) in front of a far one
    that slides 10 px. Within step_px of the edge a central difference spans the jump between
    them; the limited one is the near surface's own slope, and zero where the sides disagree."""
    s = 1.08
    yy, xx = np.mgrid[0:240, 0:320].astype(np.float32)
    flow = np.zeros((240, 320, 2), np.float32)
    near = xx < 160
    flow[..., 0] = np.where(near, (s - 1) * (xx - 100), 10.0)
    flow[..., 1] = np.where(near, (s - 1) * (yy - 120), 0.0)
    uv = np.column_stack([np.full(9, 158.3), np.linspace(40, 200, 9)])
    J = fe.flow_jacobian(flow, uv)
    np.testing.assert_allclose(J, np.broadcast_to((s - 1) * np.eye(2), J.shape), atol=1e-6)
    central = (fe.sample_flow(flow, uv + [2, 0]) - fe.sample_flow(flow, uv - [2, 0]))[:, 0] / 4
    assert np.all(central > 0.5)  # what the jump would have made of the warp
    far = fe.flow_jacobian(flow, np.column_stack([np.full(9, 161.7), np.linspace(40, 200, 9)]))
    np.testing.assert_allclose(far, 0.0, atol=1e-6)  # the far surface slides without stretching


def test_flow_jacobian_of_a_smooth_curved_flow_is_its_derivative():
    """The ground nearing the camera: the flow grows with the square of the distance from the
    horizon. No jump, so central differences (exact on a quadratic), not the flatter side."""
    yy, xx = np.mgrid[0:240, 0:320].astype(np.float64)
    k = 4e-4
    flow = np.stack([k * (xx - 160) * (yy - 60), k * (yy - 60) ** 2], axis=-1).astype(np.float32)
    uv = np.column_stack([np.arange(60, 260, 20), np.arange(100, 200, 10)]).astype(np.float64)
    J = fe.flow_jacobian(flow, uv)
    u, v = uv[:, 0], uv[:, 1]
    truth = np.stack([np.stack([k * (v - 60), k * (u - 160)], 1), np.stack([0 * u, 2 * k * (v - 60)], 1)], 1)
    np.testing.assert_allclose(J, truth, atol=1e-5)


def test_pnp_inlier_sigmas_drop_the_small_biased_errors():
    """5 % of the points err by 0.2-0.4 px all the same way (silhouette keypoints): inside the
    RANSAC threshold they bias the pose; the robust-sigma inliers leave them out."""
    rng = np.random.default_rng(10)
    P, T, uv = _scene(rng, 400)
    uv_n = uv + rng.normal(0, 0.03, uv.shape)
    bad = rng.choice(len(uv), 20, replace=False)
    uv_n[bad, 0] += rng.uniform(0.2, 0.4, 20)
    T_plain, _ = fe.pnp(K, P, uv_n)
    T_tight, inl = fe.pnp(K, P, uv_n, inlier_sigmas=3.0)
    err = [np.linalg.norm(T_[:3, 3] - T[:3, 3]) for T_ in (T_plain, T_tight)]
    assert not inl[bad].any() and inl.sum() > 0.95 * (len(P) - 20)
    assert err[1] < 0.5 * err[0]


def _majority_mover_frame(rng, T_true):
    """Frame k-1's keypoints (static ones, and more of an unmasked target moving 0.8 m sideways)
    and the dense flow that carries each to frame k."""
    H, W = 480, 640
    n_static, n_moving = 120, 200
    px = rng.choice(H * W, n_static + n_moving, replace=False)
    uv = np.column_stack([px % W, px // W]).astype(float)
    uv = np.clip(uv, 40, [W - 41, H - 41])
    z = np.concatenate([rng.uniform(8, 40, n_static), rng.uniform(10, 15, n_moving)])
    P = fe.backproject(K, uv, z)
    P_moved = P.copy()
    P_moved[n_static:, 0] += 0.8
    X = P_moved @ T_true[:3, :3].T + T_true[:3, 3]
    uv1 = np.column_stack([K[0, 0] * X[:, 0] / X[:, 2] + K[0, 2], K[1, 1] * X[:, 1] / X[:, 2] + K[1, 2]])
    flow = np.zeros((H, W, 2), np.float32)
    ij = uv.astype(int)
    flow[ij[:, 1], ij[:, 0]] = uv1 - uv
    n = len(uv)
    feats = fe.Features(uv, np.zeros((n, 32), np.uint8), z, np.zeros(n, np.int64), np.arange(n))
    return feats, flow


def _bare_slam(**cfg):
    """A DynamicSLAM with no IMU, offsets or templates, its first pose the identity: for calling
    ``_track`` on hand-made features."""
    from types import SimpleNamespace

    from perception.slam.system import DynamicSLAM, SlamConfig

    meta = SimpleNamespace(K=K, baseline_m=0.4, T_body_cam0=np.eye(4), raw={})
    slam = DynamicSLAM(meta, SlamConfig(imu="off", class_offsets="", body_templates="", **cfg))
    slam.X = [np.eye(4)]
    return slam


def _no_features() -> fe.Features:
    return fe.Features(
        np.zeros((0, 2)), np.zeros((0, 32), np.uint8), np.zeros(0), np.zeros(0, np.int64), np.zeros(0, int)
    )


@pytest.mark.parametrize("gate_px, jump_m", [(5.0, 0.25), (0.0, 0.25), (0.0, 0.0)])
def test_the_imu_prediction_keeps_an_unmasked_moving_majority_out_of_the_pose(gate_px, jump_m):
    """Most matched points belong to a target the masks missed. The IMU's prediction (here the
    true motion) gates them out of PnP; without the gate the jump test refuses the wrong motion
    (the frame counts as lost, the IMU carries it); with neither, the target's motion wins."""
    rng = np.random.default_rng(4)
    T_true = make_T(so3_exp([0.002, -0.01, 0.001]), [0.05, 0.0, 0.7])  # camera k-1 -> k
    feats, flow = _majority_mover_frame(rng, T_true)
    slam = _bare_slam(imu_gate_px=gate_px, imu_max_jump_m=jump_m)
    slam.imu_ready = True
    info = np.diag([1 / 0.05**2] * 3 + [1 / np.radians(0.02) ** 2] * 3)
    slam._predict = lambda k: (T_true, (T_true, info))
    X = slam._track(1, {"feats": feats, "flow": flow}, _no_features())
    err = np.linalg.norm((X @ T_true)[:3, 3])  # X = T_true^-1 when right
    if gate_px > 0 or jump_m > 0:
        assert err < 0.01
        assert slam.lost == ([] if gate_px > 0 else [1])
    else:
        assert err > 0.3 and slam.lost == []


@pytest.mark.parametrize("far_depth_m", [200.0, 60.0])
def test_far_points_carry_the_pose_when_no_near_ones_are_left(far_depth_m):
    """A view from high up: every static point is 70-150 m away, beyond max_depth_m. They join
    the pose estimate (the frame is tracked); without them (far_depth_m = max_depth_m) it is lost."""
    rng = np.random.default_rng(7)
    T_true = make_T(so3_exp([0.01, -0.03, 0.004]), [0.3, 0.0, 0.8])  # camera k-1 -> k
    n = 40
    ij = np.column_stack([rng.integers(40, 600, n), rng.integers(200, 440, n)])
    uv = ij.astype(float)  # keypoints on whole pixels, where the flow field holds their motion
    z = rng.uniform(70, 150, n)
    X = fe.backproject(K, uv, z) @ T_true[:3, :3].T + T_true[:3, 3]
    uv1 = np.column_stack([K[0, 0] * X[:, 0] / X[:, 2] + K[0, 2], K[1, 1] * X[:, 1] / X[:, 2] + K[1, 2]])
    flow = np.zeros((480, 640, 2), np.float32)
    flow[ij[:, 1], ij[:, 0]] = uv1 - uv
    feats = fe.Features(uv, np.zeros((n, 32), np.uint8), z, np.zeros(n, np.int64), np.arange(n))
    slam = _bare_slam(far_depth_m=far_depth_m)
    slam._predict = lambda k: (np.eye(4), None)
    X_k = slam._track(1, {"feats": feats, "flow": flow}, _no_features())
    if far_depth_m > slam.cfg.max_depth_m:
        assert slam.lost == []
        assert np.linalg.norm((X_k @ T_true)[:3, 3]) < 0.05  # X_k = T_true^-1 when right
        assert rot_angle_deg((X_k @ T_true)[:3, :3]) < 0.01
    else:
        assert slam.lost == [1]


def _near_and_far_view(seed: int):
    """Camera k-1 -> k, its features and flow: 60 static points 8-50 m away with 0.3 px match
    noise, 200 at 70-150 m with 0.02 px, and 20 far ones 3 px off (a target the masks missed)."""
    rng = np.random.default_rng(seed)
    T_true = make_T(so3_exp([0.01, -0.03, 0.004]), [0.05, 0.0, 0.8])
    cells = rng.choice(560 * 240, 280, replace=False)  # distinct whole pixels, where the flow holds
    ij = np.column_stack([40 + cells % 560, 200 + cells // 560])
    z = np.r_[rng.uniform(8, 50, 60), rng.uniform(70, 150, 220)]
    uv = ij.astype(float)
    X = fe.backproject(K, uv, z) @ T_true[:3, :3].T + T_true[:3, 3]
    uv1 = np.column_stack([K[0, 0] * X[:, 0] / X[:, 2] + K[0, 2], K[1, 1] * X[:, 1] / X[:, 2] + K[1, 2]])
    uv1[:60] += rng.normal(0, 0.3, (60, 2))
    uv1[60:260] += rng.normal(0, 0.02, (200, 2))
    uv1[260:, 0] += 3.0
    flow = np.zeros((480, 640, 2), np.float32)
    flow[ij[:, 1], ij[:, 0]] = uv1 - uv
    n = len(uv)
    return T_true, fe.Features(uv, np.zeros((n, 32), np.uint8), z, np.zeros(n, np.int64), np.arange(n)), flow


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_far_points_that_agree_with_the_near_fit_sharpen_the_rotation(seed):
    """Points beyond max_depth_m (up to rotation_depth_m) join the pose's last refinement where
    they agree with the near points' fit: the rotation comes out several times sharper, the
    translation no worse, and the far cluster that moves stays out (within 3 px it would have
    turned the pose by ~0.04 deg)."""
    errs = []
    for rotation_depth_m in (150.0, 0.0):
        T_true, feats, flow = _near_and_far_view(seed)
        slam = _bare_slam(rotation_depth_m=rotation_depth_m)
        slam._predict = lambda k: (np.eye(4), None)
        E = slam._track(1, {"feats": feats, "flow": flow}, _no_features()) @ T_true
        errs.append((rot_angle_deg(E[:3, :3]), float(np.linalg.norm(E[:3, 3]))))
    (rot_on, t_on), (rot_off, t_off) = errs
    assert rot_on < 0.006 and rot_on < 0.4 * rot_off
    assert t_on < 0.015 and t_on < t_off + 0.003


def test_a_landmark_track_goes_on_only_where_the_keypoint_is_the_point_lucas_kanade_followed():
    """The camera turns (a homography between two textured images): 40 keypoints of frame k sit
    where the points of k-1 went, 40 others 1.2 px off (another corner, within flow_matches' snap
    radius). Lucas-Kanade follows each point to its true place; only the first 40 continue their
    landmark's track (the back end's), the others start new ones."""
    import cv2

    rng = np.random.default_rng(3)
    prev = cv2.GaussianBlur(rng.uniform(0, 255, (480, 640)).astype(np.float32), (0, 0), 2.0)
    prev = cv2.normalize(prev, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    H = K @ so3_exp([0.0, 0.01, 0.0]) @ np.linalg.inv(K)
    cur = cv2.warpPerspective(prev, H, (640, 480), flags=cv2.INTER_LINEAR)
    ys, xs = np.mgrid[0:480, 0:640].astype(np.float64)
    to = np.stack([xs, ys, np.ones_like(xs)], -1) @ H.T
    flow = (to[..., :2] / to[..., 2:] - np.stack([xs, ys], -1)).astype(np.float32)
    uv = np.stack(np.meshgrid(np.arange(100, 560, 50), np.arange(100, 400, 40)), -1).reshape(-1, 2).astype(float)
    n, half = len(uv), len(uv) // 2
    moved = np.c_[uv, np.ones(n)] @ H.T
    cur_uv = moved[:, :2] / moved[:, 2:]
    cur_uv[half:, 0] += 1.2
    desc = np.zeros((n, 32), np.uint8)  # every descriptor agrees: the snap takes the nearest keypoint
    p = fe.Features(uv, desc, np.full(n, 30.0), np.zeros(n, np.int64), np.arange(n), gray=prev)
    c = fe.Features(cur_uv, desc, np.full(n, 30.0), np.zeros(n, np.int64), 1000 + np.arange(n), gray=cur)
    slam = _bare_slam()
    slam._predict = lambda k: (np.eye(4), None)
    X_k = slam._track(1, {"feats": p, "flow": flow}, c)
    assert slam.lost == [] and rot_angle_deg(X_k[:3, :3] @ so3_exp([0.0, 0.01, 0.0])) < 0.01
    assert (c.track[:half] == np.arange(half)).all()
    assert (c.track[half:] == 1000 + np.arange(half, n)).all()


def test_far_depth_below_max_depth_is_refused():
    from perception.slam.system import SlamConfig

    with pytest.raises(ValueError, match="far_depth_m"):
        SlamConfig(far_depth_m=30.0).resolved()


def test_detections_below_the_minimum_score_make_no_target():
    """The priors' low-score detections leave the tracker's input; their pixels stay tagged in the
    instance image (so their keypoints are neither background nor a target)."""
    from types import SimpleNamespace

    from perception.priors import FramePriors
    from perception.slam.system import DynamicSLAM, SlamConfig

    inst = np.zeros((4, 6), np.uint16)
    inst[1, 1], inst[2, 4] = 1, 2
    dets = [{"id": 1, "class_id": 2, "score": 0.9, "box_xyxy": [1, 1, 2, 2]}, {"id": 2, "class_id": 3, "score": 0.35}]
    pri = FramePriors(3, 300, inst, dets)

    def confident(t):
        return DynamicSLAM._confident(SimpleNamespace(cfg=SlamConfig(min_detection_score=t)), pri)

    assert confident(0.0) is pri and confident(0.3) is pri  # nothing to drop: the same object
    kept = confident(0.4)
    assert [d["id"] for d in kept.detections] == [1] and kept.instance is inst
    assert (kept.frame, kept.t_ns) == (3, 300) and pri.detections == dets  # the caller's priors untouched
    assert confident(0.95).detections == []
    with pytest.raises(ValueError, match="min_detection_score"):
        SlamConfig(min_detection_score=1.5).resolved()


def test_gyro_predicts_the_rotation_before_the_imu_is_initialised():
    """Before gravity and velocity are known, the prior on the frame-to-frame motion is the gyro's
    rotation (through the camera mount), with no say on the translation."""
    from types import SimpleNamespace

    import gtsam

    from perception.slam.system import DynamicSLAM, SlamConfig

    sc = gtsam.ConstantTwistScenario(np.array([0.3, -0.5, 1.2]), np.array([3.0, 0.2, 0.1]))
    imu = _imu_columns(sc, 1.0)
    T_body_cam = make_T(so3_exp([-np.pi / 2 + 0.2, 0.1, -np.pi / 2]), [0.3, 0.0, -0.2])
    meta = SimpleNamespace(K=K, baseline_m=0.4, T_body_cam0=T_body_cam, raw={})
    slam = DynamicSLAM(meta, SlamConfig(class_offsets="", body_templates=""), imu=imu)
    t0, t1 = 0.4, 0.5
    slam.t_ns = [int(t0 * 1e9), int(t1 * 1e9)]
    # the frame before moved otherwise: a constant-velocity guess would be off by degrees
    X0 = sc.pose(t0).matrix() @ T_body_cam
    slam.X = [X0 @ make_T(so3_exp([0.0, 0.05, 0.0]), [0.1, 0, 0]), X0]
    guess, (T_prior, info) = slam._predict(1)
    assert not slam.imu_ready
    X1 = sc.pose(t1).matrix() @ T_body_cam
    T_true = inv_T(X1) @ slam.X[1]  # camera k-1 -> k
    assert rot_angle_deg(guess[:3, :3].T @ T_true[:3, :3]) < 1e-3
    np.testing.assert_allclose(T_prior, guess)
    assert np.all(info[:3, :3] == 0) and np.all(np.diag(info)[3:] > 0)


def test_visual_inertial_init_recovers_gravity_and_velocity():
    import gtsam

    sc = gtsam.ConstantTwistScenario(np.array([0.0, 0.05, 0.4]), np.array([4.0, 0.0, 0.3]))
    params = preint_params({})
    runner = gtsam.ScenarioRunner(sc, params, 0.005, gtsam.imuBias.ConstantBias())
    imu = _scenario_imu(sc, runner, 2.0)
    # "visual" poses in an unknown tilted frame (what the first camera sees)
    A = make_T(so3_exp([0.3, -0.2, 1.0]), [1.0, 2.0, 3.0])
    ts = np.arange(11) * 0.1
    T_vis = [A @ sc.pose(t).matrix() for t in ts]
    pims = [imu.preintegrate(params, int(t0 * 1e9), int(t1 * 1e9)) for t0, t1 in zip(ts[:-1], ts[1:], strict=True)]
    g, vel = init_gravity_velocity(T_vis, pims)
    np.testing.assert_allclose(g, A[:3, :3] @ [0, 0, -9.81], atol=0.02)
    np.testing.assert_allclose(vel[3], A[:3, :3] @ sc.velocity_n(ts[3]), atol=0.02)
    G = gravity_alignment(g)
    np.testing.assert_allclose(G[:3, :3] @ g, [0, 0, -np.linalg.norm(g)], atol=1e-9)
    assert inv_T(G).shape == (4, 4)


def test_tight_window_recovers_known_motion_from_stereo_and_imu():
    """Body on a GTSAM ConstantTwistScenario; the camera looks along body x; stereo observations
    of known landmarks with pixel noise; front-end poses perturbed; the window with the IMU
    factors (combined, biased IMU) brings poses and velocities back to the truth."""
    import gtsam

    from perception.slam.backend import WindowFrame, WindowSmoother
    from perception.slam.imu import combined_params

    rng = np.random.default_rng(4)
    sc = gtsam.ConstantTwistScenario(np.array([0.0, 0.0, 0.3]), np.array([6.0, 0.0, 0.0]))
    noise = {"accel_bias_random_walk_m_s3_sqrt_hz": 1e-3, "gyro_bias_random_walk_rad_s2_sqrt_hz": 1e-5}
    cp = combined_params(noise)
    bias_true = gtsam.imuBias.ConstantBias(np.array([0.04, -0.03, 0.02]), np.array([1e-3, -5e-4, 2e-4]))
    runner = gtsam.ScenarioRunner(sc, cp, 0.005, bias_true)
    t = np.arange(0, 2.0 + 1e-9, 0.005)
    w = np.array([runner.actualAngularVelocity(x) for x in t]) + bias_true.gyroscope()
    a = np.array([runner.actualSpecificForce(x) for x in t]) + bias_true.accelerometer()
    imu = ImuStream({"t_ns": np.rint(t * 1e9).astype(np.int64), **{f"w{c}": w[:, j] for j, c in enumerate("xyz")},
                     **{f"a{c}": a[:, j] for j, c in enumerate("xyz")}})  # fmt: skip
    T_body_cam = make_T(np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]), [0.5, 0.2, 1.0])
    L = np.column_stack([rng.uniform(5, 40, 400), rng.uniform(-25, 25, 400), rng.uniform(-3, 6, 400)])
    win = WindowSmoother(K, 0.4, 10, T_body_cam=T_body_cam, imu=True, bias_sigma=(2e-3, 0.05))
    ts = np.arange(10) * 0.1
    truth = []
    for k, tk in enumerate(ts):
        X_true = sc.pose(tk).matrix() @ T_body_cam
        truth.append(X_true)
        Pc = (L - X_true[:3, 3]) @ X_true[:3, :3]
        ok = (Pc[:, 2] > 2) & (Pc[:, 2] < 60)
        u = K[0, 0] * Pc[ok, 0] / Pc[ok, 2] + K[0, 2] + rng.normal(0, 0.5, ok.sum())
        v = K[1, 1] * Pc[ok, 1] / Pc[ok, 2] + K[1, 2] + rng.normal(0, 0.5, ok.sum())
        inside = (u > 0) & (u < 640) & (v > 0) & (v < 480)
        obs = [(int(i), float(a_), float(b_), float(z)) for i, a_, b_, z in
               zip(np.flatnonzero(ok)[inside], u[inside], v[inside], Pc[ok, 2][inside], strict=True)]  # fmt: skip
        X0 = X_true if k == 0 else X_true @ make_T(so3_exp(rng.normal(0, 0.008, 3)), rng.normal(0, 0.08, 3))
        f = WindowFrame(k, X0, obs, (0.5, 0.05))
        f.v = sc.velocity_n(0.0) if k == 0 else sc.velocity_n(tk) + rng.normal(0, 0.3, 3)
        f.bias = gtsam.imuBias.ConstantBias()
        f.fresh = k == 0
        if k > 0:
            f.pim = imu.preintegrate(cp, int(ts[k - 1] * 1e9), int(tk * 1e9))
        win.add(f)
    before = max(np.linalg.norm(f.X[:3, 3] - T[:3, 3]) for f, T in zip(win.frames, truth, strict=True))
    out = win.optimize()
    after = max(np.linalg.norm(out[k][:3, 3] - truth[k][:3, 3]) for k in range(10))
    rot = max(rot_angle_deg(out[k][:3, :3].T @ truth[k][:3, :3]) for k in range(10))
    assert before > 0.1 and after < 0.02 and rot < 0.1
    v_err = max(np.linalg.norm(f.v - sc.velocity_n(tk)) for f, tk in zip(win.frames, ts, strict=True))
    assert v_err < 0.05


def test_object_motion_recovers_a_known_rigid_motion_under_noise_and_outliers():
    from perception.slam.objects import object_motion

    rng = np.random.default_rng(5)
    P0 = np.column_stack([rng.uniform(-3, 3, 300), rng.uniform(-1.5, 1.5, 300), rng.uniform(0, 2.5, 300)]) + [40, 5, 0]
    H = make_T(so3_exp([0.0, 0.0, 0.12]), [0.9, -0.3, 0.02])  # a turning vehicle, one frame interval
    P1 = P0 @ H[:3, :3].T + H[:3, 3] + rng.normal(0, 0.03, P0.shape)
    bad = rng.choice(300, 60, replace=False)
    P1[bad] += rng.uniform(-5, 5, (60, 3))  # flow into the background
    Hm, inl = object_motion(P0, P1, threshold_m=0.2, rng=np.random.default_rng(0))
    assert rot_angle_deg(Hm[:3, :3].T @ H[:3, :3]) < 0.5 and np.linalg.norm(Hm[:3, 3] - H[:3, 3]) < 0.1
    assert inl[bad].mean() < 0.1 and np.delete(inl, bad).mean() > 0.95
    assert object_motion(P0[:4], P1[:4]) is None


def test_velocity_measurement_pulls_the_target_filter():
    from perception.slam.objects import CVFilter

    f = CVFilter(np.zeros(3), 1.0)
    f.update(0.0, np.zeros(3), 1.0, True)
    f.update_velocity(np.array([5.0, 0.0, 0.0]), 0.1)
    assert f.velocity[0] > 4.9 and abs(f.velocity[1]) < 1e-9


def test_point_motion_factor_jacobians_match_numerical_derivatives():
    import gtsam

    from perception.slam.backend import point_motion_factor

    H, M = gtsam.symbol_shorthand.H, gtsam.symbol_shorthand.M
    f = point_motion_factor(gtsam.noiseModel.Unit.Create(3), H(0), M(0), M(1))
    v = gtsam.Values()
    v.insert(H(0), gtsam.Pose3(make_T(so3_exp([0.1, -0.2, 0.3]), [1.0, 2.0, -0.5])))
    v.insert(M(0), np.array([3.0, -1.0, 2.0]))
    v.insert(M(1), np.array([4.0, 1.0, 1.0]))
    J = f.linearize(v).jacobian()[0]  # whitened with a unit model: the raw Jacobian [dH dm0 dm1]
    e0 = f.unwhitenedError(v)
    eps = 1e-6
    num = np.zeros((3, 12))
    for j in range(12):
        d = np.zeros(12)
        d[j] = eps
        w = gtsam.Values()
        w.insert(H(0), v.atPose3(H(0)).retract(d[:6]))
        w.insert(M(0), v.atPoint3(M(0)) + d[6:9])
        w.insert(M(1), v.atPoint3(M(1)) + d[9:12])
        num[:, j] = (f.unwhitenedError(w) - e0) / eps
    np.testing.assert_allclose(J, num, atol=1e-4)


def test_window_recovers_known_camera_and_object_motion():
    """Static landmarks and a moving object's points seen in stereo with pixel noise; the camera
    poses start perturbed and the object motions at the identity; the window with e_m, e_x, e_mo
    and e_o returns the true camera poses and the object's SE(3) motion per frame."""
    from perception.slam.backend import WindowFrame, WindowSmoother

    rng = np.random.default_rng(6)
    Hm = make_T(so3_exp([0.0, 0.04, 0.0]), [0.7, 0.0, 0.3])  # object motion per frame (camera-like axes)
    L = np.column_stack([rng.uniform(-25, 25, 400), rng.uniform(-6, 3, 400), rng.uniform(10, 60, 400)])
    obj0 = np.column_stack([rng.uniform(-3, 3, 80), rng.uniform(-1.2, 1.2, 80), rng.uniform(-1.5, 1.5, 80)]) + [
        -6.0,
        0.0,
        25.0,
    ]
    win = WindowSmoother(K, 0.4, 8)
    truth, obj = [], obj0
    for k in range(8):
        X_true = make_T(so3_exp([0.0, 0.01 * k, 0.0]), [0.0, 0.0, 0.8 * k])
        truth.append(X_true)
        if k:
            obj = obj @ Hm[:3, :3].T + Hm[:3, 3]

        def see(P, X_true=X_true):
            Pc = (P - X_true[:3, 3]) @ X_true[:3, :3]
            u = K[0, 0] * Pc[:, 0] / Pc[:, 2] + K[0, 2] + rng.normal(0, 0.5, len(P))
            v = K[1, 1] * Pc[:, 1] / Pc[:, 2] + K[1, 2] + rng.normal(0, 0.5, len(P))
            return u, v, Pc[:, 2]

        u, v, z = see(L)
        obs = [(i, u[i], v[i], z[i]) for i in range(len(L))]
        u, v, z = see(obj)
        dyn = [(1000 + i, 7, u[i], v[i], z[i]) for i in range(len(obj))]
        X0 = X_true if k == 0 else X_true @ make_T(so3_exp(rng.normal(0, 0.005, 3)), rng.normal(0, 0.05, 3))
        win.add(WindowFrame(k, X0, obs, (0.5, 0.05), dyn=dyn))
    out = win.optimize()
    assert max(np.linalg.norm(out[k][:3, 3] - truth[k][:3, 3]) for k in range(8)) < 0.02
    assert len(win.object_motions) == 7
    obj = obj0
    for k in range(1, 8):  # the motion of the object's centre, frame by frame
        H = win.object_motions[(7, k)]
        c = obj.mean(0)
        assert rot_angle_deg(H[:3, :3].T @ Hm[:3, :3]) < 0.3
        assert np.linalg.norm((H[:3, :3] @ c + H[:3, 3]) - (Hm[:3, :3] @ c + Hm[:3, 3])) < 0.05
        obj = obj @ Hm[:3, :3].T + Hm[:3, 3]


@pytest.mark.parametrize("scale", [1.0, 3.0])
def test_gyro_bias_filter_is_honest_when_its_rotation_sigma_matches_the_errors(scale):
    """Loose mode's gyro-bias filter on a camera at rest: a gyro with a constant bias, and each
    frame's visual rotation off the truth by 3x the sigma the pose's Gauss-Newton information
    gives (as measured on the generated scenarios, SlamConfig.gyro_bias_rot_scale). With the
    scale at 3 the filter takes every frame and its covariance covers its error after 60 frames;
    at 1 it claims too small a sigma, and its chi-square gate refuses frames that are fine."""
    from types import SimpleNamespace

    from perception.slam.system import DynamicSLAM, SlamConfig
    from sim.geometry import so3_exp

    rng = np.random.default_rng(11)
    b_true = np.array([1.5e-3, -1.0e-3, 0.8e-3])  # rad/s, body frame
    t = np.arange(0, 6.2, 0.005)
    imu = {"t_ns": np.rint(t * 1e9).astype(np.int64)}
    imu.update({f"w{c}": b_true[j] + 0 * t for j, c in enumerate("xyz")})
    imu.update({"ax": 0 * t, "ay": 0 * t, "az": 9.81 + 0 * t})
    T_body_cam = make_T(np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]), [0.2, 0.0, 0.1])
    meta = SimpleNamespace(K=K, baseline_m=0.4, T_body_cam0=T_body_cam, raw={})
    slam = DynamicSLAM(meta, SlamConfig(class_offsets="", body_templates="", gyro_bias_rot_scale=scale), imu=imu)
    P = np.column_stack([rng.uniform(-40, 40, 60), rng.uniform(-20, 5, 60), rng.uniform(30, 150, 60)])  # a far view
    uv0 = np.column_stack([K[0, 0] * P[:, 0] / P[:, 2] + K[0, 2], K[1, 1] * P[:, 1] / P[:, 2] + K[1, 2]])
    sig_px = 0.3
    J = fe.pixel_jacobian(K, P).reshape(-1, 6)
    sig_rot = np.sqrt(np.diag(np.linalg.inv(J.T @ J / sig_px**2)[3:, 3:]))  # camera frame, rad
    slam.t_ns = [int(k * 1e8) for k in range(61)]
    taken = 0
    for k in range(1, 61):
        T_vision = make_T(so3_exp(3.0 * sig_rot * rng.normal(size=3)), np.zeros(3))  # at rest: truth I
        uv = uv0 + rng.normal(0, sig_px, uv0.shape)
        before = None if slam.bias is None else np.asarray(slam.bias.gyroscope()).copy()
        slam._observe_gyro_bias(k, T_vision, P, uv)
        after = None if slam.bias is None else np.asarray(slam.bias.gyroscope())
        taken += after is not None and (before is None or not np.array_equal(before, after))
    err = np.asarray(slam.bias.gyroscope()) - b_true
    z = err / np.sqrt(np.diag(slam._bias_P))
    # measured over seeds 11-15: at 3, all 60 taken and |z| <= 1.4; at 1, 50-53 taken, |z| up to 2.8
    if scale == 3.0:
        assert taken == 60 and np.abs(z).max() < 3.0, (taken, z)
    else:
        assert taken <= 56, (taken, z)


def test_sgm_disparity_range_is_a_config_field_and_keeps_the_subpixel_table():
    """`stereo_disparities` sets SLAM's SGM range: a narrower one gives depth nearer the image's
    left edge (SGM has none in the leftmost `range` columns), `stereo_pad_left` gives it up to the
    edge, the shipped sub-pixel table still applies to both, and a range that is not a multiple of
    16 is refused."""
    from types import SimpleNamespace

    from perception.slam.system import DynamicSLAM, SlamConfig

    rng = np.random.default_rng(3)
    tex = cv2.GaussianBlur(rng.integers(0, 255, (120, 260)).astype(np.uint8), (3, 3), 0)
    left = np.repeat(tex[:, 0:240, None], 3, axis=2)
    right = np.repeat(tex[:, 10:250, None], 3, axis=2)  # every pixel 10 px of disparity

    def stereo(n, pad=False):
        me = SimpleNamespace(K=np.diag([381.0, 381.0, 1.0]), meta=SimpleNamespace(baseline_m=0.4))
        me.cfg = SlamConfig(stereo_disparities=n, stereo_pad_left=pad).resolved()
        return DynamicSLAM._new_stereo(me)

    wide, narrow = stereo(96), stereo(64)
    assert narrow.params.num_disparities == 64 and narrow.subpixel is not None and wide.subpixel is not None
    dw, dn = wide.disparity(left, right), narrow.disparity(left, right)
    band = (slice(10, 110), slice(70, 90))  # columns only the narrower range covers
    assert (dw[band] < 0.5).all()
    assert np.median(np.abs(dn[band] - 10.0)) < 0.2
    # padded, the pair is matched up to the left edge, where the match lies in the right image
    padded = stereo(96, pad=True)
    assert padded.subpixel is not None
    dp = padded.disparity(left, right)
    assert (dp[10:110, :10] < 0.5).all()  # a disparity of 10 px: columns 0-9 have no match
    assert np.median(np.abs(dp[10:110, 14:90] - 10.0)) < 0.2
    assert np.median(np.abs(dp[10:110, 100:230] - dw[10:110, 100:230])) < 0.05
    for bad in (0, 40):
        with pytest.raises(ValueError, match="stereo_disparities.*multiple of 16"):
            SlamConfig(stereo_disparities=bad).resolved()
    from perception.stereo.sgm import SGMParams

    with pytest.raises(ValueError, match="unknown SGM mode 'fast'"):
        SGMParams(mode="fast")
