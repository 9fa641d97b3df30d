"""Sub-pixel correction of semi-global matching, learned on generated data.

OpenCV's SGBM reports disparities in 1/16 px steps from a parabola through three matching costs,
which pulls them toward whole pixels (pixel locking): at ORB keypoints of generated scenes beyond
20 px of disparity the error, ground truth minus SGM, is +0.26 px for the steps 2-3/16 above a
whole pixel and -0.09 px for 11-12/16, and the curve has the same shape on the training scenario
and on the four benchmark scenarios. Near the camera it does not average out: keypoints beyond 20
px (nearer than 7.6 m) came out 0.19-0.29 % too deep on all 16 sequences of the evaluation set
(4 seeds of each benchmark scenario), and a stereo camera that sees the ground too deep moves too
far: three quarters of the ATE of `default` was scale (0.027 m; 0.007 m after a similarity
alignment). Both measured against the ground truth with throwaway scripts; the ATE with and
without the table: `bfm bench ... --variants "full (GT priors)" "no sub-pixel table"`.

The correction is a table: for each disparity range and each of the 16 sub-pixel steps, the
median error at background keypoints of training sequences, added to SGM's disparity. It is
applied from ``min_disparity_px`` (10 px) up: in 2-5 px the error depends on the scene more than
on the step (keypoints there were 1-3 % too near before and 0.4-2.7 % too far after a table
learned at those disparities).

`python -m perception.stereo.subpixel --data DIR --out PATH` learns it from the sequences of a
`bfm dataset --modalities full` folder (they need cam1, depth and instance images).
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

DEFAULT_SUBPIXEL = Path(__file__).resolve().parents[2] / "assets" / "models" / "sgm_subpixel.json"
STEPS = 16  # SGBM's disparity is fixed point with 4 fractional bits


@dataclass(frozen=True)
class SubpixelTable:
    """``offsets[r, s]`` (px) is added to an SGM disparity in range r (``edges[r]`` to
    ``edges[r + 1]``, the last range open) whose fractional part is s / 16."""

    edges: tuple[float, ...]
    offsets: np.ndarray
    sgm: dict  # the SGMParams.to_dict() it was learned for
    samples: np.ndarray | None = None  # keypoints behind each entry

    def __post_init__(self):
        off = np.asarray(self.offsets, np.float32)
        if off.shape != (len(self.edges), STEPS):
            raise ValueError(f"offsets must be {len(self.edges)}x{STEPS} (one row per range), got {off.shape}")
        if list(self.edges) != sorted(self.edges) or self.edges[0] <= 0:
            raise ValueError(f"edges must be positive and increasing, got {self.edges}")
        object.__setattr__(self, "offsets", off)

    @property
    def min_disparity_px(self) -> float:
        return float(self.edges[0])

    def apply(self, d: np.ndarray) -> np.ndarray:
        """The corrected copy of an SGM disparity map (px; values below the first edge, invalid
        ones included, are left as they are)."""
        d = np.asarray(d, np.float32)
        on = d >= self.edges[0]
        r = np.searchsorted(np.asarray(self.edges, np.float32), d[on], side="right") - 1
        s = np.rint((d[on] % 1.0) * STEPS).astype(np.int64) % STEPS
        out = d.copy()
        out[on] = d[on] + self.offsets[r, s]
        return out

    def to_json(self) -> dict:
        return {
            "edges_px": list(map(float, self.edges)),
            "offsets_px": np.round(self.offsets.astype(float), 5).tolist(),
            "samples": None if self.samples is None else np.asarray(self.samples).astype(int).tolist(),
            "sgm": self.sgm,
        }

    @classmethod
    def from_json(cls, d: dict) -> SubpixelTable:
        samples = d.get("samples")
        return cls(
            tuple(float(e) for e in d["edges_px"]),
            np.asarray(d["offsets_px"], np.float32),
            dict(d["sgm"]),
            None if samples is None else np.asarray(samples),
        )


def load_table(path: str | Path) -> SubpixelTable:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(
            f"{path}: no sub-pixel table there; learn one with `python -m perception.stereo.subpixel --data DIR "
            f"--out {path}` or pass subpixel=None for SGM's own disparities"
        )
    try:
        return SubpixelTable.from_json(json.loads(path.read_text()))
    except (KeyError, TypeError, ValueError, json.JSONDecodeError) as e:
        raise ValueError(f"{path}: not a sub-pixel table ({e}); relearn it (perception.stereo.subpixel)") from e


def fit_table(
    sgm_d: np.ndarray,
    true_d: np.ndarray,
    edges: tuple[float, ...] = (10.0, 20.0),
    sgm: dict | None = None,
    min_samples: int = 50,
    trim_px: float = 1.0,
) -> SubpixelTable:
    """The table of median errors (true - SGM) per range and sub-pixel step. Errors more than
    ``trim_px`` from their entry's median (mismatches) are left out; an entry with fewer than
    ``min_samples`` keypoints gets no correction."""
    sgm_d, true_d = np.asarray(sgm_d, float), np.asarray(true_d, float)
    if sgm_d.shape != true_d.shape:
        raise ValueError(f"sgm_d and true_d differ in shape: {sgm_d.shape} vs {true_d.shape}")
    off = np.zeros((len(edges), STEPS))
    n = np.zeros((len(edges), STEPS), int)
    r = np.searchsorted(np.asarray(edges), sgm_d, side="right") - 1
    s = np.rint((sgm_d % 1.0) * STEPS).astype(np.int64) % STEPS
    e = true_d - sgm_d
    for i in range(len(edges)):
        for j in range(STEPS):
            q = e[(r == i) & (s == j)]
            if len(q) < min_samples:
                continue
            q = q[np.abs(q - np.median(q)) < trim_px]
            if len(q) >= min_samples:
                off[i, j], n[i, j] = float(np.median(q)), len(q)
    return SubpixelTable(tuple(float(x) for x in edges), off, dict(sgm or {}), n)


def keypoint_samples(seq_dirs: list[Path], frame_step: int = 4, orb_features: int = 1500, progress: bool = False):
    """(SGM disparity, true disparity) at the ORB keypoints of the background (instance 0) with
    a ground-truth depth, every ``frame_step``-th frame of each sequence; and the SGM params."""
    import cv2

    from perception.stereo.sgm import SGMStereo
    from sim import format as fmt

    orb = cv2.ORB_create(nfeatures=orb_features)
    rows, params = [], None
    for n, sd in enumerate(seq_dirs):
        seq = fmt.Sequence(sd)
        missing = [m for m in ("cam1/rgb", "cam0/depth", "cam0/instance") if m not in seq.modalities]
        if missing:
            raise ValueError(
                f"{sd}: the sequence has no {', '.join(missing)}; make the data with `bfm dataset --modalities full`"
            )
        st = SGMStereo(seq.meta.K[0, 0], seq.meta.baseline_m, subpixel=None)
        params = st.params.to_dict()
        fb = seq.meta.K[0, 0] * seq.meta.baseline_m
        for k in range(0, seq.n, frame_step):
            left = seq.rgb(k, 0)
            d = st.disparity(left, seq.rgb(k, 1))
            z, lab = seq.depth_m(k), seq.instance(k)
            kps = orb.detect(cv2.cvtColor(left, cv2.COLOR_RGB2GRAY), None)
            if not kps:
                continue
            ij = np.rint(np.array([p.pt for p in kps])).astype(int)
            ds, zs, tg = d[ij[:, 1], ij[:, 0]], z[ij[:, 1], ij[:, 0]], lab[ij[:, 1], ij[:, 0]]
            ok = (ds >= 0.5) & (zs > 0) & (tg == 0)
            rows.append(np.column_stack([ds[ok], fb / zs[ok]]))
        if progress:
            print(f"\r{n + 1}/{len(seq_dirs)} sequences", end="", file=sys.stderr, flush=True)
    if progress:
        print(file=sys.stderr)
    A = np.concatenate(rows) if rows else np.zeros((0, 2))
    return A[:, 0], A[:, 1], params


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m perception.stereo.subpixel", description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", required=True, help="a `bfm dataset --modalities full` folder (its train split is used)")
    ap.add_argument("--out", default=str(DEFAULT_SUBPIXEL))
    ap.add_argument("--frame-step", type=int, default=4)
    ap.add_argument("--edges", type=float, nargs="+", default=[10.0, 20.0], help="disparity ranges (px)")
    a = ap.parse_args(argv)
    root = Path(a.data)
    split = root / "train" if (root / "train").is_dir() else root
    seqs = sorted(p for p in split.iterdir() if (p / "meta.json").is_file()) if split.is_dir() else []
    if not seqs:
        hint = f"make them with `bfm dataset --modalities full --out {root}`"
        print(f"error: no sequences in {split}; {hint}", file=sys.stderr)
        return 2
    try:
        sgm_d, true_d, params = keypoint_samples(seqs, a.frame_step, progress=True)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    table = fit_table(sgm_d, true_d, tuple(a.edges), params)
    out = table.to_json()
    out["data"] = {"folder": str(root), "sequences": [p.name for p in seqs], "frame_step": a.frame_step}
    out["command"] = "python -m perception.stereo.subpixel " + " ".join(argv if argv is not None else sys.argv[1:])
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(out, indent=1) + "\n")
    on = sgm_d >= table.min_disparity_px
    before = np.median(true_d[on] - sgm_d[on]) if on.any() else float("nan")
    after = np.median(true_d[on] - table.apply(sgm_d.astype(np.float32))[on]) if on.any() else float("nan")
    used = f"{int(on.sum())} from {table.min_disparity_px:g} px"
    print(f"{len(sgm_d)} keypoints ({used}): median error {before:+.3f} -> {after:+.3f} px")
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
