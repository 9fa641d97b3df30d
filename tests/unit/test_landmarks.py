"""A parked target's map place from all its body fits at once (objects.StaticLandmarks): the
fits' rays, turning as the agent passes, triangulate it where each fit errs by metres along its
ray (the stereo's depth, a wrong heading) but little across it."""

from __future__ import annotations

import numpy as np

from perception.slam.objects import StaticLandmarks

TRUTH = np.array([40.0, 30.0, 1.0])


def _pass_by(n=40, span_deg=20.0):
    """Cameras on a straight path past TRUTH: the rays to it turn by span_deg over the n views."""
    ang = np.radians(np.linspace(-span_deg / 2, span_deg / 2, n)) - np.pi / 2
    rays = 50.0 * np.stack([np.cos(ang), np.sin(ang), np.zeros(n)], 1)
    return rays  # camera to target


def _cov(ray, along_sigma, across_sigma=1.0):
    u = ray / np.linalg.norm(ray)
    return across_sigma**2 * np.eye(3) + (along_sigma**2 - across_sigma**2) * np.outer(u, u)


def _fits(rays, rng, bias_m, across_m=0.1, along_m=0.3):
    """Each fit bias_m beyond the target along its ray, with noise along and across."""
    out = []
    for r in rays:
        u = r / np.linalg.norm(r)
        e = rng.normal(scale=across_m, size=3)
        e -= (e @ u) * u
        out.append(TRUTH + (bias_m + rng.normal(scale=along_m)) * u + e)
    return out


def test_the_turning_rays_triangulate_a_place_each_fit_misses_along_its_ray():
    """A far target (its fits' depth noise 3 m, as the stereo's 100 m off) whose fits all lie 3 m
    too deep, seen over 30 deg of the agent's pass."""
    rng = np.random.default_rng(3)
    rays = _pass_by(span_deg=30.0)
    z = _fits(rays, rng, bias_m=3.0, along_m=3.0)
    lm = StaticLandmarks(0.15)
    for k, (zk, r) in enumerate(zip(z, rays, strict=True)):
        lm.add(7, 100 + k, zk, _cov(r, 3.0), r, yaw=0.4)
    [(rows, p)] = lm.solve()
    assert rows == list(range(100, 140))
    # the filter's weights (1 m across) keep most of the bias; the tight across weight removes it
    W = [np.linalg.inv(_cov(r, 3.0)) for r in rays]
    loose = np.linalg.solve(sum(W), sum(w @ zk for w, zk in zip(W, z, strict=True)))
    assert np.linalg.norm(loose - TRUTH) > 1.5, np.linalg.norm(loose - TRUTH)
    assert np.linalg.norm(p - TRUTH) < 0.4, np.linalg.norm(p - TRUTH)
    assert not lm.solve() and not lm.open  # emptied


def test_without_a_turn_of_the_rays_the_place_is_the_fits_own():
    """Parallel rays: nothing to triangulate, the place is the fits' along-ray mean."""
    rng = np.random.default_rng(4)
    rays = _pass_by(span_deg=0.0)
    z = _fits(rays, rng, bias_m=2.0, along_m=0.0, across_m=0.0)
    lm = StaticLandmarks(0.15)
    for k, (zk, r) in enumerate(zip(z, rays, strict=True)):
        lm.add(1, k, zk, _cov(r, 0.5), r, yaw=0.0)
    [(_, p)] = lm.solve()
    np.testing.assert_allclose(p, z[0], atol=1e-6)


def test_a_new_heading_starts_the_sums_again_and_keeps_the_rows():
    """The first views' fits placed a body turned the wrong way (3 m along their rays): once the
    heading turns, its rows all take the place of the new heading's fits."""
    rng = np.random.default_rng(5)
    rays = _pass_by(n=30)
    wrong, right = _fits(rays[:15], rng, bias_m=3.0), _fits(rays[15:], rng, bias_m=0.0)
    lm = StaticLandmarks(0.3)
    for k, (zk, r) in enumerate(zip(wrong + right, rays, strict=True)):
        lm.add(2, k, zk, _cov(r, 0.3), r, yaw=0.0 if k < 15 else np.pi)
    [(rows, p)] = lm.solve()
    assert rows == list(range(30))
    assert np.linalg.norm(p - TRUTH) < 0.3


