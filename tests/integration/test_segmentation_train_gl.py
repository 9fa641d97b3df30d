"""A tiny training run: the loss falls, the checkpoint resumes, inference has the documented layout."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.gl
SHIPPED = Path(__file__).resolve().parents[2] / "assets" / "models" / "seg-cpu-small.pt"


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
    seg = Segmenter(model=model, score_thresh=0.0, typer=None, refiner=None)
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
    # the segmenter's detections take the classifier's types (the shipped detector)
    seg = Segmenter(SHIPPED, typer=tmp_path / "typer" / "typer.pt", refiner=None)
    assert seg.info["typer"].endswith("typer.pt")
    labels, dets = seg(rgb)
    assert dets and all(1 <= d["class_id"] <= 8 for d in dets)
    # the detections take whatever the classifier says, each of its own whole mask
    seen = []
    seg.typer = lambda rgb, masks: seen.append(masks) or {k: (5, 1.0) for k in masks}
    labels, dets = seg(rgb)
    assert [d["class_id"] for d in dets] == [5] * len(dets) and len(seen[0]) >= len(dets)


@pytest.fixture(scope="module")
def detector_dumps(tiny_data, tmp_path_factory):
    """The shipped detector run over the tiny dataset's train and val splits (refine.py --dump)."""
    from perception.segmentation.refine import dump_split

    out = tmp_path_factory.mktemp("dumps")
    for split in ("train", "val"):
        dump_split(tiny_data / split, SHIPPED, 1, out / f"dump-{split}.npz", threads=2)
    return out


def test_mask_refiner_trains_on_the_detectors_masks_and_redraws_them(tiny_data, detector_dumps, tmp_path):
    from perception.segmentation.infer import Segmenter
    from perception.segmentation.refine import PAD, SIZE, Refiner, crop_affine, fit_crops
    from perception.segmentation.refine import train as train_refiner
    from sim import format as fmt
    from sim.dataset import sequences_of

    z = np.load(detector_dumps / "dump-train.npz")
    assert len(z["labels"]) > 0 and not list(detector_dumps.glob("*.partial.npz"))
    assert z["crops"].shape[1:] == (SIZE + 2 * PAD, SIZE + 2 * PAD, 5) and (z["iou"] >= 0.25).all()
    assert set(z["labels"].tolist()) <= set(fmt.CLASSES) and (z["score"] >= 0.3).all()
    # the exact mask's channel is the matched instance's: it overlaps the detector's mask
    c = fit_crops(z["crops"])
    assert all(((x[..., 3] >= 128) & (x[..., 4] >= 128)).any() for x in c)
    info = train_refiner(
        [detector_dumps / "dump-train.npz"], detector_dumps / "dump-val.npz", tmp_path, epochs=2, batch=8
    )
    assert len(info["history"]) == 2 and 0 <= info["val_crop_iou"] <= 1
    weights = tmp_path / "refiner.pt"
    ref = Refiner(weights)
    seq = fmt.Sequence(sequences_of(tiny_data, "val")[0])
    rgb = seq.rgb(0)
    plain = Segmenter(SHIPPED, refiner=None)
    seg = Segmenter(model=plain.model, refiner=weights, typer=None)
    assert seg.info["refiner"] == str(weights) and ref.info["epochs"] == 2
    labels, dets = seg(rgb)
    assert labels.shape == rgb.shape[:2] and labels.dtype == np.uint16
    # a dump matched and cut for the type classifier on the refined masks
    from perception.segmentation.refine import dump_split

    r = dump_split(tiny_data / "val", SHIPPED, 1, tmp_path / "d2.npz", 2, refiner=weights)
    assert len(r["labels"]) > 0 and r["crops"].shape[1:] == z["crops"].shape[1:] and (r["iou"] >= 0.25).all()
    for d in dets:  # each redrawn mask lies inside its box's crop
        A = crop_affine(d["box_xyxy"])
        v, u = np.nonzero(labels == d["id"])
        cu, cv = A[0, 0] * u + A[0, 2], A[1, 1] * v + A[1, 2]
        assert (cu > -1).all() and (cu < SIZE).all() and (cv > -1).all() and (cv < SIZE).all()


def test_type_classifier_trains_on_the_detectors_masks_too(tiny_data, detector_dumps, tmp_path):
    from perception.segmentation.typer import DEFAULT_TYPER, dump_crops
    from perception.segmentation.typer import train as train_typer

    x, y = dump_crops(detector_dumps / "dump-train.npz")
    info = train_typer(
        tiny_data,
        tmp_path,
        epochs=1,
        batch=8,
        frame_step=1,
        det_dumps=(detector_dumps / "dump-train.npz",),
        init=DEFAULT_TYPER,
    )
    gt = np.load(next(tmp_path.glob("crops-train-*.npz")))["labels"]
    assert info["train_crops"] == len(gt) + len(y) and info["init"] == str(DEFAULT_TYPER)
    with pytest.raises(FileNotFoundError, match="--dump"):
        dump_crops(tmp_path / "missing.npz")
