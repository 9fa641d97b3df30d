"""Target state estimation: the fixed-lag RTS smoother against the batch solution, and taking a
lost target's track up again (re-identification) against hand-made tracks."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from perception.slam.objects import CVFilter, LagSmoother, Track, flow_velocity
from perception.slam.system import DynamicSLAM, SlamConfig


def _track(rng, n=40, dt=0.1, sigma=0.8):
    t = np.arange(n) * dt
    v = np.array([6.0, -2.0, 0.0])
    truth = np.array([10.0, 40.0, 1.5]) + t[:, None] * v + 0.3 * np.sin(t)[:, None]
    return t, truth, truth + rng.normal(scale=sigma, size=truth.shape)


def _filter_and_smooth(t, z, sigma, lag):
    f = CVFilter(z[0], sigma)
    sm = LagSmoother(lag)
    filtered, smoothed = np.zeros((len(t), 6)), np.zeros((len(t), 6))
    for k in range(len(t)):
        f.update(t[k], z[k], sigma, None)
        filtered[k] = f.x
        for row, x in sm.add(7, k, f):
            smoothed[row] = x
    for row, x in sm.flush():
        smoothed[row] = x
    return f, filtered, smoothed


def _batch(t, z, sigma, f):
    """MAP of the whole linear-Gaussian problem by least squares: the unknowns are the first state
    and the white acceleration of each step (x_k = F x_(k-1) + G w_k, w_k ~ N(0, q I)), with the
    filter's prior on the first state and position measurements. RTS must reproduce it."""
    n = len(t)
    m = 6 + 3 * (n - 1)
    maps = [np.hstack([np.eye(6), np.zeros((6, m - 6))])]  # x_k = maps[k] @ theta
    for k in range(1, n):
        dt = t[k] - t[k - 1]
        F = np.eye(6)
        F[:3, 3:] = np.eye(3) * dt
        G = np.vstack([np.eye(3) * 0.5 * dt * dt, np.eye(3) * dt])
        Mk = F @ maps[-1]
        Mk[:, 6 + 3 * (k - 1) : 9 + 3 * (k - 1)] += G
        maps.append(Mk)
    rows, rhs = [], []
    P0 = np.diag([sigma**2] * 3 + [25.0] * 3)
    W0 = np.linalg.cholesky(np.linalg.inv(P0)).T
    rows.append(W0 @ maps[0])
    rhs.append(W0 @ np.concatenate([z[0], np.zeros(3)]))
    for k in range(n):
        rows.append(maps[k][:3] / sigma)
        rhs.append(z[k] / sigma)
    for k in range(1, n):
        sel = np.zeros((3, m))
        sel[:, 6 + 3 * (k - 1) : 9 + 3 * (k - 1)] = np.eye(3) / np.sqrt(f.q)
        rows.append(sel)
        rhs.append(np.zeros(3))
    theta = np.linalg.lstsq(np.vstack(rows), np.concatenate(rhs), rcond=None)[0]
    return np.array([Mk @ theta for Mk in maps])


def test_rts_with_a_long_lag_equals_the_batch_solution():
    rng = np.random.default_rng(3)
    t, _, z = _track(rng, n=25)
    f, _, smoothed = _filter_and_smooth(t, z, 0.8, lag=100)
    np.testing.assert_allclose(smoothed, _batch(t, z, 0.8, f), atol=1e-5)


def test_fixed_lag_smoothing_beats_the_filter():
    rng = np.random.default_rng(4)
    err_f, err_s = [], []
    for _ in range(5):
        t, truth, z = _track(rng)
        _, filtered, smoothed = _filter_and_smooth(t, z, 0.8, lag=10)
        err_f.append(np.linalg.norm(filtered[:, :3] - truth, axis=1))
        err_s.append(np.linalg.norm(smoothed[:, :3] - truth, axis=1))
    rf, rs = np.sqrt(np.mean(np.concatenate(err_f) ** 2)), np.sqrt(np.mean(np.concatenate(err_s) ** 2))
    assert rs < 0.8 * rf, (rs, rf)


def test_a_static_track_is_held_and_smoothed_over_its_whole_length():
    """A target tested static keeps its states until the track ends (``hold``): every row then
    takes the estimate of all the measurements, the batch solution, where the lag alone leaves
    the early rows with the few measurements of their first frames. Once it moves, the states
    past the lag are finalised at once."""
    rng = np.random.default_rng(8)
    n, sigma = 40, 1.0
    t = np.arange(n) * 0.1
    truth = np.array([30.0, -12.0, 2.0])
    z = truth + rng.normal(scale=sigma, size=(n, 3))
    f, sm = CVFilter(z[0], sigma), LagSmoother(3)
    out = {}
    for k in range(n):
        f.update(t[k], z[k], sigma, False)  # tested static
        out.update(sm.add(2, k, f, hold=600))
    assert not out, "a held track gives back no row before it ends"
    out.update(sm.flush())
    smoothed = np.array([out[k] for k in range(n)])
    np.testing.assert_allclose(smoothed[:, :3], np.broadcast_to(f.x[:3], (n, 3)), atol=1e-3)
    assert np.linalg.norm(f.x[:3] - truth) < 3 * sigma / np.sqrt(n)
    # the same measurements with the lag alone: the first rows are finalised from their first frames
    f2, sm2, lagged = CVFilter(z[0], sigma), LagSmoother(3), {}
    for k in range(n):
        f2.update(t[k], z[k], sigma, False)
        lagged.update(sm2.add(2, k, f2))
    lagged.update(sm2.flush())
    lag_err = np.array([np.linalg.norm(lagged[k][:3] - truth) for k in range(n)])
    held_err = np.linalg.norm(smoothed[:, :3] - truth, axis=1)
    assert np.sqrt(np.mean(held_err**2)) < np.sqrt(np.mean(lag_err**2))
    assert lag_err[0] > 2 * held_err[0]
    # hold released (it moves): all but the last `lag` states come back in one call
    f3, sm3 = CVFilter(z[0], sigma), LagSmoother(3)
    for k in range(10):
        f3.update(t[k], z[k], sigma, None)
        assert not sm3.add(4, k, f3, hold=600)
    f3.update(t[10], z[10], sigma, True)
    back = sm3.add(4, 10, f3, hold=0)
    assert [r for r, _ in back] == list(range(8)) and len(sm3.hist[4]) == 3


