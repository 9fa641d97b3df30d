"""Whole-body target models (perception/slam/bodies.py) on synthetic views of a known box.

The views are ray-cast here: a camera looking down the world x axis at a box of known size, yaw
and centre, against a far background wall, optionally cut by a nearer occluder or by the image
border. The body fit must find the box's centre; the centroid of the visible points must not.
"""

import numpy as np
import pytest

from perception.slam.bodies import (
    CELL_VOXELS,
    SLEWING_CLASSES,
    BodyFit,
    BodyTemplate,
    HeadingSearch,
    fit_body,
    heading_yaws,
    learn_templates,
    load_templates,
    rot_z,
    save_templates,
    slew_direction,
)

W, H, F = 200, 150, 200.0
K = np.array([[F, 0, (W - 1) / 2], [0, F, (H - 1) / 2], [0, 0, 1]])
HALF = np.array([3.0, 1.2, 1.0])  # a truck-sized box: 6 x 2.4 x 2 m
VOXEL = 0.1


def _camera(pos=(0.0, 0.0, 2.0)) -> np.ndarray:
    """T_world_cam of a camera at pos looking along world +x (OpenCV axes: x right, y down)."""
    T = np.eye(4)
    T[:3, :3] = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    T[:3, 3] = pos
    return T


def _boxes_depth(T_wc, boxes):
    """Planar depth and the index of the nearest box hit per pixel (-1: the wall at x = 80 m)."""
    v, u = np.mgrid[0:H, 0:W].astype(float)
    rays_c = np.stack([(u - K[0, 2]) / F, (v - K[1, 2]) / F, np.ones_like(u)], -1)  # z = 1: t is planar depth
    rays_w = rays_c @ T_wc[:3, :3].T
    o = T_wc[:3, 3]
    depth = np.full((H, W), np.inf)
    which = np.full((H, W), -1)
    for i, (centre, yaw, half) in enumerate(boxes):
        Rt = rot_z(yaw)
        d = rays_w @ Rt
        ot = Rt.T @ (o - np.asarray(centre, float))
        with np.errstate(divide="ignore", invalid="ignore"):
            t1, t2 = (-half - ot) / d, (half - ot) / d
        tmin = np.nanmax(np.minimum(t1, t2), -1)
        tmax = np.nanmin(np.maximum(t1, t2), -1)
        hit = (tmax >= tmin) & (tmin > 0) & (tmin < depth)
        depth[hit], which[hit] = tmin[hit], i
    wall = (80.0 - o[0]) / rays_w[..., 0]
    depth = np.where(which >= 0, depth, wall)
    return depth, which


def _template(half=HALF) -> BodyTemplate:
    """The box's surface voxels."""
    n = np.round(2 * half / VOXEL).astype(int)
    idx = np.stack(np.meshgrid(*[np.arange(k) for k in n], indexing="ij"), -1).reshape(-1, 3)
    surface = (idx == 0).any(1) | (idx == n - 1).any(1)
    return BodyTemplate(1, VOXEL, (idx[surface] + 0.5) * VOXEL - half)


def _view(centre, yaw, occluder=None):
    T = _camera()
    boxes = [(centre, yaw, HALF)] + ([occluder] if occluder is not None else [])
    depth, which = _boxes_depth(T, boxes)
    return which == 0, depth, T


def _visible_centre(mask, depth, T):
    ys, xs = np.nonzero(mask)
    z = depth[ys, xs]
    P = np.column_stack([(xs - K[0, 2]) / F * z, (ys - K[1, 2]) / F * z, z]) @ T[:3, :3].T + T[:3, 3]
    return 0.5 * (P.min(0) + P.max(0))


CENTRE = np.array([25.0, 1.5, 1.0])
# the fit works on a grid of cells about CELL_VOXELS voxels wide (whole pixels): its resolution
CELL_M = np.ceil(F * VOXEL * CELL_VOXELS / CENTRE[0]) * CENTRE[0] / F
START = CENTRE + np.array([0.8, -0.6, 0.3])  # a centroid-like start, a metre off


@pytest.mark.parametrize("yaw", [0.0, 0.6, 1.9])
def test_fit_recovers_the_centre_with_a_known_heading(yaw):
    mask, depth, T = _view(CENTRE, yaw)
    fit = fit_body(_template(), mask, depth, K, T, START, (yaw,), iters=20)
    assert fit is not None
    assert np.linalg.norm(fit.centre - CENTRE) < 0.8 * CELL_M, fit.centre - CENTRE


@pytest.mark.parametrize("off", [(0.0, 12.0, 0.0), (0.0, -12.0, 0.0), (0.0, 0.0, 9.0)])
def test_a_body_that_never_reaches_the_mask_gives_no_fit(off):
    # a track whose prediction ran metres off (a velocity gone wrong) starts the fit beside the
    # target: the body's image then covers none of the mask, nothing pulls it, and the fit must
    # not hand its start back as a centre (it would confirm the prediction it started from)
    mask, depth, T = _view(CENTRE, 0.6)
    far = CENTRE + np.array(off)
    assert fit_body(_template(), mask, depth, K, T, far, (0.6,)) is None
    assert fit_body(_template(), mask, depth, K, T, far, heading_yaws(4)) is None
    assert fit_body(_template(), mask, depth, K, T, START, (0.6,)) is not None


