"""`bfm eval` on a generated sequence with known answers: ground truth as the estimate."""

from __future__ import annotations

import json

import numpy as np
import pytest

from eval.evaluate import EvalError, evaluate
from sim import format as fmt
from sim.cli import main
from sim.geometry import make_T, so3_exp

pytestmark = pytest.mark.gl


@pytest.fixture(scope="module")
def gt_priors(seq):
    """Priors 'gtcopy': GT instance tags (with GT classes), GT flow, GT depth."""
    root = seq.root / "priors" / "gtcopy"
    class_of = seq.meta.class_of
    for i in range(seq.n):
        inst = seq.instance(i)
        ids, counts = np.unique(inst[inst > 0], return_counts=True)
        keep = [int(j) for j, c in zip(ids, counts, strict=True) if c >= 100]  # what the COCO file annotates
        labels = np.where(np.isin(inst, keep), inst, 0)
        dets = [{"id": j, "class_id": class_of[j], "score": 1.0, "box_xyxy": [0, 0, 1, 1]} for j in keep]
        fmt.write_priors_frame(root, i, labels, dets, seq.flow(i) if i < seq.n - 1 else None, seq.depth_m(i))
    (root / "priors.json").write_text(json.dumps({"timing_ms_per_frame": {"segmentation": 1.0}}))
    return "gtcopy"


def make_run(seq, root, noise_m=0.0, seed=0, frames=None):
    """A run whose trajectory and targets are GT seen from another world frame, plus noise."""
    rng = np.random.default_rng(seed)
    A = make_T(so3_exp([0.1, -0.2, 0.7]), [5.0, -3.0, 1.0])  # T_est_gt
    T = A @ seq.T_world_cam0
    T[:, :3, 3] += rng.normal(0, noise_m, (seq.n, 3))
    frames = range(seq.n) if frames is None else frames
    fmt.write_tum(root / "trajectory.tum", seq.t_ns[list(frames)], T[list(frames)])
    obj = seq.objects()
    rows = []
    for k in np.flatnonzero(obj["pixels"] > 0):
        p = A[:3, :3] @ [obj["x"][k], obj["y"][k], obj["z"][k]] + A[:3, 3]
        v = A[:3, :3] @ [obj["vx"][k], obj["vy"][k], obj["vz"][k]]
        rows.append(
            [obj["frame"][k], obj["t_ns"][k], 100 + obj["instance_id"][k], obj["class_id"][k], *p, *v, obj["moving"][k]]
        )
    fmt.write_csv(root / "targets.csv", fmt.TARGET_COLUMNS, rows)
    (root / "run.json").write_text(json.dumps({"frames": seq.n, "lost": [], "timing": {"slam_fps": 12.5}}))
    return root


def test_ground_truth_priors_score_perfectly(seq, gt_priors):
    r = evaluate(seq.root, priors=gt_priors)
    s = r["segmentation"]
    assert s["class_accuracy"] == 1.0 and s["miou"] == 1.0 and s["recall"] == 1.0
    # COCO polygons rasterise back to the exact masks (holes spliced in), so GT scores mAP 1.0
    assert s["map"] == pytest.approx(1.0) and s["map50"] == pytest.approx(1.0) and s["bbox_map"] == pytest.approx(1.0)
    assert r["flow"]["epe_px"] == 0.0 and r["flow"]["fl_all"] == 0.0
    assert r["depth"]["abs_rel"] == 0.0 and r["depth"]["coverage"] == 1.0
    assert r["timing"]["priors_ms_per_frame"] == {"segmentation": 1.0}


def test_run_in_its_own_frame_scores_its_noise(seq, tmp_path):
    run = make_run(seq, tmp_path / "run", noise_m=0.0)
    r = evaluate(seq.root, run)
    assert r["agent"]["ate_rmse_m"] < 1e-6 and r["agent"]["frames_lost"] == 0
    t = r["targets"]
    assert t["rmse_m"] < 1e-6 and t["velocity_rmse_mps"] < 1e-6
    assert t["mota"] == 1.0 and t["idf1"] == 1.0 and t["moving_accuracy"] == 1.0
    assert r["timing"]["slam_fps"] == 12.5
    noisy = evaluate(seq.root, make_run(seq, tmp_path / "noisy", noise_m=0.05))
    assert 0.05 < noisy["agent"]["ate_rmse_m"] < 0.1  # 3-D noise of 0.05 m per axis: ~0.087 m


def test_missing_frames_are_lost(seq, tmp_path):
    run = make_run(seq, tmp_path / "run", frames=[i for i in range(seq.n) if i != 5])
    r = evaluate(seq.root, run)
    assert r["agent"]["frames_lost"] == 1


def test_cli_eval_writes_json_with_the_contract_keys(seq, gt_priors, tmp_path, capsys):
    run = make_run(seq, tmp_path / "run")
    out = tmp_path / "report.json"
    assert main(["eval", "--seq", str(seq.root), "--run", str(run), "--priors", gt_priors, "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "agent ATE RMSE" in text and "COCO segm mAP" in text
    r = json.loads(out.read_text())
    need = {
        "agent": ["ate_rmse_m", "rpe_trans_m_per_m", "frames_lost", "path_length_m"],
        "segmentation": ["class_accuracy", "miou", "iou_min", "iou_max", "map", "map50", "per_class"],
        "flow": ["epe_px", "fl_all"],
        "depth": ["abs_rel"],
        "targets": ["rmse_m", "velocity_rmse_mps", "moving_accuracy", "mota", "idf1"],
        "timing": ["slam_fps", "priors_ms_per_frame"],
    }
    for sec, keys in need.items():
        assert all(k in r[sec] for k in keys), (sec, set(keys) - set(r[sec]))


def test_run_of_another_sequence_is_refused(seq, tmp_path, capsys):
    run = make_run(seq, tmp_path / "run")
    t, T = fmt.read_tum(run / "trajectory.tum")
    fmt.write_tum(run / "trajectory.tum", t + 7, T)  # times that are not this sequence's frames
    with pytest.raises(EvalError, match="trajectory.tum"):
        evaluate(seq.root, run)
    assert main(["eval", "--seq", str(seq.root), "--run", str(run)]) == 2
    assert "trajectory.tum" in capsys.readouterr().err


def test_nan_pose_is_refused_with_the_file_named(seq, tmp_path, capsys):
    run = make_run(seq, tmp_path / "run")
    lines = (run / "trajectory.tum").read_text().splitlines()
    parts = lines[3].split()
    parts[1] = "nan"
    lines[3] = " ".join(parts)
    (run / "trajectory.tum").write_text("\n".join(lines) + "\n")
    assert main(["eval", "--seq", str(seq.root), "--run", str(run)]) == 2
    err = capsys.readouterr().err
    assert "trajectory.tum:4" in err and "non-finite" in err


def test_eval_needs_something_to_score(seq, capsys):
    assert main(["eval", "--seq", str(seq.root)]) == 2
    assert "nothing to score" in capsys.readouterr().err


def test_unknown_priors_name(seq, capsys):
    assert main(["eval", "--seq", str(seq.root), "--priors", "nope"]) == 2
    assert "no priors named 'nope'" in capsys.readouterr().err