def test_a_target_that_stops_is_not_pulled_back_by_its_dropped_velocity():
    """A moving target tested static on its last frames has its velocity zeroed by the filter:
    the smoother must undo that same prior, not the plain prediction (with which the dropped
    8 m/s pulled the smoothed track metres back along its path)."""
    rng = np.random.default_rng(11)
    n, sigma, dt = 30, 0.5, 0.1
    t = np.arange(n) * dt
    v = np.array([8.0, -3.0, 0.0])
    stop = n - 3  # it stops here and stands for the last frames
    truth = np.array([20.0, 5.0, 1.0]) + np.minimum(t, t[stop])[:, None] * v
    z = truth + rng.normal(scale=sigma, size=truth.shape)
    f, sm, out, filtered = CVFilter(z[0], sigma), LagSmoother(15), {}, []
    for k in range(n):
        f.update(t[k], z[k], sigma, k < stop)
        filtered.append(f.x[:3].copy())
        out.update(sm.add(5, k, f, hold=600 if k >= stop else 0))
    out.update(sm.flush())
    smoothed = np.array([out[k][:3] for k in range(n)])
    err_s = np.linalg.norm(smoothed - truth, axis=1)
    err_f = np.linalg.norm(np.array(filtered) - truth, axis=1)
    assert err_s.max() < 2 * sigma, err_s.round(2)  # 2.24 m with the plain prediction
    assert np.sqrt(np.mean(err_s**2)) < np.sqrt(np.mean(err_f**2))


def test_a_forgotten_place_is_replaced_on_every_held_row():
    """A parked target fitted with a wrong heading sits 1.8 m off; once the heading is corrected
    the filter forgets its place (``forget``): the new fits place it, the prediction the gate
    sees is loose at once, and at the track's end every held row takes the new place."""
    rng = np.random.default_rng(5)
    n, change, sigma = 30, 20, 0.3
    t = np.arange(n) * 0.1
    truth = np.array([25.0, 4.0, 1.0])
    z = truth + rng.normal(scale=sigma, size=(n, 3))
    z[:change, 0] += 1.8  # the wrong heading's fits

    def run(forget):
        f, sm, out = CVFilter(z[0], sigma), LagSmoother(5), {}
        for k in range(n):
            if forget and k == change:
                tight = f.predict(t[k])[2][0, 0]
                f.forget(25.0)
                assert f.predict(t[k])[2][0, 0] > tight + 24.0  # the gate lets the new place in
            f.update(t[k], z[k], sigma, False)
            out.update(sm.add(1, k, f, hold=600))
        out.update(sm.flush())
        return np.array([out[k][:3] for k in range(n)])

    kept, forgot = run(False), run(True)
    assert np.linalg.norm(kept - truth, axis=1).min() > 1.0  # the mean of all: over a metre off
    np.testing.assert_allclose(forgot, np.broadcast_to(forgot[-1], (n, 3)), atol=1e-3)  # one place
    assert np.linalg.norm(forgot[-1] - truth) < 3 * sigma * np.sqrt(3 / (n - change))


def test_smoother_turns_with_the_world():
    rng = np.random.default_rng(5)
    t, _, z = _track(rng, n=12)
    c, s = np.cos(0.4), np.sin(0.4)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    R6 = np.kron(np.eye(2), R)
    f, sm = CVFilter(z[0], 0.8), LagSmoother(100)
    f2, sm2 = CVFilter(R @ z[0], 0.8), LagSmoother(100)
    for k in range(len(t)):
        if k == 6:  # turn the first world half-way
            f.x, f.P = R6 @ f.x, R6 @ f.P @ R6.T
            sm.transform(R6)
        f.update(t[k], (R @ z[k]) if k >= 6 else z[k], 0.8, None)
        sm.add(1, k, f)
        f2.update(t[k], R @ z[k], 0.8, None)
        sm2.add(1, k, f2)
    a, b = dict(sm.flush()), dict(sm2.flush())
    for k in range(len(t)):
        np.testing.assert_allclose(a[k], b[k], atol=1e-6)


def _slam(**cfg):
    """A SLAM on a 320x240 camera (fx 400, baseline 0.4 m) with the given SlamConfig fields."""
    K = np.array([[400.0, 0.0, 160.0], [0.0, 400.0, 120.0], [0.0, 0.0, 1.0]])
    meta = SimpleNamespace(K=K, baseline_m=0.4, T_body_cam0=np.eye(4), raw={})
    s = DynamicSLAM(meta, SlamConfig(imu="off", class_offsets="", **cfg))
    s.X = [np.eye(4)]
    return s


def _lost_track(slam, tid, cls, p, v, last_frame, t):
    tr = Track(tid)
    tr.votes[cls] += 5
    tr.last_frame = last_frame
    tr.filter = CVFilter(np.asarray(p, float), 0.5)
    tr.filter.x[3:] = v
    tr.filter.P[3:, 3:] = np.eye(3) * 0.1
    tr.filter.t = t
    slam.tracker.tracks[tid] = tr
    slam.tracker.next_id = max(slam.tracker.next_id, tid + 1)
    return tr


def _mask_at(K, P, shape=(240, 320), half=6):
    """A square mask around the projection of camera-frame point P, with its depth."""
    u, v = K[0, 0] * P[0] / P[2] + K[0, 2], K[1, 1] * P[1] / P[2] + K[1, 2]
    m = np.zeros(shape, bool)
    m[int(v) - half : int(v) + half, int(u) - half : int(u) + half] = True
    return m


def test_a_target_lost_behind_cover_gets_its_track_back():
    slam = _slam()
    K = slam.K
    # a truck (class 8) last seen 12 frames ago at (2, 0, 30) m driving +x at 5 m/s, and a jeep
    # (class 6) lost nearby; the truck reappears where its filter predicts it
    truck = _lost_track(slam, 1, 8, [2.0, 0.0, 30.0], [5.0, 0.0, 0.0], last_frame=0, t=0.0)
    _lost_track(slam, 2, 6, [6.0, 0.0, 31.0], [0.0, 0.0, 0.0], last_frame=0, t=0.0)
    k, t_s = 12, 1.2
    P_seen = np.array([2.0 + 5.0 * 1.2, 0.0, 30.0])
    depth = np.full((240, 320), 30.0, np.float32)
    masks = {5: _mask_at(K, P_seen)}
    assoc = slam.tracker.associate(k, masks, None)
    assert assoc[5].id not in (1, 2)  # no mask overlap: a new track at first
    slam._reidentify(k, t_s, assoc, masks, {5: 8}, depth)
    assert assoc[5] is truck and truck.last_frame == k
    assert len(slam.tracker.tracks) == 2 and slam.reids == 1


