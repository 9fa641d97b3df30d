"""`bfm dataset`: a train / val / test set of generated sequences from disjoint seeds.

Layout::

    DIR/dataset.json              the resolved settings (scenarios, seeds of every split, size)
    DIR/train/<scenario>-s<seed>/ sequences (sim.format), by default modalities "seg"
    DIR/val/...  DIR/test/...

Seeds: split k of (train, val, test) uses seeds ``seed_base + k * 1_000_000 + i``, so the splits
never share a world. Building is resumable: a sequence folder that is already complete is kept.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from sim import config
from sim import format as fmt

SPLITS = ("train", "val", "test")
SPLIT_STRIDE = 1_000_000


def plan(scenarios: list[str], sequences: int, val_fraction: float, test_fraction: float, seed_base: int) -> dict:
    """{split: [(scenario, seed), ...]} with scenarios taken in turn."""
    if sequences < 3:
        raise ValueError(f"--sequences must be at least 3 (one per split), got {sequences}")
    if not 0 <= val_fraction < 1 or not 0 <= test_fraction < 1 or val_fraction + test_fraction >= 1:
        raise ValueError("--val and --test fractions must be in [0, 1) and leave some training data")
    n_val = max(1, round(sequences * val_fraction))
    n_test = max(1, round(sequences * test_fraction))
    counts = {"train": sequences - n_val - n_test, "val": n_val, "test": n_test}
    return {
        split: [(scenarios[i % len(scenarios)], seed_base + k * SPLIT_STRIDE + i) for i in range(counts[split])]
        for k, split in enumerate(SPLITS)
    }


def _complete(path: Path) -> bool:
    try:
        fmt.Sequence(path)
        return True
    except fmt.FormatError:
        return False


def build(
    out: str | Path,
    scenarios: list[str],
    sequences: int,
    frames: int | None = None,
    size: tuple[int, int] | None = None,
    val_fraction: float = 0.1,
    test_fraction: float = 0.1,
    seed_base: int = 1000,
    modalities: str = "seg",
    progress: bool = True,
) -> dict:
    from sim.generate import generate

    out = Path(out)
    overrides: dict = {}
    if frames is not None:
        overrides["frames"] = frames
    if size is not None:
        overrides["camera"] = {"width": size[0], "height": size[1]}
    cfgs = {s: config.load(s, overrides) for s in scenarios}  # validate everything before writing
    splits = plan(scenarios, sequences, val_fraction, test_fraction, seed_base)
    settings = {
        "scenarios": {s: c.to_dict() for s, c in cfgs.items()},
        "modalities": modalities,
        "splits": {
            k: [{"scenario": s, "seed": sd, "path": f"{k}/{s}-s{sd}"} for s, sd in v] for k, v in splits.items()
        },
    }
    if (out / "dataset.json").exists():
        old = json.loads((out / "dataset.json").read_text())
        if old != json.loads(fmt.dumps_json(settings)):
            raise ValueError(f"{out} holds a dataset built with other settings; choose another --out")
    out.mkdir(parents=True, exist_ok=True)
    (out / "dataset.json").write_text(fmt.dumps_json(settings))
    t0 = time.perf_counter()
    made = kept = frames_done = 0
    total = sum(len(v) for v in splits.values())
    for split, items in splits.items():
        for scen, seed in items:
            path = out / split / f"{scen}-s{seed}"
            if _complete(path):
                kept += 1
                continue
            s = generate(cfgs[scen], path, seed=seed, overwrite=True, progress=False, modalities=modalities)
            made += 1
            frames_done += s.frames
            if progress:
                sys.stderr.write(
                    f"\r[{made + kept}/{total}] {split}/{path.name}: {s.frames} frames, "
                    f"{frames_done / (time.perf_counter() - t0):.1f} frames/s   "
                )
    if progress:
        sys.stderr.write("\n")
    return {
        "out": str(out),
        "made": made,
        "kept": kept,
        "sequences": total,
        "counts": {k: len(v) for k, v in splits.items()},
        "seconds": time.perf_counter() - t0,
    }


def sequences_of(root: str | Path, split: str) -> list[Path]:
    """The sequence folders of one split of a dataset built by :func:`build`."""
    root = Path(root)
    meta = root / "dataset.json"
    if not meta.exists():
        raise fmt.FormatError(f"{root}: not a dataset (dataset.json is missing); build one with `bfm dataset`")
    d = json.loads(meta.read_text())
    if split not in d["splits"]:
        raise fmt.FormatError(f"{meta}: no split '{split}' (has {', '.join(d['splits'])})")
    return [root / e["path"] for e in d["splits"][split]]