def test_fit_finds_the_heading_among_hypotheses():
    yaw = 0.6
    mask, depth, T = _view(CENTRE, yaw)
    fit = fit_body(_template(), mask, depth, K, T, START, heading_yaws(8), iters=20)
    assert np.linalg.norm(fit.centre - CENTRE) < 0.8 * CELL_M, fit.centre - CENTRE
    # a box is symmetric under a half turn: the heading is found modulo pi
    assert abs(np.angle(np.exp(2j * (fit.yaw - yaw)))) < 2 * np.radians(25)


def test_heading_search_over_frames_finds_a_parked_targets_heading():
    yaw = 0.6
    search = HeadingSearch(12, per_frame=4, rounds=2)
    frames = 0
    while not search.done:
        T = _camera(pos=(0.0, -0.3 * frames, 2.0))  # the agent drives by
        depth, which = _boxes_depth(T, [(CENTRE, yaw, HALF)])
        fit = fit_body(_template(), which == 0, depth, K, T, START, (), search=search)
        assert fit is not None
        frames += 1
        assert frames < 20
    assert frames == 3 * 2 + 3  # 12 headings 4 a frame twice (6 frames), then 5 fine ones twice (3)
    # the fine stage resolves a quarter of the 30 deg spacing; a box is the same after a half turn
    assert abs(np.angle(np.exp(2j * (search.best - yaw)))) / 2 <= np.radians(7.5) + 1e-9
    last = fit_body(_template(), which == 0, depth, K, T, START, (search.best,), iters=20)
    assert np.linalg.norm(last.centre - CENTRE) < 0.8 * CELL_M


def test_an_occluded_target_is_placed_by_what_is_visible():
    # a nearer box hides the target's rear half: the visible points' centre is metres off
    occluder = (np.array([15.0, 0.0, 1.0]), 0.0, np.array([1.0, 0.8, 1.5]))
    yaw = np.pi / 2  # seen side-on: the target's length runs across the image
    mask, depth, T = _view(CENTRE, yaw, occluder)
    full, _, _ = _view(CENTRE, yaw)
    assert 0.3 < mask.sum() / full.sum() < 0.9  # really partly hidden
    vis = _visible_centre(mask, depth, T)
    fit = fit_body(_template(), mask, depth, K, T, vis, (yaw,), iters=20)
    assert np.linalg.norm(fit.centre - CENTRE) < 0.2 < np.linalg.norm(vis - CENTRE)


def test_a_target_cut_by_the_image_border_is_placed_by_what_is_visible():
    yaw = np.pi / 2
    centre = np.array([25.0, 12.0, 1.0])  # half out of the left image border
    mask, depth, T = _view(centre, yaw)
    ys, xs = np.nonzero(mask)
    assert xs.min() == 0
    vis = _visible_centre(mask, depth, T)
    fit = fit_body(_template(), mask, depth, K, T, vis, (yaw,), iters=20)
    assert np.linalg.norm(fit.centre - centre) < 0.2 < np.linalg.norm(vis - centre)


def test_holes_in_the_targets_stereo_depth_do_not_count_as_sky():
    # stereo leaves some of the mask without a disparity (depth 0): those pixels say nothing of
    # the body's depth. Taken as sky (1e4 m) they gave a cost of 712 for the scattered holes, and
    # with the top rows gone too a centre 21 m off
    yaw = 0.6
    mask, depth, T = _view(CENTRE, yaw)
    holed = depth.copy()
    ys, xs = np.nonzero(mask)
    holed[ys[::7], xs[::7]] = 0.0  # one mask pixel in 7
    full = fit_body(_template(), mask, depth, K, T, START, (yaw,), iters=20)
    scattered = fit_body(_template(), mask, holed, K, T, START, (yaw,), iters=20)
    assert scattered.cost < full.cost + 0.01
    holed[ys[(ys - ys.min()) < 4], xs[(ys - ys.min()) < 4]] = 0.0  # and the top rows
    fit = fit_body(_template(), mask, holed, K, T, START, (yaw,), iters=20)
    assert fit.cost < 0.3
    assert np.linalg.norm(fit.centre - CENTRE) < CELL_M, fit.centre - CENTRE  # within the fit's cell


def test_too_small_a_mask_gives_no_fit():
    mask, depth, T = _view(CENTRE, 0.0)
    tiny = np.zeros_like(mask)
    tiny[np.nonzero(mask)[0][0], np.nonzero(mask)[1][0]] = True
    assert fit_body(_template(), tiny, depth, K, T, START, (0.0,)) is None