def test_reidentification_refuses_a_neighbour_an_uncertain_filter_would_let_through():
    """A track that coasted long enough to be uncertain by tens of metres still gives way to the
    distance cap (REID_MAX_M): a same-class target 8 m from its prediction is a new one."""
    slam = _slam()
    tr = _lost_track(slam, 1, 8, [2.0, 0.0, 30.0], [0.0, 0.0, 0.0], last_frame=0, t=0.0)
    tr.filter.P = np.eye(6) * 400.0  # 20 m of position sigma: the chi-square gate alone passes 8 m
    depth = np.full((240, 320), 30.0, np.float32)
    masks = {5: _mask_at(slam.K, np.array([10.0, 0.0, 30.0]))}
    assoc = slam.tracker.associate(12, masks, None)
    slam._reidentify(12, 1.2, assoc, masks, {5: 8}, depth)
    assert assoc[5].id != 1 and slam.reids == 0


def test_reidentification_refuses_the_wrong_class_and_far_targets():
    for cls, P_seen in ((6, [8.0, 0.0, 30.0]), (8, [20.0, 0.0, 30.0])):
        slam = _slam()
        _lost_track(slam, 1, 8, [2.0, 0.0, 30.0], [5.0, 0.0, 0.0], last_frame=0, t=0.0)
        depth = np.full((240, 320), 30.0, np.float32)
        masks = {5: _mask_at(slam.K, np.array(P_seen))}
        assoc = slam.tracker.associate(12, masks, None)
        slam._reidentify(12, 1.2, assoc, masks, {5: cls}, depth)
        assert assoc[5].id != 1 and slam.reids == 0


def test_corrected_centre_uses_the_view_azimuth_bin_or_the_viewing_frame():
    from perception.slam.shapes import AZIMUTH_BINS, corrected_centre

    az = np.zeros((AZIMUTH_BINS, 3))
    az[0] = [1.5, 0.0, 0.1]  # seen from the front: the visible centre is 1.5 m ahead
    az[1] = [0.5, 0.0, 0.1]
    az[4] = [-2.0, 0.0, 0.1]  # seen from behind: 2 m behind
    offsets = {8: {"offset": np.array([0.0, 0.0, 0.1]), "view": np.array([-0.4, 0.2, 0.1]), "azimuth": az}}
    c = np.array([10.0, 5.0, 1.0])
    v = np.array([0.0, 3.0, 0.0])  # heading +y
    front = corrected_centre(c, 8, offsets, v, cam=c + [0.0, 30.0, 0.0])  # camera ahead of it
    np.testing.assert_allclose(front, c - [0.0, 1.5, 0.1], atol=1e-9)
    back = corrected_centre(c, 8, offsets, v, cam=c + [0.0, -30.0, 0.0])
    np.testing.assert_allclose(back, c - [0.0, -2.0, 0.1], atol=1e-9)
    # half-way between the bins at 0 and 45 deg: the mean of their offsets
    half = np.deg2rad(22.5)
    mid = corrected_centre(c, 8, offsets, v, cam=c + 30.0 * np.array([-np.sin(half), np.cos(half), 0.0]))
    np.testing.assert_allclose(mid, c - [0.0, 1.0, 0.1], atol=1e-9)
    # parked (no heading): the viewing-frame offset, along the ray from the camera, left, up
    parked = corrected_centre(c, 8, offsets, None, cam=c - [30.0, 0.0, 0.0])
    np.testing.assert_allclose(parked, c - [-0.4, 0.2, 0.1], atol=1e-9)
    # an unknown class is left alone; an old file (target-frame offset only) corrects z without heading
    np.testing.assert_allclose(corrected_centre(c, 3, offsets, None, cam=c), c)
    old = {8: {"offset": np.array([1.0, 0.0, 0.3]), "view": None, "azimuth": None}}
    np.testing.assert_allclose(corrected_centre(c, 8, old, None, cam=c - [30.0, 0.0, 0.0]), c - [0.0, 0.0, 0.3])


def test_only_confirmed_tracks_reach_the_map_and_the_online_estimate(tmp_path):
    from sim import format as fmt

    slam = _slam()
    slam.t_ns = [0]
    for tid, hits in ((1, 5), (2, 1)):  # a confirmed track and a one-frame blip
        tr = Track(tid)
        tr.votes[8] += hits
        tr.hits = hits
        slam.tracker.tracks[tid] = tr
        slam.rows.append([0, 0, tid, 8, 1.0, 2.0, 3.0, 0.0, 0.0, 0.0, 0])
    assert [t["id"] for t in slam.estimate(0).targets] == [1]
    slam.write(tmp_path, {"frames": 1, "lost": [], "fps": 1.0, "seconds": 1.0}, {})
    rows = fmt.Run(tmp_path).targets()
    assert rows["track_id"].tolist() == [1]


def test_negative_target_settings_are_refused_with_the_setting_named():
    import pytest

    for name in ("target_lag", "reid_frames", "min_hits", "flow_heading_hits", "rebase_var"):
        with pytest.raises(ValueError, match=name):
            SlamConfig(**{name: -1}).resolved()
    for name, bad in (("target_gate", -1.0), ("body_yaws", 0)):
        with pytest.raises(ValueError, match=name):
            SlamConfig(**{name: bad}).resolved()


