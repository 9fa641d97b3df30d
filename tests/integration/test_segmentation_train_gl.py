"""A tiny training run: the loss falls, the checkpoint resumes, inference has the documented layout."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytestmark = pytest.mark.gl


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory):
    from sim.dataset import build

    root = tmp_path_factory.mktemp("ds") / "tiny"
    build(root, ["default"], sequences=3, frames=3, size=(320, 240), progress=False)
    return root


def test_train_resume_infer(tiny_data, tmp_path):
    import torch

    from perception.segmentation.infer import Segmenter, load_weights
    from perception.segmentation.train import TrainConfig, train
    from sim.dataset import sequences_of

    torch.set_num_threads(2)
    seqs = sequences_of(tiny_data, "train")
    no_aug = {"flip": 0.0, "scale": [1.0, 1.0], "stretch": 0.0, "rotate_deg": 0.0, "zoom": 0.0, "color": 0.0}
    cfg = TrainConfig(
        steps=8, batch=2, lr=1e-3, warmup=1, log_every=1, checkpoint_every=4, augment=no_aug, data=str(tiny_data)
    )
    out = tmp_path / "run"
    r = train(cfg, seqs, out, progress=False)
    log = [json.loads(x) for x in (out / "log.jsonl").read_text().splitlines()]
    assert [x["step"] for x in log] == list(range(1, 9))
    first, last = np.mean([x["loss"] for x in log[:2]]), np.mean([x["loss"] for x in log[-2:]])
    assert last < 0.8 * first, (first, last)
    for f in ("config.json", "checkpoint.pt", "loss_curve.png", "model.pt"):
        assert (out / f).exists(), f
    with pytest.raises(ValueError, match="--resume"):
        train(cfg, seqs, out, progress=False)
    cfg.steps = 10
    r = train(cfg, seqs, out, resume=True, progress=False)
    assert r["step"] == 10
    log = [json.loads(x) for x in (out / "log.jsonl").read_text().splitlines()]
    assert [x["step"] for x in log][-2:] == [9, 10]
    cfg.lr = 5e-4
    with pytest.raises(ValueError, match="lr"):
        train(cfg, seqs, out, resume=True, progress=False)
    model, info = load_weights(out / "model.pt", "cpu")
    assert info["step"] == 10 and info["preset"]["name"] == "cpu-small"
    seg = Segmenter(model=model, score_thresh=0.0, typer=None)
    from sim import format as fmt

    rgb = fmt.Sequence(seqs[0]).rgb(0)
    labels, dets = seg(rgb)
    assert labels.dtype == np.uint16 and labels.shape == rgb.shape[:2]
    tags = set(np.unique(labels[labels > 0]).tolist())
    assert tags == {d["id"] for d in dets}
    for d in dets:
        assert set(d) == {"id", "class_id", "score", "box_xyxy"} and 1 <= d["class_id"] <= 8 and len(d["box_xyxy"]) == 4


def test_raft_trains_on_gt_flow_and_loads(seq_dir, tmp_path):
    from perception.flow.raft import RAFTFlow, train_flow
    from sim import format as fmt

    r = train_flow([seq_dir], tmp_path / "raft", steps=2, batch=1, crop=(128, 128), iterations=2, progress=False)
    assert r["step"] == 2 and np.isfinite(r["loss"])
    f = RAFTFlow(tmp_path / "raft" / "model.pt", device="cpu", iterations=2)
    seq = fmt.Sequence(seq_dir)
    flow = f(seq.rgb(0), seq.rgb(1))
    assert flow.shape == (480, 640, 2) and flow.dtype == np.float32
    with pytest.raises(FileNotFoundError, match="train-flow"):
        RAFTFlow(tmp_path / "missing.pt")


def test_type_classifier_trains_reloads_and_types_the_detections(tiny_data, tmp_path):
    import torch

    from perception.segmentation.infer import Segmenter
    from perception.segmentation.train import TrainConfig, train
    from perception.segmentation.typer import Typer
    from perception.segmentation.typer import train as train_typer
    from sim import format as fmt
    from sim.dataset import sequences_of

    torch.set_num_threads(2)
    info = train_typer(tiny_data, tmp_path / "typer", epochs=2, batch=8, frame_step=1)
    assert info["train_crops"] > 0 and info["val_crops"] > 0 and len(info["history"]) == 2
    assert 0.0 <= info["val_accuracy"] <= 1.0
    assert list((tmp_path / "typer").glob("crops-train-*.npz"))  # the crops are cached for a rerun
    t = Typer(tmp_path / "typer" / "typer.pt")
    seq = fmt.Sequence(sequences_of(tiny_data, "train")[0])
    rgb, inst = seq.rgb(0), seq.instance(0)
    masks = {int(i): inst == i for i in np.unique(inst) if i}
    types = t(rgb, masks)
    assert set(types) == set(masks) and all(1 <= c <= 8 and 0 < p <= 1 for c, p in types.values())
    # the segmenter's detections take the classifier's types (a few detector steps: any masks)
    cfg = TrainConfig(steps=2, batch=2, lr=1e-3, warmup=1, log_every=1, checkpoint_every=2, data=str(tiny_data))
    train(cfg, sequences_of(tiny_data, "train"), tmp_path / "det", progress=False)
    seg = Segmenter(tmp_path / "det" / "model.pt", score_thresh=0.0, typer=tmp_path / "typer" / "typer.pt")
    assert seg.info["typer"].endswith("typer.pt")
    labels, dets = seg(rgb)
    expect = t(rgb, {d["id"]: labels == d["id"] for d in dets})
    assert [d["class_id"] for d in dets] == [expect[d["id"]][0] for d in dets]
