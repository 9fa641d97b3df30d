"""`bfm train-seg`: train Mask R-CNN from scratch on generated data; checkpointed and resumable.

The run folder holds::

    config.json       the resolved training config (preset, data, optimiser, seeds)
    checkpoint.pt     model, optimiser and progress, written atomically every ``checkpoint_every``
                      steps and at the end; ``--resume`` continues from it (``--steps`` may grow)
    log.jsonl         one line per logged step: losses (total and each term), lr, images/s
    val.jsonl         validation scores after every epoch and at the end (from ``validate``)
    loss_curve.png    the loss terms over steps (the paper's Fig. 5)
    model.pt          the final weights (fp16), loadable by perception.segmentation.infer

AdamW with linear warm-up and cosine decay to 5 % of the peak rate. Runs on CUDA when present.
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from perception.segmentation.data import Augment, FrameIndex, SegmentationDataset
from perception.segmentation.model import build_model, get_preset


@dataclass
class TrainConfig:
    preset: str = "cpu-small"
    data: str = ""
    steps: int = 2000
    batch: int = 4
    lr: float = 1e-3
    weight_decay: float = 1e-4
    warmup: int = 150
    seed: int = 0
    frame_step: int = 1
    checkpoint_every: int = 100
    log_every: int = 10
    threads: int = 0  # 0 = torch's default
    init: str = ""  # weights file (model.pt / assets/models/*.pt) to start from instead of random
    augment: dict = field(default_factory=lambda: asdict(Augment()))


def lr_at(step: int, cfg: TrainConfig) -> float:
    if step < cfg.warmup:
        return cfg.lr * (step + 1) / cfg.warmup
    t = (step - cfg.warmup) / max(cfg.steps - cfg.warmup, 1)
    return cfg.lr * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * min(t, 1.0))))


def _atomic_save(obj, path: Path) -> None:
    import torch

    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def plot_losses(log_path: Path, out_png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [json.loads(x) for x in log_path.read_text().splitlines() if x.strip()]
    if not rows:
        return
    steps = [r["step"] for r in rows]
    fig, ax = plt.subplots(figsize=(7, 4), dpi=100)
    keys = ["loss"] + sorted(k for k in rows[0] if k.startswith("loss_"))
    for k in keys:
        ax.plot(steps, [r[k] for r in rows], label=k.replace("loss_", ""), lw=2 if k == "loss" else 1)
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    ax.set_yscale("log")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title("Mask R-CNN training loss (L = L_cls + L_box + L_mask + RPN)")
    fig.tight_layout()
    fig.savefig(out_png)
    plt.close(fig)


def train(
    cfg: TrainConfig,
    train_sequences: list[Path],
    out: str | Path,
    resume: bool = False,
    validate: Callable[[object], dict] | None = None,
    progress: bool = True,
    device: str | None = None,
) -> dict:
    """Train; returns {"step", "loss", "val": last validation, "seconds"}."""
    import torch

    out = Path(out)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    device = device or ("cuda" if torch.cuda.is_available() else "cpu")
    ckpt_path = out / "checkpoint.pt"
    cfg_path = out / "config.json"
    if out.exists() and any(out.iterdir()) and not resume:
        raise ValueError(f"{out} already holds a training run; pass --resume to continue it, or choose another --out")
    out.mkdir(parents=True, exist_ok=True)
    if resume and cfg_path.exists():
        old = json.loads(cfg_path.read_text())
        now = json.loads(json.dumps(asdict(cfg)))  # tuples as JSON lists, like the saved file
        # steps may grow; threads only share the machine differently
        diff = [k for k in old if k not in ("steps", "threads") and old[k] != now.get(k)]
        if diff:
            raise ValueError(
                f"{cfg_path}: --resume with other settings ({', '.join(diff)}); only --steps and --threads may change"
            )
    cfg_path.write_text(json.dumps(asdict(cfg), indent=1, sort_keys=True) + "\n")
    torch.manual_seed(cfg.seed)
    model = build_model(get_preset(cfg.preset)).to(device)
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    step = 0
    if cfg.init and not (resume and ckpt_path.exists()):
        blob = torch.load(cfg.init, map_location="cpu", weights_only=False)
        if get_preset(blob["preset"]).name != cfg.preset:
            raise ValueError(f"{cfg.init} holds preset {blob['preset']['name']}, not {cfg.preset}")
        model.load_state_dict({k: v.float() if v.is_floating_point() else v for k, v in blob["state_dict"].items()})
    if resume and ckpt_path.exists():
        ck = torch.load(ckpt_path, map_location=device, weights_only=False)
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["optimizer"])
        step = int(ck["step"])
    index = FrameIndex(train_sequences, cfg.frame_step)
    ds = SegmentationDataset(
        index, Augment(**{k: tuple(v) if isinstance(v, list) else v for k, v in cfg.augment.items()}), seed=cfg.seed
    )
    per_epoch = max(1, len(ds) // cfg.batch)
    model.train()
    t0 = time.perf_counter()
    last_loss = float("nan")
    val = None
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.steps, initial=step, unit="step", desc="train-seg", file=sys.stderr)
    log = (out / "log.jsonl").open("a")
    t_log, n_img = time.perf_counter(), 0
    try:
        while step < cfg.steps:
            epoch, pos = divmod(step, per_epoch)
            ds.epoch = epoch
            order = np.random.default_rng([cfg.seed, epoch]).permutation(len(ds))
            batch = [ds[int(j)] for j in order[pos * cfg.batch : (pos + 1) * cfg.batch]]
            images = [b[0].to(device) for b in batch]
            targets = [{k: v.to(device) for k, v in b[1].items()} for b in batch]
            for g in opt.param_groups:
                g["lr"] = lr_at(step, cfg)
            losses = model(images, targets)
            loss = sum(losses.values())
            if not torch.isfinite(loss):
                raise FloatingPointError(
                    f"step {step}: loss is {loss.item()} ({ {k: v.item() for k, v in losses.items()} })"
                )
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(params, 10.0)
            opt.step()
            step += 1
            n_img += len(images)
            last_loss = float(loss.item())
            if step % cfg.log_every == 0 or step == cfg.steps:
                now = time.perf_counter()
                row = {
                    "step": step,
                    "loss": last_loss,
                    **{k: float(v.item()) for k, v in losses.items()},
                    "lr": lr_at(step - 1, cfg),
                    "images_per_s": n_img / max(now - t_log, 1e-9),
                }
                log.write(json.dumps(row) + "\n")
                log.flush()
                t_log, n_img = now, 0
            if bar is not None:
                bar.update(1)
                bar.set_postfix({k.replace("loss_", ""): f"{v.item():.3f}" for k, v in losses.items()})
            if step % cfg.checkpoint_every == 0 or step == cfg.steps:
                _atomic_save({"model": model.state_dict(), "optimizer": opt.state_dict(), "step": step}, ckpt_path)
            if validate is not None and (step % per_epoch == 0 or step == cfg.steps):
                val = {"step": step, **validate(model)}
                with (out / "val.jsonl").open("a") as f:
                    f.write(json.dumps(val) + "\n")
                model.train()
    finally:
        log.close()
        if bar is not None:
            bar.close()
    plot_losses(out / "log.jsonl", out / "loss_curve.png")
    export_weights(model, cfg, out / "model.pt", step)
    return {"step": step, "loss": last_loss, "val": val, "seconds": time.perf_counter() - t0}


def export_weights(model, cfg: TrainConfig, path: Path, step: int) -> None:
    """fp16 weights with the preset, for inference (about 2 bytes per parameter)."""
    state = {k: (v.half() if v.is_floating_point() else v).cpu() for k, v in model.state_dict().items()}
    _atomic_save(
        {"preset": get_preset(cfg.preset).to_dict(), "state_dict": state, "step": step, "train_config": asdict(cfg)},
        path,
    )
