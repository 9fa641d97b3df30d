"""Per-class offsets between what the camera sees of a target and its centre, learned from
generated data.

A target's centre (objects.csv: the centre of its bounding box at rest) is not the centre of its
visible points: a tank's gun overhangs its hull, a parked launcher raises its rack, a
helicopter's tail boom is thin. ``centroid`` (objects.py) gives the centre of the visible points
pushed back by half the class's depth; this module learns, per class, the mean remaining offset
in the target's own frame (x forward, y left, z up) from sequences with ground truth, and applies
it: the vertical part always, the horizontal part where the target's heading is known (a moving
ground vehicle drives forward, along its velocity).

    python -m perception.slam.shapes --data runs/data/train-v1 --out assets/models/target_offsets.json

Learning uses the ground-truth depth, masks and poses of the *training* split only (the offset is
a property of shape and visibility, not of stereo noise), so benchmarks on other seeds stay fair.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from perception.slam.objects import centroid
from sim import format as fmt
from sim.geometry import quat_to_rot

DEFAULT_OFFSETS = Path(__file__).resolve().parents[2] / "assets" / "models" / "target_offsets.json"
GROUND_CLASSES = {1, 2, 3, 6, 7, 8}  # they drive forward: heading = direction of the velocity


def load_offsets(path: str | Path | None = DEFAULT_OFFSETS) -> dict[int, np.ndarray]:
    """{class id: offset (3,) in the target frame, m}; empty when the file is absent."""
    if path is None or not Path(path).exists():
        return {}
    blob = json.loads(Path(path).read_text())
    return {int(k): np.array(v["offset_m"], float) for k, v in blob["classes"].items()}


def corrected_centre(c: np.ndarray, class_id: int, offsets: dict, velocity: np.ndarray | None) -> np.ndarray:
    """The centre estimate c minus the class's learned offset: z always, x/y when the heading is
    known from a velocity of at least 1 m/s (ground vehicles only)."""
    off = offsets.get(int(class_id))
    if off is None:
        return c
    out = c.copy()
    out[2] -= off[2]
    if velocity is not None and class_id in GROUND_CLASSES and np.hypot(velocity[0], velocity[1]) >= 1.0:
        yaw = np.arctan2(velocity[1], velocity[0])
        cy, sy = np.cos(yaw), np.sin(yaw)
        out[0] -= cy * off[0] - sy * off[1]
        out[1] -= sy * off[0] + cy * off[1]
    return out


def learn_offsets(seq_dirs: list[Path], frame_step: int = 4, min_pixels: int = 300, progress: bool = True) -> dict:
    """Mean and spread of R_obj^T (centroid - centre) per class over the given sequences."""
    per: dict[int, list[np.ndarray]] = {}
    it = seq_dirs
    if progress:
        from tqdm import tqdm

        it = tqdm(seq_dirs, unit="seq", desc="offsets", file=sys.stderr)
    for sd in it:
        seq = fmt.Sequence(sd)
        obj = seq.objects()
        T = seq.T_world_cam0
        cls = seq.meta.class_of
        for f in range(0, seq.n, frame_step):
            rows = np.flatnonzero((obj["frame"] == f) & (obj["pixels"] >= min_pixels))
            if not len(rows):
                continue
            inst, depth = seq.instance(f), seq.depth_m(f)
            for k in rows:
                iid = int(obj["instance_id"][k])
                c = centroid(inst == iid, depth, seq.meta.K, T[f], cls[iid])
                if c is None:
                    continue
                P = np.array([obj["x"][k], obj["y"][k], obj["z"][k]])
                R = quat_to_rot(np.array([obj["qw"][k], obj["qx"][k], obj["qy"][k], obj["qz"][k]]))
                per.setdefault(cls[iid], []).append(R.T @ (c - P))
    out = {}
    for c, v in sorted(per.items()):
        a = np.array(v)
        med = np.median(a, axis=0)  # robust to occluded views
        out[str(c)] = {
            "name": fmt.CLASSES.get(c, str(c)),
            "offset_m": [round(float(x), 3) for x in med],
            "spread_m": [round(float(x), 3) for x in a.std(axis=0)],
            "samples": int(len(a)),
        }
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m perception.slam.shapes", description=__doc__.split("\n\n")[0])
    p.add_argument("--data", required=True, help="dataset of `bfm dataset` (its train split is used)")
    p.add_argument("--out", default=str(DEFAULT_OFFSETS))
    p.add_argument("--sequences", type=int, default=0, help="use only the first N training sequences (0 = all)")
    p.add_argument("--frame-step", type=int, default=4)
    a = p.parse_args(argv)
    seqs = sorted(d for d in (Path(a.data) / "train").iterdir() if (d / "meta.json").exists())
    if not seqs:
        print(f"{a.data}/train holds no sequences: build one with `bfm dataset`", file=sys.stderr)
        return 2
    if a.sequences:
        seqs = seqs[: a.sequences]
    classes = learn_offsets(seqs, a.frame_step)
    blob = {
        "what": "median offset of the visible-point centre (perception.slam.objects.centroid) from the target's "
        "centre, in the target frame (x forward, y left, z up), per class",
        "command": "python -m perception.slam.shapes " + " ".join(argv if argv is not None else sys.argv[1:]),
        "data": str(a.data),
        "sequences": [s.name for s in seqs],
        "classes": classes,
    }
    Path(a.out).write_text(json.dumps(blob, indent=1) + "\n")
    for c, v in classes.items():
        print(f"class {c} {v['name']}: offset {v['offset_m']} m (spread {v['spread_m']}, {v['samples']} views)")
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
