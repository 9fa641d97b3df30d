"""A generated sequence against the truth the simulator knows (needs offscreen OpenGL)."""

from __future__ import annotations

import contextlib
import io
import json

import cv2
import numpy as np
import pytest

from sim import config
from sim import format as fmt
from sim.geometry import R_MJCAM_CV, inv_T, make_T
from tests.integration.conftest import N_FRAMES

pytestmark = pytest.mark.gl


def _gray(rgb):
    return cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.float32)


def _reproject(seq, i, T_motion_world=None):
    """Flow of cam0 pixels from stored depth and poses (independent of sim.groundtruth)."""
    K = seq.meta.K
    depth = seq.depth_m(i).astype(np.float64)
    T = seq.T_world_cam0
    v, u = np.nonzero(depth > 0)
    z = depth[v, u]
    P = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z, np.ones_like(z)])
    M = np.eye(4) if T_motion_world is None else T_motion_world
    P1 = inv_T(T[i + 1]) @ M @ T[i] @ P
    u1 = K[0, 0] * P1[0] / P1[2] + K[0, 2]
    v1 = K[1, 1] * P1[1] / P1[2] + K[1, 2]
    return u, v, u1 - u, v1 - v


def test_layout_complete(seq):
    assert seq.n == N_FRAMES
    assert len(list((seq.root / "cam0/flow").glob("*.flo"))) == N_FRAMES - 1
    meta = seq.meta.raw
    assert meta["image_size"] == [640, 480]
    K = seq.meta.K
    assert K[0, 2] == pytest.approx((640 - 1) / 2) and K[1, 2] == pytest.approx((480 - 1) / 2)
    # the resolved config in meta.json is valid and resolves to itself
    assert config.resolve(meta["scenario"]).to_dict() == meta["scenario"]


def test_flow_photometric_warp(seq):
    ratios = []
    for i in range(0, seq.n - 1, 3):
        I0, I1 = _gray(seq.rgb(i)), _gray(seq.rgb(i + 1))
        flow, valid = seq.flow(i), seq.flow_valid(i)
        h, w = I0.shape
        gx, gy = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
        warped = cv2.remap(I1, gx + flow[..., 0], gy + flow[..., 1], cv2.INTER_LINEAR)
        ratios.append(np.abs(warped - I0)[valid].mean() / np.abs(I1 - I0)[valid].mean())
        assert valid.mean() > 0.3
    assert np.median(ratios) < 0.25, ratios


def test_flow_equals_reprojection_on_static_world(seq):
    for i in range(0, seq.n - 1, 4):
        u, v, fu, fv = _reproject(seq, i)
        flow, valid, inst = seq.flow(i), seq.flow_valid(i), seq.instance(i)
        sel = valid[v, u] & (inst[v, u] == 0)
        assert sel.sum() > 10_000
        err = np.hypot(flow[v, u, 0] - fu, flow[v, u, 1] - fv)[sel]
        assert err.max() < 1e-3, (i, err.max())


def test_flow_follows_moving_targets(seq):
    obj = seq.objects()
    checked = 0
    for k in np.flatnonzero(obj["moving"] == 1):
        i, tid = int(obj["frame"][k]), int(obj["instance_id"][k])
        if i >= seq.n - 1:
            continue
        k1 = np.flatnonzero((obj["frame"] == i + 1) & (obj["instance_id"] == tid))[0]
        M = fmt.objects_rows_pose(obj, k1) @ inv_T(fmt.objects_rows_pose(obj, k))
        u, v, fu, fv = _reproject(seq, i, M)
        flow, valid, inst = seq.flow(i), seq.flow_valid(i), seq.instance(i)
        sel = valid[v, u] & (inst[v, u] == tid)
        if sel.sum() < 50:
            continue
        err = np.hypot(flow[v, u, 0] - fu, flow[v, u, 1] - fv)[sel]
        assert err.max() < 1e-3, (i, tid, err.max())
        # and it is not the camera-only flow: the target's own motion shows
        _, _, su, sv = _reproject(seq, i)
        assert np.median(np.hypot(flow[v, u, 0] - su, flow[v, u, 1] - sv)[sel]) > 0.05
        checked += 1
    assert checked >= 3