def _learning_views(n=32, seed=0):
    """Views of a box with a 'gun' (a thin box on top) that points one of four ways in each view."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        yaw = rng.uniform(-np.pi, np.pi)
        centre = np.array([rng.uniform(18, 30), rng.uniform(-3, 3), 1.0])
        gun_yaw = yaw + np.pi / 2 * (i % 4)
        gun_half = np.array([1.5, 0.1, 0.1])
        gun_centre = centre + rot_z(gun_yaw) @ np.array([1.5, 0.0, 0.0]) + np.array([0, 0, HALF[2] + 0.1])
        T = _camera(pos=(0.0, 0.0, 2.0 + 2.0 * (i % 3)))
        depth, which = _boxes_depth(T, [(centre, yaw, HALF), (gun_centre, gun_yaw, gun_half)])
        Tt = np.eye(4)
        Tt[:3, :3], Tt[:3, 3] = rot_z(yaw), centre
        out.append((1, which >= 0, depth, K, T, Tt))
    return out


def test_learning_keeps_the_hull_and_sweeps_the_gun():
    views = _learning_views()
    tpls, stats = learn_templates(lambda: iter(views), VOXEL)
    t = tpls[1]
    assert stats[1]["views"] == len(views)
    # the hull: occupied voxels lie on the box's surface (within a voxel), none float above it
    inside = np.all(np.abs(t.points) <= HALF + VOXEL, axis=1)
    assert inside.mean() > 0.98
    # the gun sweeps a ring above the hull: those voxels are only sometimes occupied
    above = t.swept[:, 2] > HALF[2] + 0.05
    assert above.sum() > 20
    assert (t.points[:, 2] > HALF[2] + 0.15).sum() < 0.02 * len(t.points)
    # the left-right mirror: every voxel's mirror image is in the template too
    keys = {tuple(k) for k in np.round(t.points / VOXEL - 0.5).astype(int)}
    assert all((k[0], -k[1] - 1, k[2]) in keys for k in keys)


def test_learned_template_fits_a_new_view(tmp_path):
    tpls, _ = learn_templates(lambda: iter(_learning_views()), VOXEL)
    save_templates(tmp_path / "t.json", tpls, {"what": "test"})
    back = load_templates(tmp_path / "t.json")
    np.testing.assert_allclose(back[1].points, tpls[1].points, atol=1e-9)
    np.testing.assert_allclose(back[1].swept, tpls[1].swept, atol=1e-9)
    mask, depth, T = _view(CENTRE, 0.6)
    fit = fit_body(back[1], mask, depth, K, T, START, (0.6,), iters=20)
    assert np.linalg.norm(fit.centre - CENTRE) < 0.2


def test_missing_template_file_gives_no_templates(tmp_path):
    assert load_templates(tmp_path / "absent.json") == {}
    assert load_templates(None) == {}


# ------------------------------------------------------------------ a tank: a hull and a gun that slews
TANK = min(SLEWING_CLASSES)
GUN_Z = HALF[2] + 0.1  # the gun's axis, just above the hull's top
GUN_R = (1.0, 5.0)  # it reaches from 1 m to 5 m from the pivot (the hull's middle)


def _gun_box(centre, yaw, gun_yaw):
    """The gun as a thin box pointing gun_yaw (world) from the pivot of a hull at centre."""
    mid = 0.5 * (GUN_R[0] + GUN_R[1])
    c = np.asarray(centre, float) + rot_z(gun_yaw) @ np.array([mid, 0.0, 0.0]) + np.array([0.0, 0.0, GUN_Z])
    return (c, gun_yaw, np.array([0.5 * (GUN_R[1] - GUN_R[0]), 0.1, 0.1]))


def _tank_template() -> BodyTemplate:
    """The hull's surface voxels; the gun at rest (ahead) only swept, as learning leaves it."""
    hull = _template()
    x = np.arange(GUN_R[0], GUN_R[1], VOXEL) + VOXEL / 2
    gun = np.array([[xi, y, GUN_Z + dz] for xi in x for y in (-0.05, 0.05) for dz in (-0.05, 0.05)])
    return BodyTemplate(TANK, VOXEL, hull.points, gun)


def _tank_view(yaw, gun_rel, cam=(0.0, 0.0, 6.0)):
    T = _camera(pos=cam)
    depth, which = _boxes_depth(T, [(CENTRE, yaw, HALF), _gun_box(CENTRE, yaw, yaw + gun_rel)])
    return which >= 0, depth, T


