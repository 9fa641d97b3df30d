"""`bfm run`: the closed loop writes a run and the sequence it lived through; eval scores it;
online SLAM equals offline SLAM on the recording; same seed, same bytes (offscreen GL)."""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest

from sim import format as fmt
from sim.cli import main

pytestmark = pytest.mark.gl


def digest(folder):
    return {
        str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


@pytest.fixture(scope="module")
def patrol(tmp_path_factory):
    out = tmp_path_factory.mktemp("loop") / "run"
    argv = ["run", "--scenario", "default", "--policy", "patrol", "--priors", "gt", "--steps", "12"]
    assert main([*argv, "--size", "320x240", "--out", str(out), "--quiet"]) == 0
    return out


def test_run_writes_the_run_output_and_the_sequence(patrol):
    for name in ("trajectory.tum", "targets.csv", "map.ply", "run.json"):
        assert (patrol / name).is_file()
    seq = fmt.Sequence(patrol / "sequence")
    assert seq.n == 13 and "cam0/flow" in seq.modalities
    r = json.loads((patrol / "run.json").read_text())
    ep = r["closed_loop"]
    assert ep["policy"] == "patrol" and ep["steps"] == 12 and ep["truncated"] and not ep["terminated"]
    assert r["frames"] == 13 and r["sequence"] == str(patrol / "sequence")
    # reward = targets localised by estimate (the right class within 5 m of the truth)
    assert ep["reward"] == len(ep["targets_localised"]) and set(ep["targets_localised"]) <= set(range(1, 7))
    # the agent drove: about the scenario's 7 m/s for 1.2 s along its route
    T = seq.T_world_cam0
    assert 5.0 < np.linalg.norm(T[-1, :3, 3] - T[0, :3, 3]) < 11.0


def test_eval_scores_the_closed_loop_run(patrol, tmp_path, capsys):
    assert (
        main(["eval", "--seq", str(patrol / "sequence"), "--run", str(patrol), "--json", str(tmp_path / "e.json")]) == 0
    )
    e = json.loads((tmp_path / "e.json").read_text())
    assert e["agent"]["ate_rmse_m"] < 0.1 and e["agent"]["frames_lost"] == 0


def test_online_slam_equals_offline_slam_on_the_recording(patrol, tmp_path):
    assert main(["slam", "--seq", str(patrol / "sequence"), "--out", str(tmp_path / "off"), "--quiet"]) == 0
    on = fmt.read_tum(patrol / "trajectory.tum")
    off = fmt.read_tum(tmp_path / "off/trajectory.tum")
    np.testing.assert_array_equal(on[0], off[0])
    np.testing.assert_allclose(on[1], off[1], atol=1e-6)


def test_same_seed_same_sequence_bytes(patrol, tmp_path):
    argv = ["run", "--scenario", "default", "--policy", "patrol", "--priors", "gt", "--steps", "12"]
    assert main([*argv, "--size", "320x240", "--out", str(tmp_path / "again"), "--quiet"]) == 0
    assert digest(tmp_path / "again/sequence") == digest(patrol / "sequence")


def test_track_with_learned_priors_runs(tmp_path):
    out = tmp_path / "track"
    argv = ["run", "--scenario", "default", "--policy", "track", "--steps", "3", "--size", "320x240"]
    assert main([*argv, "--out", str(out), "--quiet"]) == 0
    r = json.loads((out / "run.json").read_text())
    assert r["priors"] == "learned" and "priors_segmentation" in r["closed_loop"]["perception_ms_per_frame"]


def test_bad_requests_are_refused_and_nothing_is_lost(tmp_path, capsys):
    argv = ["run", "--scenario", "default", "--priors", "gt", "--steps", "2", "--size", "160x120"]
    assert main([*argv, "--policy", "waypoints", "--out", str(tmp_path / "w")]) == 2
    assert "--waypoints" in capsys.readouterr().err
    keep = tmp_path / "busy"
    keep.mkdir()
    (keep / "notes.txt").write_text("mine")
    assert main([*argv, "--policy", "patrol", "--out", str(keep)]) == 2
    assert "already holds" in capsys.readouterr().err and (keep / "notes.txt").read_text() == "mine"
    assert main([*argv, "--policy", "patrol", "--out", str(keep), "--overwrite"]) == 2
    assert "not part of a closed-loop run" in capsys.readouterr().err and (keep / "notes.txt").exists()
    assert main([*argv, "--scenario", "nope", "--policy", "patrol", "--out", str(tmp_path / "n")]) == 2
    assert not (tmp_path / "n").exists()


def test_perception_wrapper_adds_the_estimate_to_the_observation(tmp_path):
    import gymnasium

    from perception.online import PerceptionWrapper

    env = gymnasium.make("bfm/Recon-v0", scenario="default", size=(320, 240), record=str(tmp_path / "s"), max_steps=8)
    live = PerceptionWrapper(env, priors="gt")
    obs, info = live.reset(seed=0)
    assert live.observation_space.contains(obs)
    # the first estimate: at the origin, the world's z up along the first accelerometer sample
    X0, T_gt = obs["pose_estimate"], np.asarray(info["T_world_cam0"])
    np.testing.assert_allclose(X0[:3, 3], 0.0)
    np.testing.assert_allclose(X0[:3, :3].T @ [0, 0, 1], T_gt[:3, :3].T @ [0, 0, 1], atol=0.01)
    for _ in range(5):  # a track is reported once confirmed by 5 measurements (SlamConfig.min_hits)
        obs, *_ = live.step(np.array([0.4, 0.0], np.float32))
        assert live.observation_space.contains(obs)
    valid = obs["targets"][obs["targets"][:, 9] == 1]
    assert len(valid) >= 1 and set(valid[:, 1].astype(int)) <= set(range(1, 9))
    # GT priors: some estimate is within 5 m of its target, and the wrapper says which
    _, reward, *_, info = live.step(np.array([0.4, 0.0], np.float32))
    assert info["localised_estimates"] and set(info["localised_estimates"]) <= set(info["targets"])
    live.close()


def test_run_publishes_the_live_feed(tmp_path):
    import socket
    import threading
    import time

    from eval.closedloop import run_closed_loop

    probe = socket.socket()
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()
    lines = []

    def subscribe():
        for _ in range(200):  # the feed opens once the run has started
            try:
                s = socket.create_connection(("127.0.0.1", port), timeout=10)
                break
            except OSError:
                time.sleep(0.05)
        else:
            return
        buf = b""
        while True:
            chunk = s.recv(65536)
            if not chunk:
                break
            buf += chunk
        lines.extend(json.loads(x) for x in buf.split(b"\n") if x)

    t = threading.Thread(target=subscribe)
    t.start()
    run_closed_loop(
        "default", "patrol", tmp_path / "r", 8, priors="gt", size=(320, 240), feed=f"127.0.0.1:{port}", progress=False
    )
    t.join(20)
    assert lines and [m["frame"] for m in lines] == list(range(lines[0]["frame"], 9))


def test_waypoints_policy_heads_for_its_point(tmp_path):
    from eval.closedloop import run_closed_loop
    from sim.policies import heading

    out = tmp_path / "wp"
    r = run_closed_loop("default", "waypoints", out, 6, priors="gt", size=(320, 240), progress=False,
                        waypoints=np.array([[0.0, 0.0]]))  # fmt: skip
    assert r["closed_loop"]["waypoints"] == [[0.0, 0.0]]
    T = fmt.Sequence(out / "sequence").T_world_body

    def off_bearing(Tk):  # how far the heading is from the bearing to the point (rad)
        b = np.arctan2(-Tk[1, 3], -Tk[0, 3])
        return abs((b - heading(Tk) + np.pi) % (2 * np.pi) - np.pi)

    closer = np.linalg.norm(T[-1, :2, 3]) < np.linalg.norm(T[0, :2, 3])
    assert closer or off_bearing(T[-1]) < off_bearing(T[0])