def test_body_covariance_is_loose_along_the_ray_and_tight_across():
    from perception.slam.objects import position_sigma_m
    from perception.slam.system import BODY_SIGMA_M, body_covariance

    ray = np.array([30.0, 40.0, 0.0])  # 50 m away, not along any axis
    C = body_covariance(ray, 381.0, 0.4, 0.08)
    u = ray / 50.0
    along = position_sigma_m(50.0, 381.0, 0.4, 0.08)
    np.testing.assert_allclose(u @ C @ u, along**2, rtol=1e-9)
    across = np.array([-0.8, 0.6, 0.0])
    np.testing.assert_allclose(across @ C @ across, BODY_SIGMA_M**2, rtol=1e-9)
    np.testing.assert_allclose(C, C.T)
    assert along > BODY_SIGMA_M
    # a large mask's fit is trusted more along the ray; a small one's no less than the distance model
    big = u @ body_covariance(ray, 381.0, 0.4, 0.08, n_px=900) @ u
    np.testing.assert_allclose(np.sqrt(big), 0.2 + 2500 * (1 / 30) / (381.0 * 0.4), rtol=1e-9)
    assert np.sqrt(big) < 0.5 * along
    huge = u @ body_covariance(ray, 381.0, 0.4, 0.08, n_px=10000) @ u  # the 0.025 px floor
    np.testing.assert_allclose(np.sqrt(huge), 0.2 + 2500 * 0.025 / (381.0 * 0.4), rtol=1e-9)
    np.testing.assert_allclose(u @ body_covariance(ray, 381.0, 0.4, 0.08, n_px=40) @ u, along**2, rtol=1e-9)
    unrefined = u @ body_covariance(ray, 381.0, 0.4, 0.25, n_px=900) @ u
    assert unrefined > big
    # an unrefined mask's fit keeps its own disparity noise, however many pixels it has
    looser = u @ body_covariance(ray, 381.0, 0.4, 0.5, n_px=10000) @ u
    np.testing.assert_allclose(np.sqrt(looser), position_sigma_m(50.0, 381.0, 0.4, 0.5), rtol=1e-9)
    assert looser > unrefined
    # an oracle's true depth: the fit errs along the ray as across it, however far the target
    far = np.array([90.0, 120.0, 0.0])  # 150 m
    np.testing.assert_allclose(
        body_covariance(far, 381.0, 0.4, 0.08, n_px=300, exact_depth=True), BODY_SIGMA_M**2 * np.eye(3)
    )
    assert u @ body_covariance(far, 381.0, 0.4, 0.08, n_px=300) @ u > 25 * BODY_SIGMA_M**2
    # scaled (SlamConfig.body_disparity_scale): the mask-size model's disparity noise, and only it
    half = u @ body_covariance(ray, 381.0, 0.4, 0.08, n_px=900, scale=0.5) @ u
    np.testing.assert_allclose(np.sqrt(half), 0.2 + 2500 * (0.5 / 30) / (381.0 * 0.4), rtol=1e-9)
    half_floor = u @ body_covariance(ray, 381.0, 0.4, 0.08, n_px=10000, scale=0.5) @ u
    np.testing.assert_allclose(np.sqrt(half_floor), 0.2 + 2500 * 0.0125 / (381.0 * 0.4), rtol=1e-9)
    np.testing.assert_allclose(u @ body_covariance(ray, 381.0, 0.4, 0.5, n_px=10000, scale=0.5) @ u, looser)
    np.testing.assert_allclose(across @ body_covariance(ray, 381.0, 0.4, 0.08, 900, scale=0.5) @ across, 1.0)


def test_a_confirmed_track_refuses_a_measurement_its_filter_cannot_explain():
    """A mask that stays associated with a confirmed track but measures 10 m off its filter (it
    took in another target) is refused: the track keeps its state; a close one is taken."""
    K = np.array([[400.0, 0.0, 160.0], [0.0, 400.0, 120.0], [0.0, 0.0, 1.0]])
    meta = SimpleNamespace(K=K, baseline_m=0.4, T_body_cam0=np.eye(4), raw={})
    for seen_at, refused in (([0.0, 0.0, 40.0], True), ([0.0, 0.0, 30.3], False)):
        slam = DynamicSLAM(meta, SlamConfig(imu="off", class_offsets="", body_templates=""))
        slam.X, slam.t_ns = [np.eye(4), np.eye(4)], [0, 100_000_000]
        tr = _lost_track(slam, 1, 8, [0.0, 0.0, 30.0], [0.0, 0.0, 0.0], last_frame=0, t=0.0)
        tr.hits = 10
        P = np.array(seen_at)
        mask = _mask_at(K, P)
        tr.last_mask = mask
        depth = np.where(mask, P[2], 0.0).astype(np.float32)
        slam._masks, slam._refined = {5: mask}, {5}
        pri = SimpleNamespace(detections=[{"id": 5, "class_id": 8}])
        slam._objects(1, pri, np.where(mask, 5, 0), depth, None)
        assert slam.gated == int(refused)
        if refused:
            np.testing.assert_allclose(tr.filter.position, [0.0, 0.0, 30.0])
            assert tr.hits == 10
        else:
            assert tr.hits == 11 and tr.filter.position[2] > 30.0


def test_the_gate_keeps_the_noise_it_was_tuned_with(monkeypatch):
    """body_disparity_scale tightens a body fit's along-ray noise in its track's filter, not in
    the gate: a confirmed track 60 m away whose fit moved 6.5 m along the ray (a parked target's
    heading turned) takes it with the scale 0.5 as with 1, though the tightened noise alone would
    refuse it, and the tighter filter moves farther toward it."""
    from perception.slam.system import body_covariance

    K = np.array([[400.0, 0.0, 160.0], [0.0, 400.0, 120.0], [0.0, 0.0, 1.0]])
    meta = SimpleNamespace(K=K, baseline_m=0.4, T_body_cam0=np.eye(4), raw={})
    P = np.array([0.0, 0.0, 66.5])
    monkeypatch.setattr(DynamicSLAM, "_body", lambda self, *a, **k: P.copy())  # the fit's centre
    moved = {}
    for scale in (1.0, 0.5):
        cfg = SlamConfig(imu="off", class_offsets="", body_templates="", body_disparity_scale=scale)
        slam = DynamicSLAM(meta, cfg)
        slam.X, slam.t_ns = [np.eye(4), np.eye(4)], [0, 100_000_000]
        tr = _lost_track(slam, 1, 8, [0.0, 0.0, 60.0], [0.0, 0.0, 0.0], last_frame=0, t=0.0)
        tr.hits = 10
        mask = _mask_at(K, P)
        tr.last_mask = mask
        slam._masks, slam._refined = {5: mask}, {5}
        pri = SimpleNamespace(detections=[{"id": 5, "class_id": 8}])
        slam._objects(1, pri, np.where(mask, 5, 0), np.where(mask, P[2], 0.0).astype(np.float32), None)
        assert slam.gated == 0 and tr.hits == 11
        moved[scale] = tr.filter.position[2] - 60.0
    assert 0 < moved[1.0] < moved[0.5] < 6.5
    S = np.eye(3) * 0.5**2 + body_covariance(P, 400.0, 0.4, 0.08, int(mask.sum()), scale=0.5)
    y = np.array([0.0, 0.0, 6.5])
    assert y @ np.linalg.solve(S, y) > SlamConfig().target_gate