def test_a_tanks_slewing_part_is_its_guns_overhang():
    tpl = _tank_template()
    sl = tpl.slew
    assert sl is not None
    assert abs(sl.pivot_x) < VOXEL  # the hull's middle
    assert abs(sl.z - GUN_Z) < VOXEL
    assert abs(sl.r_out - GUN_R[1]) < VOXEL
    # the envelope gets a disc at the gun's height: the gun may point anywhere round the pivot
    fan = tpl.fanned()
    ring = fan.swept[np.abs(fan.swept[:, 2] - GUN_Z) < VOXEL]
    r = np.hypot(ring[:, 0] - sl.pivot_x, ring[:, 1])
    ang = np.arctan2(ring[:, 1], ring[:, 0] - sl.pivot_x)
    outer = r > 0.8 * GUN_R[1]
    assert np.histogram(ang[outer], bins=8, range=(-np.pi, np.pi))[0].min() > 10
    assert r.max() < GUN_R[1] + VOXEL
    # other classes have none
    assert BodyTemplate(1, VOXEL, tpl.points, tpl.swept).slew is None
    assert BodyTemplate(1, VOXEL, tpl.points, tpl.swept).fanned().swept is tpl.swept


@pytest.mark.parametrize("gun_rel", [0.9, -1.4])  # well out to the side (ahead, most is over the hull)
def test_the_guns_direction_is_found_whichever_way_the_hull_is_fitted(gun_rel):
    yaw = 0.6
    mask, depth, T = _tank_view(yaw, gun_rel)
    tpl = _tank_template()
    right = slew_direction(tpl, BodyFit(CENTRE, yaw, 0.0, 0), mask, depth, K, T)
    # a hull fitted the wrong way round sits in the same place: the pivot stays put
    turned = slew_direction(tpl, BodyFit(CENTRE, yaw + np.pi, 0.0, 0), mask, depth, K, T)
    for found in (right, turned):
        assert found is not None
        assert abs(np.angle(np.exp(1j * (found[0] - (yaw + gun_rel))))) < np.radians(15), np.degrees(found[0])
    # no gun beyond the hull, no direction
    plain, pdepth, _ = _view(CENTRE, yaw)
    assert slew_direction(tpl, BodyFit(CENTRE, yaw, 0.0, 0), plain, pdepth, K, T) is None


@pytest.mark.parametrize("yaw", [0.6, 0.6 + np.pi])
def test_the_gun_tells_a_parked_tanks_front_from_its_back(yaw):
    # the hull is a box, the same after a half turn: only the gun (pointing into the front half)
    # tells the two headings apart. Both must come out right
    search = HeadingSearch(12, per_frame=4, rounds=2)
    tpl = _tank_template()
    frames = 0
    while not search.done:
        mask, depth, T = _tank_view(yaw, 0.5, cam=(0.0, -0.3 * frames, 6.0))
        fit = fit_body(tpl, mask, depth, K, T, START, (), search=search, slewing=True)
        assert fit is not None
        frames += 1
        assert frames < 20
    assert abs(np.angle(np.exp(1j * (search.best - yaw)))) <= np.radians(15), np.degrees(search.best)
    assert np.linalg.norm(fit.centre - CENTRE) < 2 * CELL_M


def test_a_heading_search_turns_round_when_the_front_points_behind():
    search = HeadingSearch(12)
    search.add(np.arange(12), np.where(np.arange(12) == 2, 0.1, 1.0))  # lowest cost at 60 deg
    assert abs(search.best - np.radians(60)) < 1e-9
    search.add_front(np.radians(60 + 150), 5.0)  # the gun points 150 deg off: behind
    assert abs(search.best - np.radians(240)) < 1e-9
    search.add_front(np.radians(60 + 30), 20.0)  # more evidence it is in front after all
    assert abs(search.best - np.radians(60)) < 1e-9


def test_the_scene_z_buffer_keeps_the_nearest_point_of_each_cell():
    """render()'s far-to-near write gives each cell its nearest point, as np.minimum.at would,
    and render_cam() of the same points in the camera frame gives the same depths, sorted by it
    or handed over in order."""
    from perception.slam.bodies import _Scene

    mask, depth, T = _view(CENTRE, 0.3)
    scene = _Scene(mask, depth, K, T, 4.0, VOXEL * CELL_VOXELS)
    rng = np.random.default_rng(7)
    P = CENTRE + rng.uniform(-3, 3, (4000, 3))  # many points to a cell
    Z = scene.render(P)
    Pc = (P - T[:3, 3]) @ T[:3, :3]
    u = K[0, 0] * Pc[:, 0] / Pc[:, 2] + K[0, 2]
    v = K[1, 1] * Pc[:, 1] / Pc[:, 2] + K[1, 2]
    ci = np.floor((u - scene.x0 + 0.5) / scene.g).astype(int)
    ri = np.floor((v - scene.y0 + 0.5) / scene.g).astype(int)
    inside = (ci >= 0) & (ci < scene.wc) & (ri >= 0) & (ri < scene.hc)
    ref = np.full(scene.hc * scene.wc, np.inf)
    np.minimum.at(ref, ri[inside] * scene.wc + ci[inside], Pc[inside, 2])
    ref = ref.reshape(scene.hc, scene.wc)
    hit = np.isfinite(ref)
    assert hit.sum() > 50
    np.testing.assert_array_equal(Z[hit], ref[hit])  # cells a point fell in: the nearest one
    np.testing.assert_allclose(scene.render_cam(Pc), Z)
    # points handed over far to near need no sort; shifted, they keep that order (as _fit_at uses)
    Ps = Pc[np.argsort(-Pc[:, 2], kind="stable")]
    np.testing.assert_array_equal(scene.render_cam(Ps, far_first=True), Z)
    shift = np.array([0.4, -0.2, 0.7])
    np.testing.assert_array_equal(scene.render_cam(Ps + shift, far_first=True), scene.render_cam(Pc + shift))

    # covered=True: just where the depth is finite, one-cell holes closed
    np.testing.assert_array_equal(scene.render_cam(Ps, far_first=True, covered=True), np.isfinite(Z))