def test_stereo_disparity_maps_left_onto_right(seq):
    K, b = seq.meta.K, seq.meta.baseline_m
    for i in (0, seq.n // 2):
        L, R = _gray(seq.rgb(i, 0)), _gray(seq.rgb(i, 1))
        d = seq.depth_m(i)
        m = d > 0
        disp = np.where(m, K[0, 0] * b / np.maximum(d, 1e-6), 0).astype(np.float32)
        h, w = L.shape
        gx, gy = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
        Rw = cv2.remap(R, gx - disp, gy, cv2.INTER_LINEAR)
        m &= (gx - disp) > 1
        assert np.median(np.abs(Rw - L)[m]) < 0.3 * np.median(np.abs(R - L)[m])


def test_coco_matches_instance_images(seq):
    from pycocotools.coco import COCO

    with contextlib.redirect_stdout(io.StringIO()):
        coco = COCO(str(seq.root / "annotations/coco.json"))
    class_of = seq.meta.class_of
    big = 0
    for i in range(seq.n):
        inst = seq.instance(i)
        anns = coco.loadAnns(coco.getAnnIds(imgIds=[i]))
        ids, counts = np.unique(inst[inst > 0], return_counts=True)
        want = {int(j) for j, c in zip(ids, counts, strict=True) if c >= 100}
        assert {a["instance_id"] for a in anns} == want
        for a in anns:
            assert a["iscrowd"] == 0 and a["category_id"] == class_of[a["instance_id"]]
            gt = inst == a["instance_id"]
            m = coco.annToMask(a) > 0
            iou = (m & gt).sum() / (m | gt).sum()
            if gt.sum() >= 1000:
                big += 1
                assert iou > 0.95, (i, a["instance_id"], iou)
            ys, xs = np.nonzero(gt)
            assert a["bbox"] == [xs.min(), ys.min(), xs.max() - xs.min() + 1, ys.max() - ys.min() + 1]
            assert a["area"] == gt.sum()
    assert big > 0


def test_objects_rows_every_target_every_frame(seq):
    obj = seq.objects()
    n_targets = len(seq.meta.instances)
    assert len(obj["frame"]) == seq.n * n_targets
    for i in (0, seq.n - 1):
        inst = seq.instance(i)
        rows = np.flatnonzero(obj["frame"] == i)
        assert sorted(obj["instance_id"][rows]) == list(range(1, n_targets + 1))
        for k in rows:
            assert obj["pixels"][k] == int((inst == obj["instance_id"][k]).sum())
            assert obj["t_ns"][k] == seq.t_ns[i]
    speed = np.linalg.norm(np.stack([obj["vx"], obj["vy"], obj["vz"]], 1), axis=1)
    assert np.all(speed[obj["moving"] == 0] == 0) and np.all(speed[obj["moving"] == 1] > 0.05)


def test_sky_and_range_have_zero_depth(seq):
    for i in (0, seq.n - 1):
        d = seq.depth_m(i)
        inst = seq.instance(i)
        top = d[:20]  # the sky band of a level ground camera
        assert (top == 0).mean() > 0.5
        assert d.max() <= seq.meta.raw["max_range_m"] + 0.01
        assert np.all(d[inst > 0] > 0)


def test_geometry_matches_mujoco(seq):
    """Camera poses, intrinsics and planar depth against MuJoCo's own cameras and ray casts."""
    from sim.generate import generate  # noqa: F401 - same code path as the sequence
    from sim.mjcf import compile_world
    from sim.render import SceneRenderer, import_mujoco
    from sim.world import build_world

    mujoco = import_mujoco()
    meta = seq.meta.raw
    world = build_world(config.resolve(meta["scenario"]), meta["seed"])
    comp = compile_world(world)
    data = mujoco.MjData(comp.model)
    snap = world.sample()
    i = seq.n // 2
    comp.pose(data, snap, i)
    T_wc = seq.T_world_cam0[i]
    cam0 = comp.cam_ids[0]
    T_mj = make_T(data.cam_xmat[cam0].reshape(3, 3) @ R_MJCAM_CV, data.cam_xpos[cam0])
    np.testing.assert_allclose(T_mj, T_wc, atol=1e-6)
    T_mj1 = make_T(data.cam_xmat[comp.cam_ids[1]].reshape(3, 3) @ R_MJCAM_CV, data.cam_xpos[comp.cam_ids[1]])
    rel = inv_T(T_wc) @ T_mj1
    np.testing.assert_allclose(rel, make_T(np.eye(3), [seq.meta.baseline_m, 0, 0]), atol=1e-9)
    # rays through pixel centres with our K hit the surfaces at the rendered planar depth
    with SceneRenderer(comp.model, 640, 480, multisample=False) as r:
        _, depth = r.geom_ids_depth(data, cam0)
    K = seq.meta.K
    rng = np.random.default_rng(0)
    errs = []
    for u, v in zip(rng.integers(0, 640, 400), rng.integers(240, 480, 400), strict=True):
        d_cam = np.array([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], 1.0])
        d_w = T_wc[:3, :3] @ d_cam
        geomid = np.array([-1], np.int32)
        dist = mujoco.mj_ray(comp.model, data, T_wc[:3, 3], d_w / np.linalg.norm(d_w), None, 1, -1, geomid)
        if dist < 0 or not np.isfinite(depth[v, u]):
            continue
        z = dist / np.linalg.norm(d_w)  # planar depth of the hit
        # skip depth discontinuities, where a sub-pixel shift changes the surface
        patch = depth[max(v - 1, 0) : v + 2, max(u - 1, 0) : u + 2]
        if np.ptp(patch) > 0.05 * z:
            continue
        errs.append(abs(z - depth[v, u]) / z)
    assert len(errs) > 200
    # exact: median ~2e-7; a half-pixel error in the principal point gives ~3e-3
    assert np.median(errs) < 2e-5 and np.percentile(errs, 95) < 2e-4, (np.median(errs), np.percentile(errs, 95))


