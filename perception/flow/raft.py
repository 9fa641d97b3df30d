"""Learned dense flow: torchvision's RAFT (the successor of PWC-Net, which has no CPU path),
trained from scratch on the simulator's ground-truth flow (`bfm train-flow`).

Weights are optional (none ship yet): ``RAFTFlow(weights)`` loads a file written by
:func:`train_flow` ({"arch", "state_dict", "step"}). Images are padded to a multiple of 8.
Training loss: RAFT's sequence loss, the L1 end-point error of every refinement iteration on the
GT-valid pixels, weighted by gamma^(N - i).
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

from sim import format as fmt

ARCHS = ("raft_small", "raft_large")


def _build(arch: str):
    from torchvision.models import optical_flow

    if arch not in ARCHS:
        raise ValueError(f"unknown RAFT architecture '{arch}'; choose one of {', '.join(ARCHS)}")
    return getattr(optical_flow, arch)(weights=None)


def _to_tensor(rgb: np.ndarray, device):
    import torch

    x = torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1).float().div_(127.5).sub_(1.0)
    return x.unsqueeze(0).to(device)


def _pad8(x):
    import torch.nn.functional as F

    h, w = x.shape[-2:]
    ph, pw = (-h) % 8, (-w) % 8
    return F.pad(x, (0, pw, 0, ph), mode="replicate"), (h, w)


class RAFTFlow:
    """Callable: (rgb_t, rgb_t1) uint8 (H, W, 3) -> flow float32 (H, W, 2)."""

    def __init__(self, weights: str | Path | None, device: str | None = None, iterations: int = 12):
        import torch

        if weights is None or not Path(weights).exists():
            raise FileNotFoundError(f"RAFT weights {weights} do not exist: train them with `bfm train-flow` "
                                    "or use --flow dis")  # fmt: skip
        blob = torch.load(weights, map_location="cpu", weights_only=False)
        self.model = _build(blob["arch"])
        self.model.load_state_dict(
            {k: v.float() if v.is_floating_point() else v for k, v in blob["state_dict"].items()}
        )
        self.device = device or ("cuda" if torch.cuda.is_available() else "cpu")
        self.model.eval().to(self.device)
        self.iterations = iterations

    def __call__(self, rgb0: np.ndarray, rgb1: np.ndarray) -> np.ndarray:
        import torch

        a, (h, w) = _pad8(_to_tensor(rgb0, self.device))
        b, _ = _pad8(_to_tensor(rgb1, self.device))
        with torch.no_grad():
            flow = self.model(a, b, num_flow_updates=self.iterations)[-1]
        return flow[0, :, :h, :w].permute(1, 2, 0).cpu().numpy().astype(np.float32)


def sequence_loss(preds, gt, valid, gamma: float = 0.8):
    n = len(preds)
    loss = 0.0
    for i, p in enumerate(preds):
        err = (p - gt).abs().sum(1)
        loss = loss + gamma ** (n - 1 - i) * (err * valid).sum() / valid.sum().clamp(min=1)
    return loss


def train_flow(sequences: list[Path], out: str | Path, steps: int = 1000, batch: int = 2, lr: float = 4e-4,
               arch: str = "raft_small", crop: tuple[int, int] = (256, 320), iterations: int = 8, seed: int = 0,
               resume: bool = False, progress: bool = True) -> dict:  # fmt: skip
    """Train RAFT on (frame t, frame t+1, GT flow, validity) samples of full-modality sequences."""
    import torch

    out = Path(out)
    ckpt = out / "checkpoint.pt"
    if out.exists() and any(out.iterdir()) and not resume:
        raise ValueError(f"{out} already holds a training run; pass --resume to continue it")
    out.mkdir(parents=True, exist_ok=True)
    seqs = [fmt.Sequence(s) for s in sequences]
    pairs = [(k, i) for k, s in enumerate(seqs) if "cam0/flow" in s.modalities for i in range(s.n - 1)]
    if not pairs:
        raise ValueError("no optical flow ground truth in these sequences (build the dataset with --modalities full)")
    torch.manual_seed(seed)
    model = _build(arch)
    opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=1e-5)
    step = 0
    if resume and ckpt.exists():
        ck = torch.load(ckpt, map_location="cpu", weights_only=False)
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["optimizer"])
        step = int(ck["step"])
    model.train()
    ch, cw = crop
    t0 = time.perf_counter()
    log = (out / "log.jsonl").open("a")
    loss_v = float("nan")
    try:
        while step < steps:
            rng = np.random.default_rng([seed, step])
            a_list, b_list, f_list, v_list = [], [], [], []
            for _ in range(batch):
                k, i = pairs[int(rng.integers(len(pairs)))]
                s = seqs[k]
                A, B, F, V = s.rgb(i), s.rgb(i + 1), s.flow(i), s.flow_valid(i)
                H, W = V.shape
                y, x = int(rng.integers(0, max(H - ch, 0) + 1)), int(rng.integers(0, max(W - cw, 0) + 1))
                sl = (slice(y, y + ch), slice(x, x + cw))
                a_list.append(_to_tensor(A[sl], "cpu"))
                b_list.append(_to_tensor(B[sl], "cpu"))
                f_list.append(torch.from_numpy(np.ascontiguousarray(F[sl])).permute(2, 0, 1)[None])
                v_list.append(torch.from_numpy(V[sl].astype(np.float32))[None])
            preds = model(torch.cat(a_list), torch.cat(b_list), num_flow_updates=iterations)
            loss = sequence_loss(preds, torch.cat(f_list), torch.cat(v_list))
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
            opt.step()
            step += 1
            loss_v = float(loss.item())
            log.write(json.dumps({"step": step, "loss": loss_v}) + "\n")
            if progress:
                sys.stderr.write(f"\rtrain-flow step {step}/{steps} loss {loss_v:.3f}   ")
            if step % 100 == 0 or step == steps:
                torch.save({"model": model.state_dict(), "optimizer": opt.state_dict(), "step": step}, ckpt)
    finally:
        log.close()
    state = {k: v.half() if v.is_floating_point() else v for k, v in model.state_dict().items()}
    torch.save({"arch": arch, "state_dict": state, "step": step}, out / "model.pt")
    return {"step": step, "loss": loss_v, "seconds": time.perf_counter() - t0}