def test_a_one_cell_hole_in_the_rendered_body_takes_its_nearest_neighbours_depth():
    from perception.slam.bodies import _Scene

    mask, depth, T = _view(CENTRE, 0.3)
    scene = _Scene(mask, depth, K, T, 4.0, VOXEL * CELL_VOXELS)
    # one point per cell centre of a 5 x 5 block, depths rising to the right, the middle one left out
    rows, cols = np.mgrid[4:9, 4:9]
    z = 30.0 + 0.1 * cols
    keep = ~((rows == 6) & (cols == 6))
    u = scene.x0 + cols * scene.g - 0.5 + scene.g / 2
    v = scene.y0 + rows * scene.g - 0.5 + scene.g / 2
    Pc = np.stack([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z], -1)[keep]
    Z = scene.render_cam(Pc)
    assert np.isfinite(Z).sum() == 25  # the hole is closed, nothing outside the block is
    assert Z[6, 6] == pytest.approx(30.0 + 0.1 * 5, abs=1e-5)  # the nearest of its 8 neighbours
    np.testing.assert_allclose(Z[4:9, 4:9][keep], z[keep], rtol=1e-12)


def test_the_nearest_cell_is_an_on_cell_about_as_near_as_the_exact_one():
    """_nearest's approximate (5x5 chamfer) distance transform: every cell gets an `on` cell at
    most 5 % farther than the nearest one, and ``at`` gives the same cells for a subset."""
    from perception.slam.bodies import _nearest

    rng = np.random.default_rng(3)
    for _ in range(50):
        on = rng.random((int(rng.integers(5, 30)), int(rng.integers(5, 30)))) < rng.uniform(0.02, 0.5)
        if not on.any():
            continue
        ny, nx = _nearest(on)
        assert on[ny, nx].all()
        cy, cx = np.mgrid[0 : on.shape[0], 0 : on.shape[1]]
        oy, ox = np.nonzero(on)
        exact = np.hypot(cy[..., None] - oy, cx[..., None] - ox).min(-1)
        assert (np.hypot(cy - ny, cx - nx) <= 1.05 * exact + 1e-9).all()
        at = rng.random(on.shape) < 0.3
        sy, sx = _nearest(on, at)
        np.testing.assert_array_equal(sy, ny[at])
        np.testing.assert_array_equal(sx, nx[at])


# a truck-like body that is not the same after a half turn: a low box and a taller cab at its front
LOW = (np.array([0.0, 0.0, 0.0]), np.array([3.0, 1.2, 0.8]))
CAB = (np.array([2.2, 0.0, 0.6]), np.array([0.8, 1.2, 1.4]))


def _cab_template() -> BodyTemplate:
    pts = []
    for c, half in (LOW, CAB):
        n = np.round(2 * half / VOXEL).astype(int)
        idx = np.stack(np.meshgrid(*[np.arange(k) for k in n], indexing="ij"), -1).reshape(-1, 3)
        surface = (idx == 0).any(1) | (idx == n - 1).any(1)
        pts.append((idx[surface] + 0.5) * VOXEL - half + c)
    return BodyTemplate(8, VOXEL, np.concatenate(pts))


def _cab_view(T, yaw):
    R = rot_z(yaw)
    depth, which = _boxes_depth(T, [(CENTRE + R @ c, yaw, half) for c, half in (LOW, CAB)])
    return which >= 0, depth


def _parked_track(class_id, template, yaw, **cfg):
    """A SLAM with only ``template`` and a track of a parked target whose heading search settled at
    ``yaw`` (it was never seen moving), for ``DynamicSLAM._body`` frame by frame."""
    from types import SimpleNamespace

    from perception.slam.objects import Track
    from perception.slam.system import DynamicSLAM, SlamConfig

    meta = SimpleNamespace(K=K, baseline_m=0.4, T_body_cam0=np.eye(4), raw={})
    slam = DynamicSLAM(meta, SlamConfig(imu="off", class_offsets="", body_templates="", **cfg))
    slam.templates = {class_id: template}
    tr = Track(1)
    tr.votes[class_id] = 5
    tr.heading = HeadingSearch(12)
    tr.heading.whole = True  # on views the image border did not cut
    tr.yaw = yaw
    return slam, tr


