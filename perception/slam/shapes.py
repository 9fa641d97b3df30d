"""Per-class offsets between what the camera sees of a target and its centre, learned from
generated data.

A target's centre (objects.csv: the centre of its bounding box at rest) is not the centre of its
visible points: a tank's gun overhangs its hull, a parked launcher raises its rack, a long
vehicle seen end-on shows only its front. ``centroid`` (objects.py) gives the centre of the
visible points pushed back by half the class's depth; this module learns, per class, what is left:

- ``azimuth_offsets_m``: the median offset in the target's own frame (x forward, y left, z up) per
  bin of the direction the camera sees it from (8 bins of 45 deg of azimuth in the target frame,
  0 = seen from the front). Used when the heading is known: a moving ground vehicle drives
  forward, along its velocity.
- ``view_offset_m``: the median offset in the viewing frame (along the horizontal viewing ray,
  across it to the left, up), over all headings. Used when the heading is not known (a parked
  target): it holds the part of the offset that does not depend on the heading, mostly the
  depth of the target beyond half its typical depth.
- ``offset_m``: the median target-frame offset over all views (older files hold only this).

    python -m perception.slam.shapes --data runs/data/train-v1 --out assets/models/target_offsets.json

Learning uses the *training* split only, so benchmarks on other seeds stay fair. By default the
centre estimates come from the depth SLAM itself uses (SGM with the per-mask disparity plane of
perception/stereo/refine.py) with ground-truth masks, so that the offsets also absorb what that
depth does to the visible box; ``--depth gt`` learns from ground-truth depth instead.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from perception.slam.objects import centroid
from sim import format as fmt
from sim.geometry import quat_to_rot, rpy_to_rot

DEFAULT_OFFSETS = Path(__file__).resolve().parents[2] / "assets" / "models" / "target_offsets.json"
GROUND_CLASSES = {1, 2, 3, 6, 7, 8}  # they drive forward: heading = direction of the velocity
AZIMUTH_BINS = 8
MIN_BIN_SAMPLES = 8


def view_azimuth(R_world_obj: np.ndarray, centre: np.ndarray, cam: np.ndarray) -> float:
    """Azimuth (rad, in the target's frame) of the direction from the target to the camera."""
    v = R_world_obj.T @ (cam - centre)
    return float(np.arctan2(v[1], v[0]))


def view_frame(centre: np.ndarray, cam: np.ndarray) -> np.ndarray:
    """Rows: the horizontal unit viewing ray (camera -> target), its left normal, up."""
    r = centre - cam
    r = np.array([r[0], r[1], 0.0])
    n = np.linalg.norm(r)
    r = r / n if n > 1e-9 else np.array([1.0, 0.0, 0.0])
    return np.array([r, [-r[1], r[0], 0.0], [0.0, 0.0, 1.0]])


def _bin_weights(az: float) -> tuple[int, int, float]:
    """The two azimuth bins around az and the weight of the second (linear interpolation)."""
    x = (az % (2 * np.pi)) / (2 * np.pi / AZIMUTH_BINS)
    i = int(np.floor(x)) % AZIMUTH_BINS
    return i, (i + 1) % AZIMUTH_BINS, float(x - np.floor(x))


def load_offsets(path: str | Path | None = DEFAULT_OFFSETS) -> dict[int, dict]:
    """{class id: {"offset": (3,), "view": (3,) or None, "azimuth": (8, 3) or None}} (metres);
    empty when the file is absent."""
    if path is None or not Path(path).exists():
        return {}
    blob = json.loads(Path(path).read_text())
    out = {}
    for k, v in blob["classes"].items():
        off = np.array(v["offset_m"], float)
        az = v.get("azimuth_offsets_m")
        out[int(k)] = {
            "offset": off,
            "view": np.array(v["view_offset_m"], float) if v.get("view_offset_m") is not None else None,
            "azimuth": np.array([off if a is None else a for a in az], float) if az is not None else None,
        }
    return out


def corrected_centre(
    c: np.ndarray, class_id: int, offsets: dict, velocity: np.ndarray | None, cam: np.ndarray | None = None
) -> np.ndarray:
    """The centre estimate c minus the class's learned offset. With a known heading (a ground
    vehicle's velocity of at least 1 m/s) the target-frame offset of the view's azimuth (or of all
    views); without one the view-frame offset (needs ``cam``, the camera position) or else the
    vertical part of the target-frame offset only."""
    off = offsets.get(int(class_id))
    if off is None:
        return c
    if not isinstance(off, dict):  # a bare target-frame offset
        off = {"offset": np.asarray(off, float), "view": None, "azimuth": None}
    moving = velocity is not None and class_id in GROUND_CLASSES and np.hypot(velocity[0], velocity[1]) >= 1.0
    if moving:
        R = rpy_to_rot(0.0, 0.0, float(np.arctan2(velocity[1], velocity[0])))
        o = off["offset"]
        if off["azimuth"] is not None and cam is not None:
            i, j, w = _bin_weights(view_azimuth(R, c, cam))
            o = (1 - w) * off["azimuth"][i] + w * off["azimuth"][j]
        return c - R @ o
    if off["view"] is not None and cam is not None:
        return c - view_frame(c, cam).T @ off["view"]
    out = c.copy()
    out[2] -= off["offset"][2]
    return out


def train_sequences(data: str | Path, limit: int = 0) -> list[Path]:
    """The sequences of the train split of a `bfm dataset` folder (the first ``limit``; 0 = all);
    ValueError, naming the fix, when it has none."""
    root = Path(data) / "train"
    seqs = sorted(d for d in root.iterdir() if (d / "meta.json").exists()) if root.is_dir() else []
    if not seqs:
        raise ValueError(f"{data}/train holds no sequences: build one with `bfm dataset`")
    return seqs[:limit] if limit else seqs


def _stereo_depth(seq, f: int, masks: dict, sgm) -> tuple[np.ndarray, set[int]]:
    """SGM's depth of frame f with the masks' refined disparity planes, as SLAM has it, and the
    ids of the masks refined (the others keep SGM's per-pixel depth)."""
    from perception.stereo.refine import refine_mask_depth

    left, right = seq.rgb(f, 0), seq.rgb(f, 1)
    depth = sgm(left, right)
    return refine_mask_depth(depth, left, right, masks, seq.meta.K[0, 0] * seq.meta.baseline_m)


def _samples(seq_dirs: list[Path], frame_step: int, min_pixels: int, depth: str, progress: bool):
    """(class id, centroid estimate, true centre, target rotation, camera position, velocity, moving)
    of every target view with at least ``min_pixels`` pixels; ``depth``: stereo | gt."""
    from perception.stereo.sgm import SGMStereo

    if depth not in ("stereo", "gt"):
        raise ValueError(f"depth must be stereo or gt, got {depth!r}")
    it = seq_dirs
    if progress:
        from tqdm import tqdm

        it = tqdm(seq_dirs, unit="seq", desc="offsets", file=sys.stderr)
    for sd in it:
        seq = fmt.Sequence(sd)
        if depth == "stereo" and "cam1/rgb" not in seq.modalities:
            raise ValueError(f"{sd} has no right images: generate it with --modalities full, or pass --depth gt")
        obj = seq.objects()
        T = seq.T_world_cam0
        cls = seq.meta.class_of
        sgm = SGMStereo(seq.meta.K[0, 0], seq.meta.baseline_m)
        for f in range(0, seq.n, frame_step):
            rows = np.flatnonzero((obj["frame"] == f) & (obj["pixels"] >= min_pixels))
            if not len(rows):
                continue
            inst = seq.instance(f)
            masks = {int(obj["instance_id"][k]): inst == int(obj["instance_id"][k]) for k in rows}
            d = seq.depth_m(f) if depth == "gt" else _stereo_depth(seq, f, masks, sgm)[0]
            for k in rows:
                iid = int(obj["instance_id"][k])
                c = centroid(masks[iid], d, seq.meta.K, T[f], cls[iid])
                if c is None:
                    continue
                P = np.array([obj["x"][k], obj["y"][k], obj["z"][k]])
                R = quat_to_rot(np.array([obj["qw"][k], obj["qx"][k], obj["qy"][k], obj["qz"][k]]))
                v = np.array([obj["vx"][k], obj["vy"][k], obj["vz"][k]])
                yield cls[iid], c, P, R, T[f][:3, 3], v, bool(obj["moving"][k])


def learn_offsets(
    seq_dirs: list[Path], frame_step: int = 4, min_pixels: int = 300, progress: bool = True, depth: str = "stereo"
) -> dict:
    """Per class: the median offset of ``centroid`` from the true centre in the target frame (all
    views and per view azimuth bin) and in the viewing frame; ``depth``: stereo | gt."""
    per: dict[int, list[tuple]] = {}
    for c_id, c, P, R, cam, _, _ in _samples(seq_dirs, frame_step, min_pixels, depth, progress):
        per.setdefault(c_id, []).append((R.T @ (c - P), view_frame(P, cam) @ (c - P), view_azimuth(R, P, cam)))
    out = {}
    for c, v in sorted(per.items()):
        tgt = np.array([x[0] for x in v])
        view = np.array([x[1] for x in v])
        az = np.array([x[2] for x in v])
        bins = np.floor((az % (2 * np.pi)) / (2 * np.pi / AZIMUTH_BINS) + 0.5).astype(int) % AZIMUTH_BINS
        by_bin = []
        for b in range(AZIMUTH_BINS):  # bin b is centred on azimuth b * 45 deg
            sel = bins == b
            enough = sel.sum() >= MIN_BIN_SAMPLES
            by_bin.append([round(float(x), 3) for x in np.median(tgt[sel], 0)] if enough else None)
        out[str(c)] = {
            "name": fmt.CLASSES.get(c, str(c)),
            "offset_m": [round(float(x), 3) for x in np.median(tgt, 0)],  # median: robust to occluded views
            "spread_m": [round(float(x), 3) for x in tgt.std(0)],
            "view_offset_m": [round(float(x), 3) for x in np.median(view, 0)],
            "view_spread_m": [round(float(x), 3) for x in view.std(0)],
            "azimuth_offsets_m": by_bin,
            "samples": int(len(tgt)),
        }
    return out


def evaluate_centres(
    seq_dirs: list[Path],
    offsets: dict,
    depth: str = "gt",
    heading: str = "moving",
    frame_step: int = 3,
    min_pixels: int = 50,
) -> dict:
    """Per-frame error of the centre model (``centroid`` + ``corrected_centre``) against the true
    centres, on ground-truth masks, without any filtering: what the shape model alone allows.
    heading: gt (every ground vehicle's true heading), moving (the velocity of moving ones, as
    SLAM), none."""
    if heading not in ("gt", "moving", "none"):
        raise ValueError(f"heading must be gt, moving or none, got {heading!r}")
    errs: dict[int, list[float]] = {}
    for c_id, c, P, R, cam, v, moving in _samples(seq_dirs, frame_step, min_pixels, depth, False):
        vel = {"gt": R[:, 0] * 5.0, "moving": v if moving else None, "none": None}[heading]
        e = float(np.linalg.norm(corrected_centre(c, c_id, offsets, vel, cam) - P))
        errs.setdefault(c_id, []).append(e)
    allv = np.concatenate([np.array(v) for v in errs.values()]) if errs else np.zeros(0)
    return {
        "views": int(len(allv)),
        "rmse_m": float(np.sqrt(np.mean(allv**2))) if len(allv) else None,
        "median_m": float(np.median(allv)) if len(allv) else None,
        "per_class_rmse_m": {int(k): float(np.sqrt(np.mean(np.square(v)))) for k, v in sorted(errs.items())},
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m perception.slam.shapes", description=__doc__.split("\n\n")[0])
    p.add_argument("--data", help="dataset of `bfm dataset` to learn from (its train split is used)")
    p.add_argument("--out", default=str(DEFAULT_OFFSETS))
    p.add_argument("--sequences", type=int, default=0, help="use only the first N training sequences (0 = all)")
    p.add_argument("--frame-step", type=int, default=4)
    p.add_argument("--depth", choices=("stereo", "gt"), default="stereo", help="depth the centres are measured on")
    p.add_argument("--evaluate", nargs="+", metavar="SEQ", help="instead: score the centre model on these sequences")
    p.add_argument("--offsets", default=str(DEFAULT_OFFSETS), help="with --evaluate: the offsets file to score")
    p.add_argument("--heading", choices=("gt", "moving", "none"), default="moving", help="with --evaluate")
    a = p.parse_args(argv)
    if a.evaluate:
        if not Path(a.offsets).exists():
            p.error(f"--offsets {a.offsets}: no such file (learn one with --data DIR --out PATH)")
        offsets = load_offsets(a.offsets)
        r = evaluate_centres([Path(x) for x in a.evaluate], offsets, a.depth, a.heading, a.frame_step)
        per = ", ".join(f"{fmt.CLASSES.get(c, c)} {v:.2f}" for c, v in r["per_class_rmse_m"].items())
        print(
            f"centre model ({a.depth} depth, heading {a.heading}) on {r['views']} views: RMSE {r['rmse_m']:.2f} m, "
            f"median {r['median_m']:.2f} m; per class: {per}"
        )
        return 0
    if not a.data:
        p.error("give --data DIR to learn offsets, or --evaluate SEQ... to score them")
    try:
        seqs = train_sequences(a.data, a.sequences)
    except ValueError as e:
        p.error(str(e))
    classes = learn_offsets(seqs, a.frame_step, depth=a.depth)
    blob = {
        "what": "median offset of the visible-point centre (perception.slam.objects.centroid) from the target's "
        "centre per class: in the target frame (x forward, y left, z up) over all views and per bin of view "
        "azimuth (bin b centred on b*45 deg, 0 = seen from the front), and in the viewing frame (along the "
        "horizontal ray, left, up)",
        "depth": a.depth,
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
