"""SLAM end to end on generated sequences: ATE bounds, baselines, a lost-tracking case that recovers."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from eval.evaluate import evaluate
from perception.slam.system import SlamConfig, run_slam
from sim import config
from sim import format as fmt
from sim.cli import main

pytestmark = pytest.mark.gl


@pytest.fixture(scope="module")
def long_seq(tmp_path_factory):
    from sim.generate import generate

    out = tmp_path_factory.mktemp("slam") / "default24"
    generate(config.load("default", {"frames": 24}), out, progress=False)
    return out


def test_full_slam_with_gt_priors(seq_dir, tmp_path):
    r = run_slam(seq_dir, tmp_path / "run", "gt", SlamConfig(), progress=False)
    assert r["frames"] == 14 and r["frames_lost"] == 0
    e = evaluate(seq_dir, tmp_path / "run")
    assert e["agent"]["ate_rmse_m"] < 0.1  # measured ~0.01 m
    assert e["targets"]["moving_accuracy"] > 0.8 and e["targets"]["idf1"] > 0.6
    for f in ("trajectory.tum", "targets.csv", "map.ply", "run.json"):
        assert (tmp_path / "run" / f).exists()
    assert (tmp_path / "run" / "map.ply").read_text().startswith("ply\n")


def test_static_baseline_runs_without_priors(seq_dir, tmp_path, capsys):
    assert main(["slam", "--seq", str(seq_dir), "--out", str(tmp_path / "s"), "--mode", "static", "--quiet"]) == 0
    e = evaluate(seq_dir, tmp_path / "s")
    assert e["agent"]["ate_rmse_m"] < 1.0 and e["targets"]["rmse_m"] is None
    assert main(["slam", "--seq", str(seq_dir), "--out", str(tmp_path / "s"), "--mode", "static"]) == 2
    assert "--overwrite" in capsys.readouterr().err


def test_bias_calibration_measures_the_visual_rotations_against_their_sigma(long_seq, tmp_path, capsys):
    """eval.bias_calibration: every frame the bias filter observed is scored against the truth
    (its errors are real rotations of a fraction of a mrad, their ratio to the filter's sigma
    positive and finite); without the loose filter there is nothing to calibrate."""
    from eval.bias_calibration import main as calibrate
    from eval.bias_calibration import measure

    r = measure(long_seq)
    assert r["frames"] >= 20
    assert all(0 < v < 5 for v in r["error_rms_mrad"]) and all(0 < v < 50 for v in r["z_rms"])
    with pytest.raises(ValueError, match="loose mode"):
        measure(long_seq, cfg=SlamConfig(imu="off"))
    assert calibrate([str(long_seq), "--json", str(tmp_path / "cal.json")]) == 0
    assert "gyro_bias_rot_scale" in capsys.readouterr().out
    assert json.loads((tmp_path / "cal.json").read_text())["suggested_scale"] > 0


def test_slam_cli_sets_any_config_field_and_names_a_wrong_one(seq_dir, tmp_path, capsys):
    """`bfm slam --set KEY=VALUE ...` reaches every SlamConfig field (run.json's config shows
    it); a field that does not exist or a value the config refuses stops it before anything is
    written, naming the field."""
    out = tmp_path / "set"
    argv = ["slam", "--seq", str(seq_dir), "--out", str(out), "--quiet"]
    assert main([*argv, "--set", "research_growth=0", "gyro_bias_rot_scale=2.5"]) == 0
    config = json.loads((out / "run.json").read_text())["config"]
    assert config["research_growth"] == 0 and config["gyro_bias_rot_scale"] == 2.5
    bad = tmp_path / "bad"
    assert main(["slam", "--seq", str(seq_dir), "--out", str(bad), "--set", "reserch_growth=2"]) == 2
    assert "reserch_growth: not a SlamConfig field" in capsys.readouterr().err
    assert main(["slam", "--seq", str(seq_dir), "--out", str(bad), "--set", "research_growth=-1"]) == 2
    assert "research_growth must be >= 0" in capsys.readouterr().err
    assert not bad.exists()


def test_lost_frames_are_reported_and_tracking_recovers(long_seq, tmp_path):
    blind = tmp_path / "blind"
    shutil.copytree(long_seq, blind)
    for i in (14, 15, 16):  # three black frames after the IMU is initialised
        for cam in (0, 1):
            p = blind / f"cam{cam}/rgb/{i:06d}.png"
            fmt.write_png(p, np.zeros_like(fmt.read_png(p)))
    r = run_slam(blind, tmp_path / "run", "gt", SlamConfig(), progress=False)
    # frame 14 is still tracked (points of frame 13 carried by the flow); frames 15-17 have no
    # features to carry, the IMU carries the pose; from frame 18 on vision tracks again
    assert set(r["lost"]) == {15, 16, 17}
    e = evaluate(long_seq, tmp_path / "run")
    assert e["agent"]["frames_lost"] == len(r["lost"])
    assert e["agent"]["ate_rmse_m"] < 0.5
    assert r["imu_initialised"]


def test_slam_refuses_a_sequence_without_the_right_images(tmp_path, capsys):
    from sim.generate import generate

    generate(config.load("default", {"frames": 3, "camera": {"width": 160, "height": 120}}), tmp_path / "seg",
             progress=False, modalities="seg")  # fmt: skip
    assert main(["slam", "--seq", str(tmp_path / "seg"), "--out", str(tmp_path / "r")]) == 2
    assert "right images" in capsys.readouterr().err


def test_sliding_window_backend_runs_and_stays_accurate(seq_dir, tmp_path):
    r = run_slam(seq_dir, tmp_path / "w", "gt", SlamConfig(backend="window"), progress=False)
    assert r["frames_lost"] == 0 and "backend" in r["timing"]["per_stage_ms"]
    assert evaluate(seq_dir, tmp_path / "w")["agent"]["ate_rmse_m"] < 0.15


def test_live_feed_while_slam_runs(seq_dir, tmp_path):
    import json
    import socket
    import threading
    import time

    from perception.feed import FeedServer
    from perception.priors import GTPriors
    from perception.slam.system import DynamicSLAM

    seq = fmt.Sequence(seq_dir)
    srv = FeedServer("127.0.0.1:0")
    sub = socket.create_connection(srv.address, timeout=10)
    while srv.subscribers < 1:
        time.sleep(0.01)
    lines = []

    def reader():
        buf = b""
        while buf.count(b"\n") < seq.n:
            chunk = sub.recv(65536)
            if not chunk:
                break
            buf += chunk
        lines.extend(json.loads(x) for x in buf.split(b"\n") if x)

    t = threading.Thread(target=reader)
    t.start()
    DynamicSLAM(seq.meta, SlamConfig(), srv, imu=seq.imu()).run(seq, GTPriors(seq), progress=False)
    t.join(20)
    srv.close()
    assert [m["frame"] for m in lines] == list(range(seq.n))
    assert any(m["targets"] for m in lines) and all(len(m["agent"]["position"]) == 3 for m in lines)


def test_tight_imu_mode_puts_imu_factors_in_the_window(long_seq, tmp_path):
    r = run_slam(long_seq, tmp_path / "t", "gt", SlamConfig(imu="tight"), progress=False)
    assert r["config"]["backend"] == "window" and r["imu_initialised"]
    assert r["imu_window_optimisations"] >= 10 and r["frames_lost"] == 0
    assert evaluate(long_seq, tmp_path / "t")["agent"]["ate_rmse_m"] < 0.1


def test_window_with_object_terms_estimates_target_motion(long_seq):
    from perception.priors import GTPriors
    from perception.slam.system import DynamicSLAM

    seq = fmt.Sequence(long_seq)
    slam = DynamicSLAM(seq.meta, SlamConfig(backend="window", object_motion=True), imu=seq.imu())
    r = slam.run(seq, GTPriors(seq), progress=False)
    assert r["frames"] == 24 and not r["lost"]
    assert any(f.dyn for f in slam.window.frames)  # moving targets' points reached the window
    motions = slam.window.object_motions
    assert motions, "no object motion was estimated"
    obj = seq.objects()
    for H in motions.values():  # a ground vehicle's motion per frame: small rotation, metres
        assert np.degrees(np.arccos(np.clip((np.trace(H[:3, :3]) - 1) / 2, -1, 1))) < 10
    speeds = [np.linalg.norm(t.filter.velocity) for t in slam.tracker.tracks.values() if t.filter is not None]
    assert max(speeds) < 2 * float(np.hypot(obj["vx"], obj["vy"]).max()) + 1.0


def test_an_oracle_gives_the_targets_their_true_depth_and_parked_heading_and_is_named_in_the_run(seq_dir, tmp_path):
    from perception.priors import OraclePriors
    from perception.slam.system import DynamicSLAM
    from sim.geometry import quat_to_rot

    seq = fmt.Sequence(seq_dir)
    obj = seq.objects()
    i = int(obj["frame"][np.argmax(obj["pixels"])])  # the frame of the largest target
    slam = DynamicSLAM(seq.meta, SlamConfig().resolved())
    truth = seq.depth_m(i)
    pri = OraclePriors(seq, "target-depth+parked-heading").get(i)
    f = slam.prepare(seq.rgb(i, 0), seq.rgb(i, 1), pri)
    rows = {int(obj["instance_id"][k]): k for k in np.flatnonzero(obj["frame"] == i)}
    parked = [d for d in pri.detections if not obj["moving"][rows[d["id"]]]]
    assert parked and len(parked) < len(pri.detections)  # the sequence has both kinds
    for d in pri.detections:  # a parked target's true orientation, in the camera
        k = rows[d["id"]]
        assert ("oracle_R_cam_obj" in d) == (not obj["moving"][k])
        if "oracle_R_cam_obj" in d:
            R_wo = seq.T_world_cam0[i][:3, :3] @ np.asarray(d["oracle_R_cam_obj"])
            q = np.array([obj["qw"][k], obj["qx"][k], obj["qy"][k], obj["qz"][k]])
            np.testing.assert_allclose(R_wo, quat_to_rot(q), atol=1e-9)
    inside = (pri.instance > 0) & (truth > 0)
    assert inside.sum() > 100 and f.refined == set(f.masks)
    np.testing.assert_allclose(f.object_depth[inside], truth[inside], rtol=1e-6)
    np.testing.assert_array_equal(f.object_depth[~inside], f.depth[~inside])  # the rest keeps SGM's
    assert np.abs(f.depth[inside] - truth[inside]).max() > 0.01  # which is not the truth
    r = run_slam(seq_dir, tmp_path / "o", "oracle:target-depth", SlamConfig(), progress=False)
    assert r["frames"] == seq.n
    assert json.loads((tmp_path / "o" / "run.json").read_text())["priors"] == "oracle:target-depth"
    with pytest.raises(ValueError, match="one of target-depth, parked-heading"):
        run_slam(seq_dir, tmp_path / "x", "oracle:depth", SlamConfig(), progress=False)


def test_object_stereo_beats_sgm_inside_gt_masks(seq_dir):
    from perception.stereo.refine import measure

    r = measure(str(seq_dir), frame_step=2)
    assert r["masks"] >= 5
    assert r["refined"]["disparity_median_abs_px"] < 0.7 * r["sgm"]["disparity_median_abs_px"]


def test_shape_offsets_learn_and_score_on_a_generated_sequence(seq_dir, tmp_path):
    from perception.slam.shapes import evaluate_centres, learn_offsets, load_offsets

    classes = learn_offsets([seq_dir], frame_step=2, min_pixels=100, progress=False, depth="stereo")
    assert classes and all(len(v["azimuth_offsets_m"]) == 8 and len(v["view_offset_m"]) == 3 for v in classes.values())
    path = tmp_path / "offsets.json"
    path.write_text(__import__("json").dumps({"classes": classes}))
    with_offsets = evaluate_centres([seq_dir], load_offsets(path), depth="stereo", heading="moving", frame_step=2)
    without = evaluate_centres([seq_dir], {}, depth="stereo", heading="moving", frame_step=2)
    assert with_offsets["views"] == without["views"] > 0
    assert with_offsets["rmse_m"] < 0.7 * without["rmse_m"]  # measured 0.69 vs 1.38 m


def test_body_templates_learn_and_fit_on_a_generated_sequence(seq_dir, tmp_path):
    from perception.slam.bodies import _views, evaluate_fits, learn_templates, load_templates, save_templates
    from perception.slam.shapes import load_offsets

    tpls, stats = learn_templates(lambda: _views([seq_dir], 2, 100, False))
    assert tpls and all(s["voxels"] > 100 for s in stats.values())
    save_templates(tmp_path / "t.json", tpls, {"what": "test"})
    r = evaluate_fits([seq_dir], load_templates(tmp_path / "t.json"), load_offsets(), depth="gt", frame_step=2)
    assert r["views"] > 0
    assert r["body_rmse_m"] < 0.6 * r["centroid_rmse_m"]  # measured 0.37 vs 1.33 m (33 views)


def test_read_ahead_thread_gives_the_same_run(seq_dir):
    """run()'s reader and prepare threads change when the work is done, not what it gives: the
    poses and the target rows are the same bytes with and without them."""
    from perception.slam.system import DynamicSLAM, open_priors

    seq = fmt.Sequence(seq_dir)
    runs = []
    for read_ahead in (2, 1, 0):
        src = open_priors(seq, "gt")
        slam = DynamicSLAM(seq.meta, SlamConfig(), imu=seq.imu())
        r = slam.run(seq, src, progress=False, read_ahead=read_ahead)
        src.close()
        assert r["frames"] == seq.n
        runs.append((np.array(slam.X), [list(row) for row in slam.rows.all()]))
        assert ("wait" in slam.timing) == (read_ahead > 0)
    for other in runs[1:]:
        np.testing.assert_array_equal(runs[0][0], other[0])
        assert runs[0][1] == other[1] and len(other[1]) > 0


def test_the_heading_search_starts_its_circle_at_the_configured_phase(seq_dir, monkeypatch):
    """SlamConfig.heading_phase_deg reaches the heading searches of the targets never seen
    moving (eval.draws draws it)."""
    from perception.slam import system
    from perception.slam.system import DynamicSLAM, open_priors

    starts = []

    class Recording(system.HeadingSearch):
        def __init__(self, n, *args, start=0.0, **kw):
            starts.append(start)
            super().__init__(n, *args, start=start, **kw)

    monkeypatch.setattr(system, "HeadingSearch", Recording)
    seq = fmt.Sequence(seq_dir)
    src = open_priors(seq, "gt")
    DynamicSLAM(
        seq.meta, SlamConfig(heading_phase_deg=15.0, research_growth=0, research_growth_tank=0), imu=seq.imu()
    ).run(seq, src, progress=False, read_ahead=0)
    src.close()
    assert starts and all(s == pytest.approx(np.radians(15.0)) for s in starts)


def test_loose_mode_estimates_the_gyro_bias_from_the_visual_rotations(long_seq, tmp_path):
    """The simulated gyro carries a bias of a few mrad/s (gt/imu_bias.csv); loose mode's
    estimate from the visual rotations (on by default) comes within half of it over 24 frames
    (zero is 100 % off), and with the estimator off (`bfm slam --no-gyro-bias`) there is none."""
    gt = np.genfromtxt(long_seq / "gt/imu_bias.csv", delimiter=",", names=True)
    b_true = np.array([gt["bgx"][-1], gt["bgy"][-1], gt["bgz"][-1]])
    assert SlamConfig().gyro_bias
    r = run_slam(long_seq, tmp_path / "on", "gt", SlamConfig(), progress=False)
    b = np.array(r["gyro_bias_rad_s"])
    assert np.linalg.norm(b - b_true) < np.linalg.norm(b_true) / 2, (b, b_true)  # measured: 0.34 of it
    off = tmp_path / "off"
    assert main(["slam", "--seq", str(long_seq), "--out", str(off), "--priors", "gt", "--no-gyro-bias", "--quiet"]) == 0
    meta = json.loads((off / "run.json").read_text())
    assert meta["config"]["gyro_bias"] is False and meta["gyro_bias_rad_s"] is None


def test_slam_bench_on_a_short_run_writes_strict_json_and_says_its_memory_growth_is_unknown(seq_dir, tmp_path, capsys):
    import os

    from eval.bench import content_hash
    from eval.slam_bench import main as bench_main
    from tests.integration.conftest import N_FRAMES

    cfg = config.load("default", {"frames": N_FRAMES})
    cache = tmp_path / "cache"
    cache.mkdir()
    os.symlink(seq_dir, cache / f"{cfg.name}-s{cfg.seed}-{content_hash(cfg, cfg.seed)}")  # the shared sequence
    argv = ["--scenario", "default", "--frames", str(N_FRAMES), "--limit", "4", "--cache", str(cache)]
    assert bench_main([*argv, "--out", str(tmp_path / "o"), "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "4 frames at" in out and "growth n/a (too few memory samples" in out
    text = (tmp_path / "o" / "slam_bench.json").read_text()
    r = json.loads(text, parse_constant=lambda c: pytest.fail(f"slam_bench.json holds {c}"))
    assert r["rss_growth_mb_per_1000_frames_second_half"] is None
    assert r["frames"] == 4 and r["cpu_ms_per_frame"] > 0 and 0 < r["cores_busy"] <= os.cpu_count() + 0.5
    # the untimed warm-up (the compiled kernels compile or load there) leaves the timed run as it was
    assert r["warm_up"]["frames"] == 4
    assert bench_main([*argv, "--out", str(tmp_path / "cold"), "--quiet", "--warm", "0"]) == 0
    assert json.loads((tmp_path / "cold" / "slam_bench.json").read_text())["warm_up"]["frames"] == 0
    for name in ("trajectory.tum", "targets.csv"):
        assert (tmp_path / "o" / name).read_bytes() == (tmp_path / "cold" / name).read_bytes()


def test_the_warm_up_compiles_every_kernel_a_slam_run_uses(seq_dir, tmp_path):
    """`python -m perception.warm` (make setup runs it) leaves nothing for a SLAM run to compile:
    with a fresh numba cache, the run after it adds no compiled kernel to the cache."""
    import os
    import subprocess
    import sys

    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "numba")}

    def run(*args):
        r = subprocess.run([sys.executable, *args], capture_output=True, text=True, env=env)
        assert r.returncode == 0, r.stderr
        return sorted(p.name for p in (tmp_path / "numba").rglob("*.nbc"))

    warmed = run("-m", "perception.warm")
    assert len(warmed) > 20
    slam = ["-m", "sim.cli", "slam", "--seq", str(seq_dir), "--out", str(tmp_path / "run"), "--quiet"]
    assert run(*slam) == warmed