@pytest.mark.parametrize("turned", [True, False])
def test_a_settled_heading_turns_round_when_the_views_say_so(turned):
    """A parked target whose heading search settled the wrong way round (a half turn off) is turned
    round once the later views' fits of the half turn explain its masks better (SlamConfig
    flip_views); settled the right way, it stays."""
    yaw = 0.6
    slam, tr = _parked_track(8, _cab_template(), yaw + np.pi if turned else yaw, flip_views=4, research_growth=0)
    for k in range(8):
        T = _camera(pos=(0.0, -0.3 * k, 2.0))  # the agent drives by
        slam.X = [T]
        mask, depth = _cab_view(T, yaw)
        assert slam._body(tr, mask, depth, START, None, static=True) is not None
    assert abs(np.angle(np.exp(1j * (tr.yaw - yaw)))) < 1e-6
    assert slam.flips == (1 if turned else 0)


@pytest.mark.parametrize(
    "mirrored, reflect, min_range", [(True, True, 0), (False, True, 0), (True, False, 0), (True, True, 30)]
)
def test_a_settled_heading_mirrored_across_the_ray_is_mirrored_back_by_the_views(mirrored, reflect, min_range):
    """A heading mirrored in the vertical plane across the view's ray casts nearly the same
    silhouette, but puts the body's near end far and its centre metres along the ray. Settled so,
    the later views' fits of the mirror explain the masks better (SlamConfig flip_reflect,
    reflect_margin) and the heading takes the mirror, within the views' change of azimuth; settled
    right, it stays. Without the check, or with the body (25 m away) nearer than
    reflect_min_range_m, the mirrored heading stays."""
    yaw = 0.6
    T0 = _camera(pos=(0.0, 0.0, 2.0))
    ray = CENTRE - T0[:3, 3]
    wrong = 2 * np.arctan2(ray[1], ray[0]) + np.pi - yaw
    cfg = dict(flip_views=4, research_growth=0, flip_reflect=reflect, reflect_min_range_m=min_range)
    slam, tr = _parked_track(8, _cab_template(), wrong if mirrored else yaw, **cfg)
    for k in range(8):
        T = _camera(pos=(0.0, -0.3 * k, 2.0))  # the agent drives by
        slam.X = [T]
        mask, depth = _cab_view(T, yaw)
        assert slam._body(tr, mask, depth, START, None, static=True) is not None
    off = abs(np.angle(np.exp(1j * (tr.yaw - yaw))))
    if mirrored and not (reflect and min_range < 25):
        assert off > np.radians(60) and slam.reflected == 0
    else:
        assert off < np.radians(10), np.degrees(tr.yaw)
        assert slam.reflected == slam.flips == (1 if mirrored else 0)


@pytest.mark.parametrize("turned", [True, False])
def test_a_parked_tanks_settled_heading_turns_round_when_its_gun_points_behind(turned):
    """A tank's hull is the same after a half turn, so the heading search may settle it the wrong
    way round; its gun then keeps pointing behind in the later views, and the gun's directions
    voted since (SlamConfig.tank_front_votes) turn the heading round. Settled the right way
    round, the same views leave it."""
    yaw, gun_rel = 0.6, 0.9  # the gun well out to the side of the front
    slam, tr = _parked_track(
        TANK, _tank_template(), yaw + np.pi if turned else yaw, tank_front_votes=True, research_growth=0
    )
    for k in range(6):
        mask, depth, T = _tank_view(yaw, gun_rel, cam=(0.0, -0.3 * k, 6.0))
        slam.X = [T]
        slam._body(tr, mask, depth, START, None, static=True)
    assert abs(np.angle(np.exp(1j * (tr.yaw - yaw)))) < 1e-6, np.degrees(tr.yaw)
    assert slam.flips == (1 if turned else 0)


def test_a_mask_cut_by_the_border_screens_no_second_search():
    """A second heading search is scored on whole views only: a mask cut by the image border (its
    costs are of part of a body) leaves the search's costs as they were and starts none."""
    yaw = 0.6
    slam, tr = _parked_track(8, _cab_template(), yaw + np.pi / 2, flip_views=0, research_growth=1.5)
    T = _camera(pos=(0.0, 0.0, 2.0))
    slam.X = [T]
    mask, depth = _cab_view(T, yaw)
    tr.heading.px = int(mask.sum()) // 2  # grown enough for a second search
    cut = mask.copy()
    cut[:, :3] = False
    cut[int(np.median(np.nonzero(mask)[0])), 0] = True  # the body goes on past the left border
    assert slam._body(tr, cut, depth, START, None, static=True) is not None  # fitted on its heading
    assert tr.research is None
    slam._body(tr, mask, depth, START, None, static=True)
    assert tr.research is not None and tr.research.count.sum() > 0
    screened = tr.research.count.sum()
    slam._body(tr, cut, depth, START, None, static=True)
    assert tr.research.count.sum() == screened


