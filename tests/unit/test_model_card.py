"""The model card is written from the files training and scoring left, lineage included."""

from __future__ import annotations

import json

from perception.segmentation.card import card


def _run(tmp_path, init=""):
    run = tmp_path / "run"
    run.mkdir()
    cfg = {"preset": "cpu-small", "data": "runs/data/d2", "steps": 300, "batch": 4, "lr": 3e-4, "warmup": 150}
    (run / "config.json").write_text(json.dumps({**cfg, "init": init}))
    rows = [{"step": s, "images_per_s": 2.0, "lr": 1e-4, "loss": 1.5 - s / 1000} for s in (100, 200, 300)]
    (run / "log.jsonl").write_text("\n".join(json.dumps(r) for r in rows))
    scores = tmp_path / "scores.json"
    scores.write_text(json.dumps({"segmentation": {"class_accuracy": 0.8, "miou": 0.76, "map": 0.2}}))
    data = tmp_path / "d2"
    data.mkdir()
    splits = {"train": [{"seed": 1000 + i} for i in range(36)], "val": [{"seed": 1}, {"seed": 2}]}
    splits["test"] = [{"seed": 3}, {"seed": 4}]
    (data / "dataset.json").write_text(json.dumps({"scenarios": {"train": {}}, "splits": splits}))
    return run, scores, data


def test_a_card_of_a_run_started_from_shipped_weights_keeps_their_lineage(tmp_path):
    run, scores, data = _run(tmp_path, init="assets/models/seg-cpu-small.pt")
    prev = tmp_path / "old.md"
    lines = ["# old", "", "- Command: `bfm train-seg --data runs/data/d1 --steps 4000`", "- Steps: 4000"]
    lines.append("not a training line")
    prev.write_text("\n".join(lines))
    text = card(run, scores, tmp_path / "seg.pt", data, prev)
    assert "bfm dataset --scenarios train --sequences 40 --val 0.05 --test 0.05 --out" in text
    assert "--lr 0.0003 --init assets/models/seg-cpu-small.pt" in text
    assert "Started from `assets/models/seg-cpu-small.pt`" in text
    assert "- Command: `bfm train-seg --data runs/data/d1 --steps 4000`" in text and "not a training line" not in text
    assert "| combat-unit type accuracy (matched) | 0.800 |" in text
    assert "Wall time of the training steps: 10 min" in text  # 300 steps x 4 images at 2 images/s


def test_a_card_of_a_run_from_scratch_has_no_lineage(tmp_path):
    run, scores, data = _run(tmp_path)
    text = card(run, scores, tmp_path / "seg.pt", data, None)
    assert "Started from" not in text and "--init" not in text.split("## Test split")[0]