def test_only_the_settled_headings_fits_place_it_and_every_row_takes_the_place():
    """A fit made while the heading is still searched (yaw None) and a centroid (no body fit, no
    ray) add rows but no measurement; a stretch that never settles its heading is not solved (its
    rows keep the smoother's place)."""
    rays = _pass_by(n=6)
    lm = StaticLandmarks(0.1)
    lm.add(3, 0, TRUTH + 5.0, _cov(rays[0], 0.5), rays[0], yaw=None)  # searched
    lm.add(3, 1, TRUTH + 1.0, None, None, yaw=0.3)  # a centroid
    for k in range(2, 6):
        lm.add(3, k, TRUTH, _cov(rays[k], 0.5), rays[k], yaw=1.0)
    lm.add(4, 6, TRUTH + 2.0, _cov(rays[0], 0.5), rays[0], yaw=None)
    lm.add(4, 7, TRUTH + 2.0, None, None, yaw=None)
    [(rows, p)] = lm.solve()
    assert rows == list(range(6))
    np.testing.assert_allclose(p, TRUTH, atol=1e-9)


def test_a_stretch_ends_when_the_target_moves_and_a_short_one_keeps_its_smoothed_rows():
    rays = _pass_by(n=8)
    lm = StaticLandmarks(0.3, min_fits=3)
    for k in range(5):
        lm.add(5, k, TRUTH, _cov(rays[k], 0.5), rays[k], yaw=0.0)
    lm.close(5)  # it moves
    for k in range(5, 7):  # parked again, two views only
        lm.add(5, k, TRUTH + 1.0, _cov(rays[k], 0.5), rays[k], yaw=0.0)
    lm.add(6, 7, TRUTH, _cov(rays[7], 0.5), rays[7], yaw=0.0)
    lm.drop(6)  # a young track started again: its stretch was of another target
    out = lm.solve()
    assert [rows for rows, _ in out] == [[0, 1, 2, 3, 4]]
    np.testing.assert_allclose(out[0][1], TRUTH, atol=1e-9)


def test_the_landmarks_turn_with_the_world():
    rng = np.random.default_rng(6)
    rays = _pass_by(n=20)
    z = _fits(rays, rng, bias_m=1.0)
    c, s = np.cos(0.7), np.sin(0.7)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    a, b = StaticLandmarks(0.2), StaticLandmarks(0.2)
    for k in range(20):
        if k == 10:
            a.transform(R)  # the world turned half-way: later views come in the new frame
        zk, r = (R @ z[k], R @ rays[k]) if k >= 10 else (z[k], rays[k])
        a.add(1, k, zk, _cov(r, 0.5), r, yaw=0.0)
        b.add(1, k, R @ z[k], _cov(R @ rays[k], 0.5), R @ rays[k], yaw=0.0)
    np.testing.assert_allclose(a.solve()[0][1], b.solve()[0][1], atol=1e-9)


def test_the_map_rows_of_a_parked_stretch_take_the_landmarks_place(tmp_path):
    """DynamicSLAM.write gives every row of a solved stretch the landmark's place and no velocity;
    ``landmark_across_sigma_m=0`` leaves the rows as the smoother wrote them."""
    from types import SimpleNamespace

    from perception.slam.objects import Track
    from perception.slam.system import DynamicSLAM, SlamConfig
    from sim import format as fmt

    rays = _pass_by(n=5)
    K = np.array([[400.0, 0.0, 160.0], [0.0, 400.0, 120.0], [0.0, 0.0, 1.0]])
    meta = SimpleNamespace(K=K, baseline_m=0.4, T_body_cam0=np.eye(4), raw={})
    places = {}
    for across in (0.3, 0.0):
        slam = DynamicSLAM(meta, SlamConfig(imu="off", class_offsets="", landmark_across_sigma_m=across))
        slam.X, slam.t_ns = [np.eye(4)] * 5, list(range(5))
        tr = Track(1)
        tr.votes[8] += 5
        tr.hits = 5
        slam.tracker.tracks[1] = tr
        for k in range(5):
            slam.rows.append([k, k, 1, 8, *(TRUTH + 2.0), 0.1, 0.0, 0.0, 0])
            if slam.landmarks is not None:
                slam.landmarks.add(1, k, TRUTH, _cov(rays[k], 0.5), rays[k], yaw=0.0)
        slam.write(tmp_path / str(across), {"frames": 5, "lost": [], "fps": 1.0, "seconds": 1.0}, {})
        t = fmt.Run(tmp_path / str(across)).targets()
        places[across] = np.stack([t["x"], t["y"], t["z"], t["vx"]], 1)
    np.testing.assert_allclose(places[0.3], np.broadcast_to([*TRUTH, 0.0], (5, 4)), atol=1e-6)
    np.testing.assert_allclose(places[0.0], np.broadcast_to([*(TRUTH + 2.0), 0.1], (5, 4)), atol=1e-6)