@pytest.mark.parametrize("grown", [True, False, "cut views only"])
def test_a_settled_heading_is_searched_again_once_the_mask_has_grown(grown):
    """A parked target whose heading search settled a quarter turn off on small masks is searched
    again, alongside the fit that keeps the heading, once its mask has research_growth times the
    pixels the first search saw; the new search's best replaces it. While the mask has not grown
    that much, the heading stays, unless the first search saw only masks cut by the image border:
    then the first whole view starts the second search."""
    yaw = 0.6
    slam, tr = _parked_track(8, _cab_template(), yaw + np.pi / 2, flip_views=0, research_growth=1.5)
    T = _camera(pos=(0.0, 0.0, 2.0))
    px = int(_cab_view(T, yaw)[0].sum())
    tr.heading.px = px // 2 if grown is True else px  # the masks the first search screened
    tr.heading.whole = grown != "cut views only"
    errors, rebased = [], []
    for k in range(12):
        T = _camera(pos=(0.0, -0.3 * k, 2.0))  # the agent drives by
        slam.X = [T]
        mask, depth = _cab_view(T, yaw)
        c = slam._body(tr, mask, depth, START, None, static=True)
        assert c is not None
        errors.append(np.linalg.norm(c - CENTRE))
        rebased.append(tr.rebased)
        tr.rebased = False  # as _objects does once it has told the filter
    if grown:
        # within the fine screening's step (7.5 deg): the cell grid quantises the costs
        assert abs(np.angle(np.exp(1j * (tr.yaw - yaw)))) < np.radians(10), np.degrees(tr.yaw - yaw)
        assert slam.researched == 1 and tr.research is None
        # the frame the heading turned gives the new heading's centre and tells the filter to forget
        k = rebased.index(True)
        assert sum(rebased) == 1 and errors[k] < 0.5 * np.mean(errors[:k]), np.round(errors, 2)
    else:
        assert tr.yaw == yaw + np.pi / 2 and slam.researched == 0 and tr.research is None and not any(rebased)


def test_the_heading_grids_phase_is_a_config_field():
    """`heading_phase_deg` starts the circle of screened headings there (a draw for eval.draws);
    0 is the grid as before; a non-finite phase is refused."""
    from perception.slam.system import SlamConfig

    base, turned = (
        HeadingSearch(12),
        HeadingSearch(12, start=np.radians(SlamConfig(heading_phase_deg=15.0).heading_phase_deg)),
    )
    np.testing.assert_allclose(np.degrees(base.yaws), np.arange(0, 360, 30), atol=1e-9)
    np.testing.assert_allclose(np.degrees(turned.yaws), np.arange(15, 375, 30) % 360, atol=1e-9)
    with pytest.raises(ValueError, match="heading_phase_deg must be a finite angle"):
        SlamConfig(heading_phase_deg=float("inf")).resolved()


def test_the_depth_weight_scales_only_the_cost_and_not_the_fit():
    """body_depth_weight (bodies.DEPTH_WEIGHT) weighs the depth residual in a fit's cost against
    the silhouette's: the cost is silhouette + weight x depth term, and where the fit goes does
    not change with it."""
    from perception.slam.bodies import DEPTH_WEIGHT
    from perception.slam.system import SlamConfig

    mask, depth, T = _view(CENTRE, 0.6)
    depth = depth + 0.4 * (np.arange(W)[None, :] % 2)  # a depth residual the body cannot explain
    fits = {
        w: fit_body(_template(), mask, depth, K, T, START, (0.6,), iters=20, depth_weight=w) for w in (0.0, 1.0, 2.0)
    }
    np.testing.assert_array_equal(fits[0.0].centre, fits[2.0].centre)
    sil = fits[0.0].cost
    assert fits[1.0].cost > sil
    assert fits[2.0].cost == pytest.approx(sil + 2 * (fits[1.0].cost - sil), rel=1e-12)
    assert SlamConfig().body_depth_weight == DEPTH_WEIGHT
    with pytest.raises(ValueError, match="body_depth_weight must be >= 0"):
        SlamConfig(body_depth_weight=-1.0).resolved()


def test_the_inverse_depth_plane_keeps_a_plane_and_fits_one_to_a_wedge():
    from perception.slam.bodies import _inverse_depth_plane

    y, x = (v.ravel().astype(float) for v in np.mgrid[0:8, 0:9])
    z = 1.0 / (0.05 + 0.002 * x - 0.001 * y)
    np.testing.assert_allclose(_inverse_depth_plane(x, y, z), z, rtol=1e-9)
    wedge = 1.0 / (0.05 + 0.004 * np.abs(x - 4))  # a corner seen edge-on: two faces
    flat = _inverse_depth_plane(x, y, wedge)
    np.testing.assert_allclose(np.ptp(1.0 / flat), 0.0, atol=1e-12)  # symmetric about x = 4: level
    np.testing.assert_allclose(np.mean(1.0 / flat), np.mean(1.0 / wedge), rtol=1e-12)
    np.testing.assert_array_equal(_inverse_depth_plane(x[:5], y[:5], z[:5]), z[:5])  # too few for a plane