def test_same_seed_same_bytes(tmp_path):
    from sim.generate import generate

    cfg = config.load("default", {"frames": 4, "camera": {"width": 160, "height": 120}})
    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    generate(cfg, a, progress=False)
    generate(cfg, b, progress=False)
    generate(cfg, c, seed=cfg.seed + 1, progress=False)
    files = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(b) for p in b.rglob("*") if p.is_file())
    for f in files:
        assert (a / f).read_bytes() == (b / f).read_bytes(), f
    assert (a / "cam0/rgb/000000.png").read_bytes() != (c / "cam0/rgb/000000.png").read_bytes()
    assert json.loads((c / "meta.json").read_text())["seed"] == cfg.seed + 1


def test_preview_writes_sheet_and_video(seq_dir):
    from sim.preview import preview

    sheet, video = preview(seq_dir, rows=3)
    img = cv2.imread(str(sheet))
    assert img is not None and img.shape[0] > 100
    assert video.stat().st_size > 10_000
    cap = cv2.VideoCapture(str(video))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == N_FRAMES
    cap.release()


def test_supersampled_rgb_is_the_box_average_of_the_larger_render():
    from sim.mjcf import compile_world
    from sim.render import RenderError, SceneRenderer, import_mujoco
    from sim.world import build_world

    mujoco = import_mujoco()
    cfg = config.load("default", {"frames": 2, "camera": {"width": 160, "height": 120}, "render": {"supersample": 2}})
    comp = compile_world(build_world(cfg, 0))
    assert comp.model.vis.global_.offwidth >= 320 and comp.model.vis.global_.offheight >= 240
    data = mujoco.MjData(comp.model)
    comp.pose(data, build_world(cfg, 0).sample(), 0)
    cam = comp.cam_ids[0]
    with SceneRenderer(comp.model, 160, 120, supersample=2) as r2, SceneRenderer(comp.model, 320, 240) as big:
        small = r2.rgb(data, cam)
        full = big.rgb(data, cam).astype(np.int64)
        with pytest.raises(RenderError, match="without supersampling"):
            r2.geom_ids_depth(data, cam)
    assert small.shape == (120, 160, 3) and small.dtype == np.uint8
    want = (full.reshape(120, 2, 160, 2, 3).sum((1, 3)) + 2) // 4
    np.testing.assert_array_equal(small, want)
    assert np.abs(np.diff(small.astype(int), axis=1)).mean() > 1.0  # a real image, not a flat one
    with pytest.raises(config.ConfigError, match="render.supersample"):
        config.load("default", {"camera": {"width": 1280}, "render": {"supersample": 4}})