def test_a_young_track_its_filter_cannot_explain_starts_again_without_its_first_rows():
    """A track seen twice 15 m short (its first masks took in a nearer target) and then where it
    is starts again there, and its two wrong rows are never reported; with the rule off, or for
    a measurement its filter explains, it goes on (three rows)."""
    K = np.array([[400.0, 0.0, 160.0], [0.0, 400.0, 120.0], [0.0, 0.0, 1.0]])
    meta = SimpleNamespace(K=K, baseline_m=0.4, T_body_cam0=np.eye(4), raw={})
    for third, restart in (([0.0, 0.0, 45.0], True), ([0.0, 0.0, 45.0], False), ([0.0, 0.0, 30.3], None)):
        cfg = SlamConfig(imu="off", class_offsets="", body_templates="", young_restart=restart is not False)
        slam = DynamicSLAM(meta, cfg)
        slam.X, slam.t_ns = [np.eye(4)], [0]
        for k, P in enumerate(([0.0, 0.0, 30.0], [0.0, 0.0, 30.0], third)):
            if k:
                slam.X.append(np.eye(4))
                slam.t_ns.append(k * 100_000_000)
            P = np.array(P)
            mask = _mask_at(K, P)
            depth = np.where(mask, P[2], 0.0).astype(np.float32)
            slam._masks, slam._refined = {5: mask}, {5}
            pri = SimpleNamespace(detections=[{"id": 5, "class_id": 8}])
            slam._objects(k, pri, np.where(mask, 5, 0), depth, None)
        (tr,) = slam.tracker.tracks.values()
        rows = list(slam.rows.all())
        if restart:
            assert slam.restarted == 1 and tr.hits == 1 and [r[0] for r in rows] == [2]
            assert rows[0][6] > 44.0  # the filter starts at the new place, not between the two
        else:
            assert slam.restarted == 0 and tr.hits == 3 and [r[0] for r in rows] == [0, 1, 2]


@pytest.mark.parametrize("gap, max_gap_s, restarted", [(4, 0.3, True), (3, 0.3, False), (4, 0.0, False)])
def test_a_young_tracks_measurements_must_come_close_together(gap, max_gap_s, restarted):
    """A track measured at frames 0 and 1 and then only ``gap`` frames later (10 Hz) starts again
    there, its two rows never reported, when that is longer than young_max_gap_s: five
    measurements spread thin over a sequence (a fragment of a mask now and then) do not confirm a
    track. Within the gap, or with the rule off (0), it goes on."""
    slam = _slam(body_templates="", young_max_gap_s=max_gap_s)
    K = slam.K
    P = np.array([0.0, 0.0, 30.0])
    mask = _mask_at(K, P)
    depth = np.where(mask, P[2], 0.0).astype(np.float32)
    pri = SimpleNamespace(detections=[{"id": 5, "class_id": 8}])
    none = SimpleNamespace(detections=[])
    slam.X, slam.t_ns = [], []
    for k in range(2 + gap):
        slam.X.append(np.eye(4))
        slam.t_ns.append(k * 100_000_000)
        seen = k in (0, 1, 1 + gap)  # unseen in between (hidden)
        slam._masks, slam._refined = ({5: mask}, {5}) if seen else ({}, set())
        inst = np.where(mask, 5, 0) if seen else np.zeros(mask.shape, int)
        slam._objects(k, pri if seen else none, inst, depth, None)
    (tr,) = slam.tracker.tracks.values()
    frames = [r[0] for r in slam.rows.all()]
    if restarted:
        assert slam.restarted == 1 and tr.hits == 1 and frames == [1 + gap]
    else:
        assert slam.restarted == 0 and tr.hits == 3 and frames == [0, 1, 1 + gap]


def test_flow_velocity_is_the_median_scene_flow_and_refuses_one_carried_off_the_target():
    rng = np.random.default_rng(3)
    P0 = rng.normal(size=(200, 3)) + [0.0, 0.0, 30.0]
    P1 = P0 + [0.8, -0.3, 0.05]  # 0.1 s: 8 m/s, -3 m/s
    off = rng.random(200) < 0.3  # 30 % of the pixels carried onto a background 40-60 m behind
    P1[off] += np.column_stack([np.zeros(off.sum()), np.zeros(off.sum()), rng.uniform(40, 60, off.sum())])
    np.testing.assert_allclose(flow_velocity((P0, P1), 0.1, 30.0), [8.0, -3.0, 0.5], atol=1e-9)
    P1[: int(0.7 * 200)] += [20.0, 0.0, 0.0]  # most of them: 200 m/s over the ground
    assert flow_velocity((P0, P1), 0.1, 30.0) is None