@pytest.mark.parametrize("yaw", [0.6, 2.2])
def test_a_depth_plane_is_compared_with_the_bodys_own_plane(yaw):
    """Against a mask's disparity plane, a box seen corner-on fits worse than one turned to show a
    flat face, since a face is a plane: compared with the surface itself the best of headings
    screened every 15 deg leans 11-21 deg toward the face-on view; compared through the
    surface's own plane (``planar``, SlamConfig.body_plane_depth, off by default) it is the
    nearest one. Only the cost changes, not where a fit goes."""
    from perception.slam.bodies import _plane_depth
    from perception.slam.system import SlamConfig

    mask, depth, T = _view(CENTRE, yaw)
    flat = _plane_depth(depth, {0: mask})  # what the refined object stereo measures: one disparity plane
    yaws = np.radians(np.arange(0, 180, 15))

    def best(planar):
        costs = [fit_body(_template(), mask, flat, K, T, START, (y,), iters=20, planar=planar).cost for y in yaws]
        return abs(np.angle(np.exp(2j * (yaws[int(np.argmin(costs))] - yaw)))) / 2

    assert best(True) <= np.radians(7.5) < np.radians(10) < best(False)
    a, b = (fit_body(_template(), mask, flat, K, T, START, (yaw,), iters=20, planar=p) for p in (False, True))
    np.testing.assert_array_equal(a.centre, b.centre)
    assert a.cost != b.cost
    assert not SlamConfig().body_plane_depth


FAR = np.array([70.0, 1.5, 1.0])  # a box 70 m away, where the stereo errs by metres along the ray


def _far_view(yaw, bias_m):
    """The box at FAR seen from _camera(), its depth inside the mask ``bias_m`` too deep."""
    T = _camera()
    depth, which = _boxes_depth(T, [(FAR, yaw, HALF)])
    mask = which == 0
    return mask, np.where(mask, depth + bias_m, depth), T


def test_the_shape_cost_judges_the_outline_wherever_the_depth_puts_the_body():
    """The fit puts a body where the mask's depth says; 4 m too deep, its outline is drawn too
    small for the mask and its cost grows. ``shape_cost`` tries the body along the ray for the
    best fit of its outline: the same for the true heading with either depth, and lower than for
    a heading 23 deg off. ``fit_body(..., shape=True)`` changes only the cost, not the fit."""
    from perception.slam.bodies import SHAPE_REACH_M

    yaw = 1.2
    start = FAR + np.array([0.8, -0.6, 0.3])
    costs = {}
    for bias in (0.0, 4.0):
        mask, depth, T = _far_view(yaw, bias)
        plain = fit_body(_template(), mask, depth, K, T, start, (yaw,), iters=20)
        judged = fit_body(_template(), mask, depth, K, T, start, (yaw,), iters=20, shape=True)
        np.testing.assert_array_equal(plain.centre, judged.centre)
        assert abs(plain.centre[0] - FAR[0] - bias) < 0.5  # where the depth says
        wrong = fit_body(_template(), mask, depth, K, T, start, (yaw - 0.4,), iters=20, shape=True)
        assert judged.cost < wrong.cost - 0.05
        costs[bias] = plain.cost, judged.cost
    assert costs[4.0][0] > costs[0.0][0] + 0.05
    assert costs[4.0][1] == pytest.approx(costs[0.0][1], abs=0.02)
    assert SHAPE_REACH_M >= 4.0  # the places it tries cover the bias


@pytest.mark.parametrize("class_id, far, judged", [(4, 50.0, True), (4, 80.0, False), (8, 50.0, False)])
def test_a_far_parked_aircrafts_headings_are_judged_by_their_outline(class_id, far, judged):
    """SlamConfig.heading_shape_range_m: a parked aircraft (a hovering helicopter) at least this far
    away has its heading checks (the half turn, the mirror) compare outline costs (shape_cost);
    a nearer one, or a ground target, the fit's own. The first view's costs against those with the
    option off (0)."""
    yaw = 1.2
    mask, depth, T = _far_view(yaw, 4.0)

    def first_row(far_m):
        cfg = dict(flip_views=4, research_growth=0, heading_shape_range_m=far_m)
        slam, tr = _parked_track(class_id, _template(), yaw, **cfg)
        slam.X = [T]
        centroid = FAR + np.array([4.5, -0.6, 0.3])  # the mask's points are 4 m too deep
        assert slam._body(tr, mask, depth, centroid, None, static=True) is not None
        return tr.flip[-1]

    on, off = first_row(far), first_row(0.0)
    if judged:
        assert on[0] < off[0] - 0.05
    else:
        assert on == off