def test_a_young_moving_tracks_heading_comes_from_its_scene_flow():
    """A truck 30 m ahead drives 1 m to the right in 0.1 s. Its track has one measurement, so its
    filter has no velocity yet: the body fit gets the scene flow's velocity (flow_heading_hits)
    to head it, not the filter's zero; with flow_heading_hits 0 it gets the filter's."""
    K = np.array([[400.0, 0.0, 160.0], [0.0, 400.0, 120.0], [0.0, 0.0, 1.0]])
    meta = SimpleNamespace(K=K, baseline_m=0.4, T_body_cam0=np.eye(4), raw={})
    P0, P1 = np.array([0.0, 0.0, 30.0]), np.array([1.0, 0.0, 30.0])
    m0, m1 = _mask_at(K, P0, half=10), _mask_at(K, P1, half=10)
    flow = np.zeros((240, 320, 2), np.float32)
    flow[m0, 0] = K[0, 0] * (P1[0] - P0[0]) / P0[2]  # 13.3 px to the right
    for hits, expect in ((5, [10.0, 0.0, 0.0]), (0, [0.0, 0.0, 0.0])):
        slam = DynamicSLAM(meta, SlamConfig(imu="off", class_offsets="", body_templates="", flow_heading_hits=hits))
        slam.X, slam.t_ns = [np.eye(4), np.eye(4)], [0, 100_000_000]
        tr = _lost_track(slam, 1, 8, P0, [0.0, 0.0, 0.0], last_frame=0, t=0.0)
        tr.hits, tr.last_mask = 1, m0
        slam.moving[1] = []
        slam.assoc = {0: {5: tr}}
        seen = []
        slam._body = lambda track, mask, depth, c, vel, *a, seen=seen: seen.append(vel)  # the heading's velocity
        slam._masks, slam._refined = {5: m1}, {5}
        prev = {"labels": np.where(m0, 5, 0), "flow": flow, "depth": np.where(m0, 30.0, 0.0).astype(np.float32)}
        pri = SimpleNamespace(detections=[{"id": 5, "class_id": 8}])
        slam._objects(1, pri, np.where(m1, 5, 0), np.where(m1, 30.0, 0.0).astype(np.float32), prev)
        assert slam.moving[1] == [True]
        (vel,) = seen
        np.testing.assert_allclose(vel, expect, atol=1e-6)


def test_a_mask_too_small_to_place_gives_no_measurement_but_keeps_its_vote():
    """A 4x4 px mask (a target ~150 m away) casts its class vote, but its track takes no position
    from it (SlamConfig.min_target_px); a 12x12 px one is placed."""
    K = np.array([[400.0, 0.0, 160.0], [0.0, 400.0, 120.0], [0.0, 0.0, 1.0]])
    meta = SimpleNamespace(K=K, baseline_m=0.4, T_body_cam0=np.eye(4), raw={})
    for half, placed in ((2, False), (6, True)):
        slam = DynamicSLAM(meta, SlamConfig(imu="off", class_offsets="", body_templates=""))
        slam.X, slam.t_ns = [np.eye(4)], [0]
        P = np.array([0.0, 0.0, 30.0])
        mask = _mask_at(K, P, half=half)
        depth = np.where(mask, P[2], 0.0).astype(np.float32)
        slam._masks = {5: mask}
        pri = SimpleNamespace(detections=[{"id": 5, "class_id": 8}])
        slam._objects(0, pri, np.where(mask, 5, 0), depth, None)
        (tr,) = slam.tracker.tracks.values()
        assert tr.votes[8] == mask.sum()  # its vote: its pixels (vote_by_pixels)
        assert (tr.hits == 1) == placed and (tr.filter is not None) == placed


def test_a_mask_cut_by_the_image_border_gives_no_centroid_measurement():
    """A target entering at the image's right border shows a sliver whose centroid is metres off
    (its centre lies outside the image). Without a body fit to place it, the track keeps the
    vote but takes no position (SlamConfig.cut_centroids); the same mask inside the image, or
    with cut_centroids on, is placed."""
    K = np.array([[400.0, 0.0, 160.0], [0.0, 400.0, 120.0], [0.0, 0.0, 1.0]])
    meta = SimpleNamespace(K=K, baseline_m=0.4, T_body_cam0=np.eye(4), raw={})
    for at_border, cut_centroids, placed in ((True, False, False), (False, False, True), (True, True, True)):
        slam = DynamicSLAM(
            meta, SlamConfig(imu="off", class_offsets="", body_templates="", cut_centroids=cut_centroids)
        )
        slam.X, slam.t_ns = [np.eye(4)], [0]
        mask = np.zeros((240, 320), bool)
        if at_border:
            mask[100:118, 312:] = True  # 8 px of it inside, the rest beyond the border
        else:
            mask[100:118, 200:208] = True
        depth = np.where(mask, 30.0, 0.0).astype(np.float32)
        slam._masks = {5: mask}
        pri = SimpleNamespace(detections=[{"id": 5, "class_id": 8}])
        slam._objects(0, pri, np.where(mask, 5, 0), depth, None)
        (tr,) = slam.tracker.tracks.values()
        assert tr.votes[8] == mask.sum()  # its vote: its pixels (vote_by_pixels)
        assert (tr.hits == 1) == placed and (tr.filter is not None) == placed, (at_border, cut_centroids)


def test_a_flying_aircrafts_filter_allows_its_manoeuvres():
    """A new UAV or helicopter track (not yet tested still) gets the aircraft's white
    acceleration and start-speed sigmas; a ground vehicle, and an aircraft its moving tests call
    parked, the ground's."""
    K = np.array([[400.0, 0.0, 160.0], [0.0, 400.0, 120.0], [0.0, 0.0, 1.0]])
    meta = SimpleNamespace(K=K, baseline_m=0.4, T_body_cam0=np.eye(4), raw={})
    cfg = SlamConfig(
        imu="off", class_offsets="", body_templates="", target_accel_sigma_air=9.0, target_speed_sigma_air=14.0
    )
    for cls, parked, q, speed_var in (
        (5, False, 81.0, 196.0),
        (4, False, 81.0, 196.0),
        (8, False, 4.0, 25.0),
        (4, True, 4.0, 25.0),
    ):
        slam = DynamicSLAM(meta, cfg)
        slam.X, slam.t_ns = [np.eye(4)], [0]
        P = np.array([0.0, 0.0, 30.0])
        mask = _mask_at(K, P)
        depth = np.where(mask, P[2], 0.0).astype(np.float32)
        slam._masks = {5: mask}
        if parked:  # its track already said still by the moving tests
            tr = Track(1)
            slam.tracker.tracks[1] = tr
            slam.tracker.next_id = 2
            tr.last_mask = mask
            tr.last_frame = -1
            slam.moving[1] = [False, False, False]
        pri = SimpleNamespace(detections=[{"id": 5, "class_id": cls}])
        slam._objects(0, pri, np.where(mask, 5, 0), depth, None)
        (tr,) = slam.tracker.tracks.values()
        assert tr.filter.q == q, (cls, parked)
        assert tr.filter.speed_var == speed_var, (cls, parked)


def test_a_target_beyond_the_stereo_range_is_tracked_but_not_reported(tmp_path):
    """A confirmed track measured 200 m away takes the measurement (its filter moves, its hits
    count) but neither the online estimate nor targets.csv report it; at 30 m, or with the limit
    off (0), it is reported."""
    from sim import format as fmt

    K = np.array([[400.0, 0.0, 160.0], [0.0, 400.0, 120.0], [0.0, 0.0, 1.0]])
    meta = SimpleNamespace(K=K, baseline_m=0.4, T_body_cam0=np.eye(4), raw={})
    for z, limit, reported in ((200.0, 150.0, False), (30.0, 150.0, True), (200.0, 0.0, True)):
        slam = DynamicSLAM(meta, SlamConfig(imu="off", class_offsets="", body_templates="", max_target_range_m=limit))
        slam.X, slam.t_ns = [np.eye(4), np.eye(4)], [0, 100_000_000]
        tr = _lost_track(slam, 1, 8, [0.0, 0.0, z + 0.5], [0.0, 0.0, 0.0], last_frame=0, t=0.0)
        tr.filter.P[:3, :3] = np.eye(3) * 100.0  # a far target's filter is loose along the ray
        tr.hits = 10
        P = np.array([0.0, 0.0, z])
        mask = _mask_at(K, P)
        tr.last_mask = mask
        slam._masks, slam._refined = {5: mask}, {5}
        pri = SimpleNamespace(detections=[{"id": 5, "class_id": 8}])
        slam._objects(1, pri, np.where(mask, 5, 0), np.where(mask, z, 0.0).astype(np.float32), None)
        assert tr.hits == 11 and tr.filter.position[2] < z + 0.5  # tracked either way
        assert [t["id"] for t in slam.estimate(1).targets] == ([1] if reported else [])
        out = tmp_path / f"{z:.0f}-{limit:.0f}"
        slam.write(out, {"frames": 2, "lost": [], "fps": 1.0, "seconds": 1.0}, {})
        assert fmt.Run(out).targets()["track_id"].tolist() == ([1] if reported else [])


def test_a_negative_target_range_is_refused():
    import pytest

    with pytest.raises(ValueError, match="max_target_range_m"):
        SlamConfig(max_target_range_m=-1.0).resolved()


def test_target_filter_settings_are_checked():
    import pytest

    for name in (
        "target_accel_sigma",
        "target_speed_sigma",
        "target_accel_sigma_air",
        "target_speed_sigma_air",
        "unrefined_disparity_sigma_px",
        "flip_max_cost",
        "gyro_bias_rot_scale",
    ):
        with pytest.raises(ValueError, match=name):
            SlamConfig(**{name: 0.0}).resolved()
    negative = (
        "static_lag",
        "landmark_across_sigma_m",
        "flip_views",
        "flip_margin",
        "reflect_margin",
        "reflect_min_range_m",
    )
    for name in (*negative, "research_growth", "research_growth_tank"):
        with pytest.raises(ValueError, match=name):
            SlamConfig(**{name: -1}).resolved()
    f = CVFilter(np.zeros(3), 1.0, accel_sigma=3.0, speed_sigma=12.0)
    np.testing.assert_allclose(np.diag(f.P), [1, 1, 1, 144, 144, 144])
    assert f.q == 9.0


def _merge_scene(slam, b_depth: float):
    """Frame 10: a tank (class 2, track A, 33 m) beside a parked jeep (class 6, track B, 27 m),
    each with its own mask; frame 11: the jeep's mask is gone and the tank's takes in the jeep's
    pixels. The jeep's pixels there are at b_depth (m): 26 if the mask merged the two, or the
    depth of a nearer vehicle that drove in front of the jeep and hides it."""
    K = slam.K
    slam.X = [np.eye(4)] * 12
    a = _lost_track(slam, 1, 2, [0.0, 0.0, 33.0], [5.0, 0.0, 0.0], last_frame=10, t=1.0)
    b = _lost_track(slam, 2, 6, [3.0, 0.0, 27.0], [0.0, 0.0, 0.0], last_frame=10, t=1.0)
    mA, mB = _mask_at(K, np.array([0.0, 0.0, 33.0]), half=12), _mask_at(K, np.array([3.0, 0.0, 27.0]), half=6)
    mA &= ~mB
    a.last_mask, b.last_mask = mA, mB
    a.hits = b.hits = 2  # the jeep was seen twice before the merge
    slam.moving[1], slam.moving[2] = [True, True], [False, False]
    flow = np.zeros((240, 320, 2), np.float32)
    depth = np.full((240, 320), 80.0, np.float32)
    depth[mA], depth[mB] = 32.0, b_depth
    masks = {3: mA | mB}
    assoc = slam.tracker.associate(11, masks, flow)
    assert assoc[3] is a and b.ghost is not None and b.ghost.sum() == mB.sum()  # carried on by the flow
    cls = {3: 2}
    slam._split_merged(11, 1.1, assoc, masks, cls, depth)
    return a, b, mA, mB, assoc, masks, cls


def test_a_merged_mask_is_parted_between_the_two_tracks():
    slam = _slam()
    a, b, mA, mB, assoc, masks, cls = _merge_scene(slam, 26.0)
    assert slam.split_masks == 1 and len(masks) == 2
    new = next(t for t in masks if t != 3)
    assert assoc[new] is b and cls[new] == 6 and b.last_frame == 11
    assert np.array_equal(masks[new], mB) and np.array_equal(masks[3], mA)
    assert b.ghost is not None  # it goes on whole: the next frame's merged mask is parted by it too


def test_a_merged_mask_is_not_parted_for_a_moving_track_or_one_target_with_two_tracks():
    """Not parted: a moving B; an A whose filter is where B's is, or that has none yet (either may
    be B's own target with a second track); a mask whose rest lies at B's depth."""
    for case in ("moving", "same place", "new track", "same depth"):
        slam = _slam()
        K = slam.K
        slam.X = [np.eye(4)] * 12
        a = _lost_track(slam, 1, 2, [0.0, 0.0, 33.0], [5.0, 0.0, 0.0], last_frame=10, t=1.0)
        b = _lost_track(slam, 2, 6, [3.0, 0.0, 27.0], [0.0, 0.0, 0.0], last_frame=10, t=1.0)
        if case == "same place":  # A is a second track of B's target (its filter as uncertain as a new one's)
            a.filter.x[:3], a.filter.x[3:], a.filter.P[:3, :3] = [3.5, 0.0, 27.5], 0.0, np.eye(3) * 9.0
        mA, mB = _mask_at(K, np.array([0.0, 0.0, 33.0]), half=12), _mask_at(K, np.array([3.0, 0.0, 27.0]), half=6)
        mA &= ~mB
        a.last_mask, b.last_mask = mA, mB
        a.hits = b.hits = 2
        slam.moving[1], slam.moving[2] = [True], [case == "moving"]
        if case == "new track":
            a.filter = None
        depth = np.full((240, 320), 80.0, np.float32)
        depth[mA], depth[mB] = 32.0, 26.0
        if case == "same depth":  # the rest of the mask lies where B's part does: one target's mask
            depth[mA] = 26.5
        masks = {3: mA | mB}
        assoc = slam.tracker.associate(11, masks, np.zeros((240, 320, 2), np.float32))
        slam._split_merged(11, 1.1, assoc, masks, {3: 2}, depth)
        assert slam.split_masks == 0 and list(masks) == [3], case


def test_a_nearer_target_hiding_a_lost_track_keeps_its_pixels():
    for hider in (32.0, 18.0):  # at the tank's depth, or a vehicle in front of both
        slam = _slam()
        a, b, mA, mB, assoc, masks, cls = _merge_scene(slam, hider)
        assert slam.split_masks == 0 and list(masks) == [3] and np.array_equal(masks[3], mA | mB)
        assert b.last_frame == 10


def _grounded_slam(rng):
    """A SLAM with the shipped bodies whose map holds a field of ground points at z 0 +- 0.2 m
    round the origin, a tenth of them treetops 8-12 m up."""
    K = np.array([[400.0, 0.0, 160.0], [0.0, 400.0, 120.0], [0.0, 0.0, 1.0]])
    meta = SimpleNamespace(K=K, baseline_m=0.4, T_body_cam0=np.eye(4), raw={})
    slam = DynamicSLAM(meta, SlamConfig(imu="off", class_offsets=""))
    slam.X = [np.eye(4)]
    P = np.column_stack([rng.uniform(-30, 30, 400), rng.uniform(-30, 30, 400), rng.normal(0.0, 0.2, 400)])
    P[::10, 2] += rng.uniform(8, 12, 40)
    slam.map_pts = [P]
    return slam


@pytest.mark.parametrize(
    "z, votes, rows, aloft",
    [
        (20.0, {2: 5}, 60, 4),  # a "tank" 20 m up, 7.5 m tall at 50 m: the helicopter's body is the nearest
        (20.0, {2: 5}, 4, 5),  # 0.5 m tall: the UAV's
        (20.0, {2: 5, 5: 1}, 60, 5),  # an aircraft among its votes wins
        (3.0, {2: 5}, 60, None),  # on the ground (a rise of 3 m): its votes stand
        (20.0, {4: 5}, 60, None),  # its masks call it an aircraft already
    ],
)
def test_a_track_flying_high_above_the_ground_takes_an_aircraft_class(z, votes, rows, aloft):
    """A track whose filter stands more than airborne_height_m above the ground the static map
    shows round it, and whose masks call it a ground vehicle, takes an aircraft class; the map's
    treetops do not lift the ground."""
    from collections import Counter

    slam = _grounded_slam(np.random.default_rng(4))
    tr = _lost_track(slam, 1, 2, [3.0, -4.0, z], [0.0, 0.0, 0.0], last_frame=0, t=0.0)
    tr.votes = Counter(votes)
    mask = np.zeros((240, 320), bool)
    mask[100 : 100 + rows, 100:160] = True
    depth = np.where(mask, 50.0, 0.0).astype(np.float32)
    slam._check_aloft(tr, mask, depth)
    assert tr.aloft == aloft and tr.class_id == (aloft if aloft is not None else max(votes, key=votes.get))
    assert slam.aloft == (aloft is not None)


def test_an_aircraft_class_taken_for_flying_holds_down_to_half_the_height_and_needs_ground_to_judge():
    slam = _grounded_slam(np.random.default_rng(5))
    tr = _lost_track(slam, 1, 2, [0.0, 0.0, 20.0], [0.0, 0.0, 0.0], last_frame=0, t=0.0)
    mask = np.zeros((240, 320), bool)
    mask[100:160, 100:160] = True
    depth = np.where(mask, 50.0, 0.0).astype(np.float32)
    for z, expect in ((20.0, 4), (6.0, 4), (3.0, None), (6.0, None)):  # set above 8 m, cleared below 4 m
        tr.filter.x[2] = z
        slam._check_aloft(tr, mask, depth)
        assert tr.aloft == expect, z
    tr.filter.x[:3] = [100.0, 0.0, 20.0]  # 70 m beyond the map: no ground to judge by, nothing changes
    slam._check_aloft(tr, mask, depth)
    assert tr.aloft is None
    slam.cfg = SlamConfig(imu="off", class_offsets="", airborne_height_m=-1.0)
    with pytest.raises(ValueError, match="airborne_height_m"):
        slam.cfg.resolved()


@pytest.mark.parametrize("by_pixels, expected", [(True, 2), (False, 6)])
def test_a_tracks_class_is_voted_by_its_masks_pixels(by_pixels, expected):
    """A target coming nearer, its three smaller masks (12 to 20 px square) the segmenter calls a
    jeep, its two larger ones (28 and 32 px) a tank: voted by the pixels, 800 against 1,808, the
    near views win (vote_by_pixels); one vote a mask, the jeep's three."""
    slam = _slam(body_templates="", vote_by_pixels=by_pixels)
    K = slam.K
    P = np.array([0.0, 0.0, 30.0])
    slam.X, slam.t_ns = [], []
    for k, (half, cls) in enumerate([(6, 6), (8, 6), (10, 6), (14, 2), (16, 2)]):
        slam.X.append(np.eye(4))
        slam.t_ns.append(k * 100_000_000)
        mask = _mask_at(K, P, half=half)
        depth = np.where(mask, P[2], 0.0).astype(np.float32)
        slam._masks, slam._refined = {5: mask}, {5}
        slam._objects(k, SimpleNamespace(detections=[{"id": 5, "class_id": cls}]), np.where(mask, 5, 0), depth, None)
    (tr,) = slam.tracker.tracks.values()
    assert tr.class_id == expected and sum(tr.votes.values()) == (800 + 1808 if by_pixels else 5)
    assert list(slam.rows.all())[-1][3] == expected  # the rows carry the class too
