"""Whole-body target models: a learned occupancy template per class, fitted to each mask and its
depth by render-and-compare.

What the camera sees of a target is its near surface, clipped by occluders and the image border.
The centre of those points (objects.centroid, corrected by the offsets of shapes.py) misses the
target's centre by about a metre: a tank's gun swings the visible box, a half-hidden truck shows
only its cab. This module places the class's whole body instead:

- **Learning** (``learn_templates``): the surface points of every training view of a class (ground
  truth masks, depth and target poses of the training split) are binned into voxels of the target
  frame (x forward, y left, z up; the origin is the target's centre); a voxel and its mirror image
  across the x-z plane pool their views. Counting also the views whose rays pass through a voxel
  to something farther (space carving), a voxel occupied in at least 70 % of the views that see it
  is the body; one occupied in 3-70 % was swept by a moving part (a turret's gun, a launcher's
  rack) and joins only the envelope the mask may fill.
- **Fitting** (``fit_body``): for a candidate centre and heading the template is rendered into a
  grid of cells over the mask (about 1.5 voxels a cell; z-buffer). Three residuals, in metres:
  mask cells the envelope does not cover pull the body (silhouette coverage); body cells where the
  camera sees past it (free space: farther background or sky) push it back; mask cells the body
  covers compare the measured depth with the body's front surface. Cells the camera cannot judge
  (behind an occluder, outside the image) constrain nothing, so a target cut by the image border
  or a ruin is placed by what is visible. Damped Gauss-Newton steps on the groups' robust means.
  Without a known heading (a parked target) ``HeadingSearch`` screens headings over frames,
  12 around the circle and then 5 around the best, and keeps the best. Far off, where the
  stereo errs by metres along the ray, a heading may be judged by its outline alone instead
  (``shape_cost``: the body tried along the ray for the best fit of its silhouette).
- **Slewing parts** (``SLEWING_CLASSES``: the tank): a parked tank's turret slews, so its gun may
  point anywhere round the turret's pivot, while the template learned it mostly ahead. For a
  target tested static, the gun's overhang is swung round the pivot into a disc of the envelope
  (``BodyTemplate.fanned``): the gun's pixels no longer pull the hull toward the gun's heading.
  The hull alone is nearly the same after a half turn; the gun's direction in each view
  (``slew_direction``) tells the front from the back, as a parked tank's gun points into its
  front half.

Per-frame centre error on GT masks against the centroid model (``--evaluate``, true headings,
every 3rd frame): with GT depth default 1.41 -> 0.47 m, convoy 0.77 -> 0.13 m, urban 1.41 ->
0.28 m; with the stereo depth SLAM uses, what is left is mostly the depth along the viewing ray
(convoy: 0.17 m on each mask's best disparity plane of the GT depth, ``--depth plane``; 0.97 m on
the stereo planes, ``--depth stereo``).

    python -m perception.slam.bodies --data runs/data/shapes-v1          # learn, writes assets/models/
    python -m perception.slam.bodies --evaluate runs/cache/convoy-*      # score per-frame centres

Learning uses the training split only; the templates are small (a few thousand voxels a class).
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import cv2
import numpy as np

from perception.slam import zbuffer
from perception.slam.objects import _nonzero
from sim.geometry import rpy_to_rot

DEFAULT_TEMPLATES = Path(__file__).resolve().parents[2] / "assets" / "models" / "target_templates.json"
VOXEL_M = 0.1
MIN_HITS = 3  # views a voxel must be seen in
# share of the views that see a voxel where it is occupied, for the body. Per-frame centre RMSE
# on GT depth when it was chosen (before the damped steps), default / convoy / urban / air-threat:
# 0.5 -> 0.38 / 0.11 / 0.44 / 0.48 m, 0.7 -> 0.38 / 0.11 / 0.34 / 0.47 m, 0.85 -> 0.35 / 0.13 /
# 0.56 / 0.45 m
MIN_OCCUPANCY = 0.7
# below MIN_OCCUPANCY but above this: swept by a moving part (a gun, a rack). With 0.1 the raised
# rack of a parked launcher was not in the envelope and pulled the fit up: default's launcher
# 1.62 -> 0.34 m with 0.03
MIN_SWEPT = 0.03
CARVE_MARGIN_M = 0.3  # a ray passing this far beyond a voxel sees it empty
OUTLIER_M = 1.5  # silhouette mismatches farther from the body than this are not its own
SCREEN_ITERATIONS = 6  # per heading hypothesis (with 3 the parked launcher of default came out 180 deg off)
# a fit's cost: the silhouette's mismatched cells per mask cell + this x the depth residual's RMS
# over the body's radius (SlamConfig.body_depth_weight; what it decides is the heading search's
# choice and the half-turn, mirror and rebase checks, not where a fit goes). Session 31, over four
# phases of the heading grid (`python -m eval.draws --draw heading_phase_deg=0,7.5,15,22.5`, the
# 24 sequences), target RMSE median / mean: GT priors 0.530 / 0.612 m with 1, 0.506 / 0.602 with
# 0.5 (the draws' medians 0.361-0.638 -> 0.479-0.549 m), 0.537 / 0.622 with 0.25, 0.724 / 0.769
# with 2 at phase 0 alone; learned priors 0.689 / 0.825 -> 0.588 / 0.819 m (README)
DEPTH_WEIGHT = 0.5
# the fit's cells are this many template voxels wide (the template thinned to match). Per-frame
# centre RMSE on GT depth (--evaluate --depth gt, default / convoy / urban): 1 -> 0.37 / 0.11 /
# 0.29 m, 1.5 -> 0.47 / 0.13 / 0.28 m, 2 -> 0.48 / 0.18 / 0.37 m. `bfm slam` on default (GT
# priors): body fit 40.7 / 27.1 / 20.5 ms per frame, target RMSE 0.65 / 0.74 / 0.74 m; 1.5 keeps
# SLAM above 10 frames/s
CELL_VOXELS = 1.5
PAD_M = 2.5  # the fit's grid leaves room for a start this far off (beyond it: unknown)
# shape_cost: the places along the ray it tries, this far either side of the fit's centre, this
# far apart (m)
SHAPE_REACH_M = 6.0
SHAPE_STEP_M = 0.5
#: classes whose top part slews about the vertical over the body: a tank's turret and gun. What
#: the template's swept voxels hold beyond the body's length (the gun, at rest ahead) is swung
#: round the pivot into a disc of the envelope, and the part's direction in each frame
#: (``slew_direction``) tells the target's front from its back: a parked tank's gun points into
#: its front half (the simulator slews it about an offset of up to 29 deg). Target RMSE with GT
#: priors (60 frames; seeds 10 / 11 / 12 and the preset's), before -> the disc alone -> the disc
#: and the front vote: default 0.89 / 0.95 / 0.51 / 0.35 -> 0.84 / 0.43 / 0.49 / 0.36 -> 0.86 /
#: 0.42 / 0.49 / 0.36 m, convoy 1.38 / 0.46 / 0.66 / 0.33 -> 1.51 / 1.30 / 0.36 / 0.41 -> 0.91 /
#: 0.49 / 0.43 / 0.41 m; urban and air-threat (no parked tank) unchanged
SLEWING_CLASSES = frozenset({2})
SLEW_VOTE = True  # the gun's direction turns the heading round (False: the disc alone)
# a direction counts only where this share of its line of samples is seen on the mask beyond the
# body: with 3 samples, a hull's edge gave default seed 12's tank a wrong vote and a half turn
SLEW_MIN_SHARE = 0.5


@dataclass
class Slew:
    """A part that slews about the vertical through (pivot_x, 0) of the target frame: its
    overhang reaches from r_in to r_out (m) from the pivot at height z (z_range: its voxels')."""

    pivot_x: float
    z: float
    z_range: tuple[float, float]
    r_in: float
    r_out: float


@dataclass
class BodyTemplate:
    class_id: int
    voxel_m: float
    points: np.ndarray  # (N, 3) centres of the occupied voxels in the target frame, m
    swept: np.ndarray | None = None  # (M, 3) voxels only sometimes occupied (moving parts' sweep)

    @cached_property
    def envelope(self) -> np.ndarray:
        """Every voxel the body may occupy."""
        return self.points if self.swept is None or not len(self.swept) else np.vstack([self.points, self.swept])

    def coarse(self, factor: float) -> BodyTemplate:
        """The template on voxels ``factor`` times as large (one point per occupied coarse voxel)."""
        if factor <= 1:
            return self
        cache = self.__dict__.setdefault("_coarse", {})
        if factor not in cache:
            s = self.voxel_m * factor

            def thin(P):
                if P is None or not len(P):
                    return P
                return (np.unique(np.floor(P / s), axis=0) + 0.5) * s

            cache[factor] = BodyTemplate(self.class_id, s, thin(self.points), thin(self.swept))
            cache[factor].__dict__["slew"] = self.slew
        return cache[factor]

    @cached_property
    def radius_m(self) -> float:
        return float(np.linalg.norm(self.envelope, axis=1).max()) if len(self.points) else 0.0

    @cached_property
    def slew(self) -> Slew | None:
        """The slewing part of a class in SLEWING_CLASSES, from the swept voxels beyond the
        body's length (None for other classes or when there are none)."""
        if self.class_id not in SLEWING_CLASSES or self.swept is None or not len(self.swept) or not len(self.points):
            return None
        x0, x1 = float(self.points[:, 0].min()), float(self.points[:, 0].max())
        S = self.swept
        over = S[(S[:, 0] > x1 + 1.5 * self.voxel_m) | (S[:, 0] < x0 - 1.5 * self.voxel_m)]
        if len(over) < 3:
            return None
        pivot = 0.5 * (x0 + x1)  # on the body's long axis, halfway along it
        r = np.hypot(over[:, 0] - pivot, over[:, 1])
        return Slew(
            pivot_x=pivot,
            z=float(np.median(over[:, 2])),
            z_range=(float(over[:, 2].min()), float(over[:, 2].max())),
            r_in=float(np.abs(self.points[:, 1]).max()) + self.voxel_m,
            r_out=float(r.max()),
        )

    def fanned(self) -> BodyTemplate:
        """The template with its slewing part's overhang swung round the pivot: a disc of the
        envelope at the part's height (itself when the class has no slewing part)."""
        sl = self.slew
        if sl is None:
            return self
        if "_fanned" not in self.__dict__:
            s = self.voxel_m
            g = np.arange(-sl.r_out, sl.r_out + s / 2, s)
            X, Y = np.meshgrid(g + sl.pivot_x, g)
            disc = np.hypot(X - sl.pivot_x, Y) <= sl.r_out
            zs = np.arange(sl.z_range[0], sl.z_range[1] + s / 2, s)
            n = int(disc.sum())
            fan = np.column_stack([np.tile(X[disc], len(zs)), np.tile(Y[disc], len(zs)), np.repeat(zs, n)])
            swept = np.unique(np.round(np.vstack([self.swept, fan]) / s - 0.5), axis=0)
            t = BodyTemplate(self.class_id, s, self.points, (swept + 0.5) * s)
            t.__dict__["slew"] = sl
            self.__dict__["_fanned"] = t
        return self.__dict__["_fanned"]


def rot_z(yaw: float) -> np.ndarray:
    """Rotation about the world z axis by yaw (rad)."""
    return rpy_to_rot(0.0, 0.0, yaw)


# --------------------------------------------------------------------------- files
def save_templates(path: str | Path, templates: dict[int, BodyTemplate], extra: dict) -> None:
    blob = dict(extra)
    blob["classes"] = {
        str(c): {
            "voxel_m": t.voxel_m,
            # integer voxel coordinates: the file stays small and exact
            "voxels": np.round(t.points / t.voxel_m - 0.5).astype(int).tolist(),
            "swept_voxels": np.round((t.swept if t.swept is not None else np.zeros((0, 3))) / t.voxel_m - 0.5)
            .astype(int)
            .tolist(),
        }
        for c, t in sorted(templates.items())
    }
    Path(path).write_text(json.dumps(blob, separators=(",", ":")) + "\n")


def load_templates(path: str | Path | None = DEFAULT_TEMPLATES) -> dict[int, BodyTemplate]:
    """{class id: template}; empty when the file is absent."""
    if path is None or not Path(path).exists():
        return {}
    blob = json.loads(Path(path).read_text())
    out = {}
    for k, v in blob["classes"].items():
        s = float(v["voxel_m"])
        out[int(k)] = BodyTemplate(
            int(k),
            s,
            (np.asarray(v["voxels"], float).reshape(-1, 3) + 0.5) * s,
            (np.asarray(v.get("swept_voxels", []), float).reshape(-1, 3) + 0.5) * s,
        )
    return out


# --------------------------------------------------------------------------- learning
def _view_points(mask: np.ndarray, depth: np.ndarray, K: np.ndarray, T_w_c: np.ndarray) -> np.ndarray:
    ys, xs = np.nonzero(mask & (depth > 0))
    z = depth[ys, xs]
    P = np.column_stack([(xs - K[0, 2]) / K[0, 0] * z, (ys - K[1, 2]) / K[1, 1] * z, z])
    return P @ T_w_c[:3, :3].T + T_w_c[:3, 3]


def _project(P_w: np.ndarray, K: np.ndarray, T_w_c: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pixel u, v and depth z of world points."""
    Pc = (P_w - T_w_c[:3, 3]) @ T_w_c[:3, :3]
    z = Pc[:, 2]
    zs = np.where(z > 1e-6, z, np.nan)
    return K[0, 0] * Pc[:, 0] / zs + K[0, 2], K[1, 1] * Pc[:, 1] / zs + K[1, 2], z


def _views(seq_dirs: list[Path], frame_step: int, min_pixels: int, progress: bool):
    """(class id, mask, depth, K, T_world_cam, target pose T_world_target) of each training view."""
    from sim import format as fmt
    from sim.geometry import quat_to_rot

    it = seq_dirs
    if progress:
        from tqdm import tqdm

        it = tqdm(seq_dirs, unit="seq", desc="templates", file=sys.stderr)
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
                Tt = np.eye(4)
                Tt[:3, :3] = quat_to_rot(np.array([obj["qw"][k], obj["qx"][k], obj["qy"][k], obj["qz"][k]]))
                Tt[:3, 3] = [obj["x"][k], obj["y"][k], obj["z"][k]]
                yield cls[iid], inst == iid, depth, seq.meta.K, T[f], Tt


def learn_templates(views, voxel_m: float = VOXEL_M) -> tuple[dict[int, BodyTemplate], dict]:
    """Templates per class, and per-class statistics (views, voxels), from ground-truth views:
    ``views()`` gives a fresh iterator of (class id, mask, depth (m, 0 = sky), K, T_world_cam,
    T_world_target) each time it is called (the views are read twice: hits, then carving)."""
    hits: dict[int, dict[tuple, int]] = {}
    nviews: dict[int, int] = {}
    for c, mask, depth, _K, T, Tt in views():
        P = (_view_points(mask, depth, _K, T) - Tt[:3, 3]) @ Tt[:3, :3]
        keys, n = np.unique(np.floor(P / voxel_m).astype(np.int32), axis=0, return_counts=True)
        h = hits.setdefault(c, {})
        for key in map(tuple, keys):  # one hit per view and voxel
            h[key] = h.get(key, 0) + 1
        nviews[c] = nviews.get(c, 0) + 1
    # the units are symmetric about their x-z plane: a voxel and its mirror (y -> -y) pool their views
    for c, h in hits.items():
        hits[c] = {k: n + h.get((k[0], -k[1] - 1, k[2]), 0) for k, n in h.items()}
        for k, n in list(hits[c].items()):
            hits[c].setdefault((k[0], -k[1] - 1, k[2]), n)
    cand = {c: np.array([k for k, n in h.items() if n >= MIN_HITS], np.int32).reshape(-1, 3) for c, h in hits.items()}
    nhit = {c: np.array([hits[c][tuple(k)] for k in cand[c]], float) for c in cand}
    empty = {c: np.zeros(len(cand[c])) for c in cand}
    for c, _mask, depth, K, T, Tt in views():
        if not len(cand[c]):
            continue
        Pw = ((cand[c] + 0.5) * voxel_m) @ Tt[:3, :3].T + Tt[:3, 3]
        u, v, z = _project(Pw, K, T)
        H, W = depth.shape
        ok = np.isfinite(u) & (u > -0.5) & (u < W - 0.5) & (v > -0.5) & (v < H - 0.5)
        ui, vi = np.round(u[ok]).astype(int), np.round(v[ok]).astype(int)
        d = depth[vi, ui]
        seen_past = (d == 0) | (d > z[ok] + CARVE_MARGIN_M)
        empty[c][np.flatnonzero(ok)[seen_past]] += 1
    out, stats = {}, {}
    for c in sorted(cand):
        index = {tuple(k): i for i, k in enumerate(cand[c])}
        mirror = np.array([index[(k[0], -k[1] - 1, k[2])] for k in cand[c]], np.int64)
        occ = nhit[c] / np.maximum(nhit[c] + empty[c] + empty[c][mirror], 1)
        keep = occ >= MIN_OCCUPANCY
        swept = ~keep & (occ >= MIN_SWEPT)
        out[c] = BodyTemplate(c, voxel_m, (cand[c][keep] + 0.5) * voxel_m, (cand[c][swept] + 0.5) * voxel_m)
        stats[c] = {"views": nviews[c], "voxels": int(keep.sum()), "swept": int(swept.sum())}
    return out, stats


# --------------------------------------------------------------------------- fitting
@dataclass
class BodyFit:
    centre: np.ndarray  # world, m
    yaw: float  # rad, world
    cost: float  # silhouette mismatch per mask cell + depth residual (m): lower is better
    iterations: int
    touched: bool = True  # the body's image covered some of the mask (False: it never reached it)


class HeadingSearch:
    """The heading of a target that does not move, found over frames: each frame's fit screens
    ``per_frame`` of the candidate headings in turn (``fit_body(..., search=self)``) and adds
    their costs here, then goes on from the heading of the lowest mean cost so far. Candidates:
    ``n`` headings around the circle from ``start``; once each was screened ``rounds`` times, five
    around the best at a quarter of the spacing; once those were screened as often, the best is
    kept (``done``, ``best``).

    What limits it (session 7, throwaway scripts on the 16 evaluation sequences, GT masks and
    stereo depth): with the true camera poses and all 12 headings fitted on every 3rd frame, each
    start putting the body's middle at the same place, a parked tank's best heading over the frames
    was still 40-60 deg off on 3 of 5 sequences (with 12 iterations a fit instead of 6, 120-175 deg
    off on 3); the launchers, helicopters, jeeps and transports came out within 20 deg. A parked
    tank's turret slews 40-90 deg about an offset of up to 29 deg and its gun is 2-4 px thick, so
    its silhouette says little of the hull's heading, and its centre (the middle of its box with
    the gun) is 1.4 m ahead of the hull's. Tried and not kept: a frame + heading cost model fitted
    by median polish, with the best heading re-checked against its half turn every 3rd frame (two
    tanks right, a truck 90 deg off: target RMSE over the 12 ground sequences 0.83 -> 0.86 m
    mean); the centre averaged over the headings by their evidence (worse where the heading was
    right); a distance-weighted silhouette cost. Session 8, the 12 ground sequences with GT
    priors (mean target RMSE 0.83 m): screening on SGM's own depth where it covers 80 % of the
    mask instead of the refined disparity plane, which flattens the shape (0.76 m), the sum of
    both screenings' costs (0.75 m), twice as many rounds (0.79 m), with the mask's 2 px rim left
    out of SGM's depth (worse on urban seed 10); each moved single targets both ways (default's
    tanks 1.85 / 2.45 -> 0.86 / 0.81 m with SGM's depth, urban seed 10's truck 0.29 -> 2.44 m),
    so none was kept. The footprint of a parked tank's points over its frames, with the true
    poses, gives the hull's axis within 1 deg on ground-truth depth; on SGM's, within 6 deg on
    default's woodland but 40-80 deg off on convoy's desert, where SGM has depth on 1-10 % of a
    tank's pixels. Session 9: with the true heading of every parked target (an oracle) the 12
    ground sequences' mean target RMSE is 0.60 m (seed medians default 0.44, urban 0.40, convoy
    0.43 m), so the heading is most of what is left. The template had learned the gun only
    ahead; swung round the pivot (``BodyTemplate.fanned``), with the gun's direction telling
    front from back, the mean is 0.73 m. Tried and not kept: the gun's overhang aimed at the
    direction ``slew_direction`` found in each frame instead of the disc (0.82 m: every heading
    then explains the gun), 4 and 8 rounds with the disc (0.76, 0.79 m), all 12 headings screened
    in the same frames for 2 or 6 rounds (0.80, 0.81 m), the depth term of the cost weighted 2, 0.5
    or 0.25 (0.76, 0.70, 0.80 m; 0.5 put default seed 10's tank right and convoy seed 11's and the
    preset default's off). What remains: a hull's
    axis 30-60 deg off (default seed 10, convoy seed 10) and targets hidden by walls but for
    100-300 pixels (urban), whose stereo depth is metres short."""

    def __init__(self, n: int = 12, per_frame: int = 4, rounds: int = 2, start: float = 0.0):
        self.spacing = 2 * np.pi / n
        self.per_frame, self.rounds = per_frame, rounds
        self.fine = False
        self.front = np.zeros(2)  # evidence-weighted sum of the slewing part's world directions
        self.px = 0  # the largest mask (pixels) screened (kept by the caller)
        self.whole = False  # whether a view it screened was whole, not cut by the image border (the caller's)
        self.coarse = -1  # index of the coarse round's best, once it is done
        self._start((np.array(heading_yaws(n)) + start) % (2 * np.pi))

    def add_front(self, yaw: float, weight: float) -> None:
        """One view's direction (world yaw) of the slewing part (``slew_direction``)."""
        self.front += weight * np.array([np.cos(yaw), np.sin(yaw)])

    def _start(self, yaws: np.ndarray) -> None:
        self.yaws = yaws
        self.sum = np.zeros(len(yaws))
        self.count = np.zeros(len(yaws), int)
        self._next = 0

    def take(self) -> np.ndarray:
        """Indices (into ``yaws``) of the headings to screen this frame."""
        n = len(self.yaws)
        idx = (self._next + np.arange(min(self.per_frame, n))) % n
        self._next = int(idx[-1] + 1) % n
        return idx

    def add(self, idx: np.ndarray, costs: np.ndarray) -> None:
        np.add.at(self.sum, idx, costs)
        np.add.at(self.count, idx, 1)
        if not self.fine and (self.count >= self.rounds).all():
            self.fine = True
            self.coarse = int(np.argmin(self.sum / self.count))  # the coarse round's best candidate
            self._start(self.best + self.spacing / 4 * np.arange(-2, 3))

    @property
    def done(self) -> bool:
        return self.fine and bool((self.count >= self.rounds).all())

    @property
    def best(self) -> float:
        """The heading of the lowest mean cost, turned half round when the slewing part's
        directions so far point behind it."""
        mean = np.where(self.count > 0, self.sum / np.maximum(self.count, 1), np.inf)
        yaw = float(self.yaws[int(np.argmin(mean))]) if np.isfinite(mean).any() else float(self.yaws[0])
        if self.front @ np.array([np.cos(yaw), np.sin(yaw)]) < 0:
            yaw = float((yaw + np.pi) % (2 * np.pi))
        return yaw


def _nearest(on: np.ndarray, at: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Row and column of the nearest `on` cell for every cell of a small boolean grid (or only for
    the cells of the boolean grid ``at``, in their row-major order)."""
    src = np.where(on, 0, 255).astype(np.uint8)
    return _nearest_cells(src, np.flatnonzero(on), None if at is None else np.flatnonzero(at))


def _nearest_cells(
    src: np.ndarray, on: np.ndarray, at: np.ndarray | None, box: tuple[int, int, int, int] | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """_nearest of the grid whose distance-transform input is ``src`` (0 on the `on` cells, 255
    elsewhere), given also the flat indices of the `on` cells and of the cells asked about (None:
    all, as grids). ``box`` (rows r0:r1, columns c0:c1, holding the `on` cells and those asked
    about): the transform runs on that part of the grid alone, the same answer at a fraction of
    the cost (a chamfer distance's shortest paths keep within the box of their two ends; tests)."""
    W = src.shape[1]
    if box is not None and at is not None:
        r0, r1, c0, c1 = box
        w = c1 - c0
        sub = np.ascontiguousarray(src[r0:r1, c0:c1])
        flat = _nearest_cells(sub, (on // W - r0) * w + on % W - c0, (at // W - r0) * w + at % W - c0)
        rows, cols = flat
        return rows + r0, cols + c0
    _, lab = cv2.distanceTransformWithLabels(src, cv2.DIST_L2, 5, labelType=cv2.DIST_LABEL_PIXEL)
    # each `on` cell's label (they are numbered in row-major order, but this does not rely on it)
    where = np.zeros(lab.max() + 1, np.int64)
    where[lab.ravel()[on]] = on
    flat = where[lab.ravel()[at] if at is not None else lab]
    return np.divmod(flat, W)


def _inverse_depth_plane(x: np.ndarray, y: np.ndarray, z: np.ndarray) -> np.ndarray:
    """The depths z (m) at image points (x, y) replaced by their least-squares plane in inverse
    depth (disparity), the model of a target's refined stereo (perception.stereo.refine); z as it
    is where there are too few points for a plane."""
    if len(z) < 6:
        return z
    A = np.column_stack([np.ones(len(z)), x - x.mean(), y - y.mean()]).astype(float)
    w = np.linalg.lstsq(A, 1.0 / z, rcond=None)[0]
    p = A @ w
    return np.where(p > 1e-6, 1.0 / np.maximum(p, 1e-6), z)


class _Scene:
    """The mask and depth around one target, on a grid of cells about a voxel wide. ``planar``:
    the depth inside the mask is one disparity plane (the refined object stereo), so a body's
    surface is compared with it through the surface's own plane over the same cells."""

    def __init__(self, mask, depth, K, T_w_c, radius_m: float, voxel_m: float, planar: bool = False):
        self.planar = planar
        self._turned: dict = {}
        ys, xs = _nonzero(mask, depth)
        self.ok = len(xs) >= 10
        if not self.ok:
            return
        z = depth[ys, xs]
        self.zmed = float(np.median(z))
        f = K[0, 0]
        self.g = g = max(1, int(np.ceil(f * voxel_m / self.zmed)))
        # room for the body where the start is off by up to PAD_M (beyond the crop = unknown)
        pad = int(np.ceil(PAD_M * f / max(self.zmed - radius_m, 1.0))) + 2 * g
        H, W = mask.shape
        x0, y0 = int(xs.min()) - pad, int(ys.min()) - pad
        wc = (int(xs.max()) + pad - x0) // g + 1
        hc = (int(ys.max()) + pad - y0) // g + 1
        # the crop, padded outside the image with 'unknown' (-1: neither target nor free space)
        D = np.full((hc * g, wc * g), -1.0, np.float32)
        M = np.zeros((hc * g, wc * g), bool)
        sx0, sy0 = max(x0, 0), max(y0, 0)
        sx1, sy1 = min(x0 + wc * g, W), min(y0 + hc * g, H)
        src = depth[sy0:sy1, sx0:sx1]
        D[sy0 - y0 : sy1 - y0, sx0 - x0 : sx1 - x0] = np.where(src > 0, src, 1e4)  # sky: infinitely far
        M[sy0 - y0 : sy1 - y0, sx0 - x0 : sx1 - x0] = mask[sy0:sy1, sx0:sx1]
        Mr = M.reshape(hc, g, wc, g)
        cnt = Mr.sum((1, 3))
        self.M = cnt * 2 >= g * g  # target cells
        # mean target depth per cell, of the mask pixels stereo gave a depth (a hole in the target's
        # disparity is not sky: as 1e4 m it made one cell's residual dominate the fit's cost)
        Mz = M & (D > 0) & (D < 1e4)
        nz = Mz.reshape(hc, g, wc, g).sum((1, 3))
        Dm = np.where(Mz, D, 0).reshape(hc, g, wc, g).sum((1, 3))
        self.Dm = np.where(nz > 0, Dm / np.maximum(nz, 1), 0.0)
        self.Mz = self.M & (nz > 0)  # target cells with a depth
        # background: the nearest depth the cell's non-target pixels see (unknown cells stay -1)
        Db = np.where(M | (D < 0), np.inf, D).reshape(hc, g, wc, g).min((1, 3))
        self.Db = np.where(np.isfinite(Db), Db, -1.0)
        self.x0, self.y0, self.hc, self.wc = x0, y0, hc, wc
        self.K, self.T = K, T_w_c
        self.nM = int(self.M.sum())
        if self.nM < 3:
            self.ok = False
            return
        ny, nx = _nearest(self.M)
        cy, cx = np.mgrid[0:hc, 0:wc]
        self.cy, self.cx = cy, cx
        # per cell, the step to the nearest target cell, and where free space may be carved
        self.toM_y, self.toM_x = cy - ny, cx - nx
        self.carvable = ~self.M & (self.Db >= 0)

    def in_camera(self, pts: np.ndarray, yaw: float) -> np.ndarray:
        """Body points (target frame) at heading ``yaw`` in this view's camera axes, far to near
        (a stable sort: the z-buffer's order for any shift): worked out once per heading, as the
        view's fits and outline costs come back to the same headings."""
        key = (id(pts), float(yaw))
        hit = self._turned.get(key)
        if hit is None:
            Qc = (pts @ rot_z(yaw).T) @ self.T[:3, :3]
            # pts is kept with it, so that its id names no other array while the view lasts
            hit = self._turned[key] = (pts, Qc[np.argsort(-Qc[:, 2], kind="stable")])
        return hit[1]

    def render(self, P_w: np.ndarray) -> np.ndarray:
        """Front depth of the points per cell (inf where none), holes of one cell closed."""
        return self.render_cam((P_w - self.T[:3, 3]) @ self.T[:3, :3])

    def render_cam(
        self, Pc: np.ndarray, far_first: bool = False, covered: bool = False, shift: np.ndarray | None = None
    ) -> np.ndarray:
        """render() of points already in the camera frame (plus ``shift``, m, where given: the
        same as adding it first); ``far_first``: they come in order of falling depth already (the
        z-buffer then needs no sort); ``covered``: only where the depth is finite (the cells the
        points cover, holes closed). Compiled (zbuffer.py): the same numbers as its numpy form."""
        Pc = np.ascontiguousarray(Pc, dtype=np.float64).reshape(-1, 3)
        s = _NO_SHIFT if shift is None else np.asarray(shift, np.float64)
        K = self.K
        draw = zbuffer.covered if covered else zbuffer.render
        args = (float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), self.x0, self.y0, self.g)
        return draw(Pc, s, *args, self.hc, self.wc, bool(far_first))

    def mismatched(self, Z: np.ndarray) -> int:
        """The outline's mismatched cells of a drawing Z of render_cam: mask cells it leaves
        uncovered, and its cells where the camera sees past it to free space."""
        return int(zbuffer.mismatched(Z, self.M, self.carvable, self.Db, CARVE_MARGIN_M))


_NO_SHIFT = np.zeros(3)
_NO_CELLS = np.zeros((0, 0), bool)  # zbuffer.classify without a swept envelope
_NO_INDEX = np.zeros(0, np.int64)


def _fit_at(
    scene: _Scene,
    tpl: BodyTemplate,
    c0: np.ndarray,
    yaw: float,
    iters: int,
    tol_m: float = 0.02,
    depth_weight: float = DEPTH_WEIGHT,
) -> BodyFit:
    K, R_wc = scene.K, scene.T[:3, :3]
    c = np.asarray(c0, float).copy()
    m_per_cell = scene.g * scene.zmed / K[0, 0]
    cost, done, touched = np.inf, 0, False
    swept, c_swept = None, None
    last, damp = None, 1.0
    # in the camera frame Q + c is Q R + (c - t) R: the body's points turn once per heading, and
    # a shift adds one depth to them all, so their order far to near (the z-buffer's) is fixed too
    Qc = scene.in_camera(tpl.points, yaw)
    Sc = scene.in_camera(tpl.swept, yaw) if tpl.swept is not None and len(tpl.swept) else None
    t_wc = scene.T[:3, 3]
    for done in range(1, iters + 1):  # noqa: B007 - the count is reported
        Z = scene.render_cam(Qc, far_first=True, shift=(c - t_wc) @ R_wc)
        # the mask must lie in the envelope (a gun may point anywhere it swept); free space must not
        # hold the occupied body
        if Sc is not None and (swept is None or np.linalg.norm(c - c_swept) > m_per_cell):
            swept, c_swept = (
                scene.render_cam(Sc, far_first=True, covered=True, shift=(c - t_wc) @ R_wc),
                c.copy(),
            )  # re-drawn per cell moved
        env = swept if Sc is not None else _NO_CELLS
        src, on, uncovered, free, both, touched, box = zbuffer.classify(
            Z, env, scene.M, scene.Mz, scene.carvable, scene.Db, CARVE_MARGIN_M
        )
        # silhouette: pull toward uncovered target cells, push out of free space (camera x right, y
        # down), Huber, and no say for cells far from the body: an unmodelled part (a raised rack)
        # or a mask that took in something else would drag it. Depth: the Huber mean of the
        # target cells drawn (compiled, zbuffer.step_residuals)
        ny = nx = _NO_INDEX
        if len(uncovered) and len(on):
            ny, nx = _nearest_cells(src, on, uncovered, box)
        Zf = Z.ravel()
        dx, dy, nsil, dz, ms = zbuffer.step_residuals(
            uncovered, ny, nx, free, scene.toM_y.ravel(), scene.toM_x.ravel(), both, scene.Dm.ravel(), Zf,
            scene.wc, m_per_cell, max(2 * m_per_cell, 0.2), OUTLIER_M,
        )  # fmt: skip
        if len(both) and scene.planar:
            # the measured depth is one plane over the mask: so is what the cost compares it with
            cx, cy = scene.cx.ravel()[both], scene.cy.ravel()[both]
            ms = float(np.mean((scene.Dm.ravel()[both] - _inverse_depth_plane(cx, cy, Zf[both])) ** 2))
        depth_cost = (float(np.sqrt(ms)) if len(both) else 1.0) / max(tpl.radius_m, 1.0)
        cost = nsil / scene.nM + depth_weight * depth_cost
        # one Gauss-Newton step on the groups' means: the silhouette moves the body across the view
        # (camera x, y), the depth along it (camera z)
        step = R_wc @ np.array([dx, dy, dz])
        if np.linalg.norm(step) < tol_m:
            break
        if last is not None:  # the cell grid makes it hop back and forth about the minimum: damp that
            back = step @ last < 0
            damp = damp * 0.5 if back else min(damp * 1.5, 1.0)
            step = step * damp
        n = np.linalg.norm(step)
        if n > 1.0:
            step *= 1.0 / n
        c = c + step
        last = step
        if damp < 0.1:  # hopping within a cell: this is the minimum
            break
    return BodyFit(c, float(yaw), float(cost), done, touched)


def shape_cost(scene: _Scene, tpl: BodyTemplate, fit: BodyFit, reach_m: float = SHAPE_REACH_M) -> float:
    """The silhouette's mismatched cells per mask cell (mask cells the body does not cover, the
    swept envelope left out, and body cells where the camera sees past it) of ``fit``'s heading,
    at the best of the places along the view's ray within ``reach_m`` of the fit's centre
    (SHAPE_STEP_M apart): what the outline alone says of a heading, whatever the stereo says of
    the range. Far away the stereo errs by metres along the ray, the fit puts each heading's body
    where its depth says, and a body too near or too far for the mask draws too large or too small
    an outline, which another heading's may match better (``fit_body(..., shape=True)``)."""
    R_wc, t_wc = scene.T[:3, :3], scene.T[:3, 3]
    Qc = scene.in_camera(tpl.points, fit.yaw)
    ray = fit.centre - t_wc
    u = ray / max(float(np.linalg.norm(ray)), 1e-9)
    best = np.inf
    for dz in np.arange(-reach_m, reach_m + 1e-9, SHAPE_STEP_M):
        Z = scene.render_cam(Qc, far_first=True, shift=(fit.centre + dz * u - t_wc) @ R_wc)
        bad = scene.mismatched(Z)
        best = min(best, bad / scene.nM)
    return best


def _screen(
    scene: _Scene,
    tpl: BodyTemplate,
    c0: np.ndarray,
    search: HeadingSearch,
    depth_weight: float = DEPTH_WEIGHT,
    shape: bool = False,
) -> None:
    """Screen this view's share of the search's headings from c0 and add their costs to it
    (``shape``: their ``shape_cost``)."""
    idx = search.take()
    screened = [_fit_at(scene, tpl, c0, search.yaws[i], SCREEN_ITERATIONS, depth_weight=depth_weight) for i in idx]
    search.add(idx, np.array([shape_cost(scene, tpl, f) if shape else f.cost for f in screened]))


def slew_direction(
    tpl: BodyTemplate, fit: BodyFit, mask: np.ndarray, depth: np.ndarray, K: np.ndarray, T_w_c: np.ndarray, n: int = 36
) -> tuple[float, float] | None:
    """The world yaw (rad) of the template's slewing part in this view, and its evidence, or None
    (no slewing part, or no direction with evidence). The part is sought along ``n`` directions
    round the pivot of ``fit`` (its centre and heading; a body fitted the wrong way round still
    puts the pivot in place), each a line of samples at the part's height from r_in to r_out. A
    sample counts +1 where it falls on the mask beyond the body's own image, -1 where the camera
    sees past it to something farther; where the body or an occluder hides it, it says nothing."""
    sl = tpl.slew
    if sl is None:
        return None
    H, W = mask.shape
    f = float(K[0, 0])
    Rz = rot_z(fit.yaw)
    # the body's own image: its voxels, each a disc of its size
    u, v, z = _project(tpl.points @ Rz.T + fit.centre, K, T_w_c)
    ok = np.isfinite(u) & (z > 0.1) & (u >= 0) & (u < W) & (v >= 0) & (v < H)
    if not ok.any():
        return None
    body = np.zeros((H, W), np.uint8)
    body[v[ok].astype(int), u[ok].astype(int)] = 1
    zmed = float(np.median(z[ok]))
    r_px = max(1, int(np.ceil(f * tpl.voxel_m / zmed)))
    body = cv2.dilate(body, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r_px + 1,) * 2)).astype(bool)
    near = cv2.dilate(mask.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)  # a 2 px gun
    step = max(2.0 * zmed / f, 0.05)  # a sample every 2 px
    r = np.arange(sl.r_in, sl.r_out, step)
    phi = 2 * np.pi * np.arange(n) / n
    P = np.stack(
        [sl.pivot_x + np.outer(np.cos(phi), r), np.outer(np.sin(phi), r), np.full((n, len(r)), sl.z)], axis=-1
    ).reshape(-1, 3)
    u, v, z = _project(P @ Rz.T + fit.centre, K, T_w_c)
    inside = np.isfinite(u) & (z > 0.1) & (u >= 0) & (u < W - 0.5) & (v >= 0) & (v < H - 0.5)
    score = np.zeros(len(P))
    ui, vi = np.round(u[inside]).astype(int), np.round(v[inside]).astype(int)
    seen = ~body[vi, ui]
    d = depth[vi, ui]
    on = seen & near[vi, ui]
    past = seen & ~near[vi, ui] & (d > 0) & (d > z[inside] + CARVE_MARGIN_M)
    score[np.flatnonzero(inside)] = on.astype(float) - past
    per = score.reshape(n, len(r)).sum(1)
    k = int(np.argmax(per))
    if per[k] < max(3.0, SLEW_MIN_SHARE * len(r)):  # at least this share of the line seen on the mask
        return None
    return float(fit.yaw + phi[k]), float(per[k])


def fit_body(
    tpl: BodyTemplate,
    mask: np.ndarray,
    depth: np.ndarray,
    K: np.ndarray,
    T_w_c: np.ndarray,
    c0: np.ndarray,
    yaws: list[float] | tuple[float, ...],
    iters: int = 12,
    search: HeadingSearch | None = None,
    slewing: bool = False,
    research: HeadingSearch | None = None,
    scenes: dict | None = None,
    depth_weight: float = DEPTH_WEIGHT,
    planar: bool = False,
    shape: bool = False,
) -> BodyFit | None:
    """The centre of the class's body that best explains the mask and its depth, starting at c0
    (world) for each heading in ``yaws`` (world, rad); None when the mask has too few cells or
    the fitted body covers none of it (from a start metres off it never reaches the mask, and
    would give c0 back as if it were a fit). With ``search`` (a target whose heading is unknown)
    some of its headings are screened instead and their costs added to it; the fit goes on from
    the heading of the lowest mean cost so far.
    ``slewing`` (a parked target): the class's slewing part may point anywhere round its pivot
    (``BodyTemplate.fanned``), and while searching, its direction turns the heading round when it
    points behind (``slew_direction``). ``research`` (with one heading in ``yaws``): a second
    search screened in the same view, from the same start, while the fit keeps that heading (a
    settled heading checked again on larger views). ``scenes``: a dict the caller keeps for one
    view (this mask, depth and pose): the fit's grid of that view is built once and reused by the
    view's other fits (the same results, less work). ``planar``: the mask's depth is one disparity
    plane (the refined object stereo), and the cost compares it with the body surface's own plane
    (``_inverse_depth_plane``; SlamConfig.body_plane_depth). ``shape``: the headings are judged by
    their outline alone (``shape_cost``): the search's screenings add it, and the fit returned
    carries it as its cost (SlamConfig.heading_shape_range_m); where the fit goes does not change."""
    if slewing:
        tpl = tpl.fanned()
    key = (tpl.radius_m, tpl.voxel_m, planar)
    scene = scenes.get(key) if scenes is not None else None
    if scene is None:
        scene = _Scene(mask, depth, K, T_w_c, tpl.radius_m, tpl.voxel_m * CELL_VOXELS, planar)
        if scenes is not None:
            scenes[key] = scene
    tpl = tpl.coarse(CELL_VOXELS)
    if not scene.ok or not len(tpl.points):
        return None
    fit = _fit_body(scene, tpl, mask, depth, K, T_w_c, c0, yaws, iters, search, slewing, research, depth_weight, shape)
    if fit is not None and shape:
        fit.cost = shape_cost(scene, tpl, fit)
    return fit


def _fit_body(scene, tpl, mask, depth, K, T_w_c, c0, yaws, iters, search, slewing, research, depth_weight, shape):
    """fit_body's fit on its view's grid (``scene``) and coarse template."""
    if search is not None:
        _screen(scene, tpl, c0, search, depth_weight, shape)
        fit = _fit_at(scene, tpl, c0, search.best, iters, depth_weight=depth_weight)
        front = slew_direction(tpl, fit, mask, depth, K, T_w_c) if slewing and SLEW_VOTE else None
        if front is not None:
            search.add_front(*front)
            yaw = search.best
            if abs(np.angle(np.exp(1j * (yaw - fit.yaw)))) > 1e-6:  # turned round: about the pivot
                arm = np.array([tpl.slew.pivot_x, 0.0, 0.0])
                c = fit.centre + rot_z(fit.yaw) @ arm - rot_z(yaw) @ arm
                fit = _fit_at(scene, tpl, c, yaw, iters, depth_weight=depth_weight)
        return fit if fit.touched else None
    if len(yaws) == 1:
        fit = _fit_at(scene, tpl, c0, yaws[0], iters, depth_weight=depth_weight)
        if research is not None:
            _screen(scene, tpl, c0, research, depth_weight, shape)
        return fit if fit.touched else None
    # a few iterations per heading pick one; that fit then runs to the end
    screened = [_fit_at(scene, tpl, c0, yaw, SCREEN_ITERATIONS, depth_weight=depth_weight) for yaw in yaws]
    costs = [shape_cost(scene, tpl, f) if shape else f.cost for f in screened]
    best = screened[int(np.argmin(costs))]
    fit = _fit_at(scene, tpl, best.centre, best.yaw, max(iters - SCREEN_ITERATIONS, 1), depth_weight=depth_weight)
    fit.iterations += best.iterations
    return fit if fit.touched else None


# --------------------------------------------------------------------------- scoring
def heading_yaws(n: int) -> tuple[float, ...]:
    """n headings evenly around the circle (rad)."""
    return tuple(2 * np.pi * i / n for i in range(n))


def _plane_depth(depth: np.ndarray, masks: dict[int, np.ndarray]) -> np.ndarray:
    """``depth`` with each mask's pixels on the mask's least-squares disparity plane
    (``_inverse_depth_plane``; a mask with too few depths for one keeps them)."""
    out = depth.copy()
    for m in masks.values():
        ys, xs = np.nonzero(m & (depth > 0))
        out[ys, xs] = _inverse_depth_plane(xs.astype(float), ys.astype(float), depth[ys, xs].astype(float))
    return out


def evaluate_fits(
    seq_dirs: list[Path],
    templates: dict[int, BodyTemplate],
    offsets: dict,
    depth: str = "stereo",
    heading: str = "gt",
    frame_step: int = 3,
    min_pixels: int = 50,
    yaw_hypotheses: int = 12,
    plane_depth: bool = False,
) -> dict:
    """Per-frame centre error (m) on ground-truth masks of the centroid model (shapes.py) and of the
    body fit started from it, without filtering. depth: stereo (SGM + mask planes, as SLAM) | gt |
    plane (each mask's least-squares disparity plane of the ground-truth depth: what the object
    stereo could give at best); heading: gt (true yaw) | none (``yaw_hypotheses`` headings searched
    over frames, as SLAM does for a parked target); plane_depth: a mask whose depth is one plane
    (stereo's refined masks, plane) is compared through the body's plane, as SLAM does
    (SlamConfig.body_plane_depth)."""
    from perception.slam.objects import centroid
    from perception.slam.shapes import _stereo_depth, corrected_centre
    from perception.stereo.sgm import SGMStereo
    from sim import format as fmt
    from sim.geometry import quat_to_rot

    if depth not in ("stereo", "gt", "plane") or heading not in ("gt", "none"):
        raise ValueError(f"depth must be stereo|gt|plane and heading gt|none, got {depth!r}, {heading!r}")
    per: dict[int, list[tuple[float, float]]] = {}
    for sd in seq_dirs:
        searches: dict[int, HeadingSearch] = {}
        seq = fmt.Sequence(sd)
        obj, T, cls = seq.objects(), seq.T_world_cam0, seq.meta.class_of
        sgm = SGMStereo(seq.meta.K[0, 0], seq.meta.baseline_m)
        for f in range(0, seq.n, frame_step):
            rows = np.flatnonzero((obj["frame"] == f) & (obj["pixels"] >= min_pixels))
            if not len(rows):
                continue
            inst = seq.instance(f)
            masks = {int(obj["instance_id"][k]): inst == int(obj["instance_id"][k]) for k in rows}
            planes = set(masks) if depth == "plane" else set()  # the masks whose depth is one plane
            if depth == "stereo":
                d, planes = _stereo_depth(seq, f, masks, sgm)
            else:
                d = seq.depth_m(f)
                if depth == "plane":
                    d = _plane_depth(d, masks)
            cam = T[f][:3, 3]
            for k in rows:
                iid = int(obj["instance_id"][k])
                c_id = cls[iid]
                P = np.array([obj["x"][k], obj["y"][k], obj["z"][k]])
                R = quat_to_rot(np.array([obj["qw"][k], obj["qx"][k], obj["qy"][k], obj["qz"][k]]))
                yaw = float(np.arctan2(R[1, 0], R[0, 0]))
                c = centroid(masks[iid], d, seq.meta.K, T[f], c_id)
                if c is None:
                    continue
                vel = np.array([np.cos(yaw), np.sin(yaw), 0.0]) * 5.0 if heading == "gt" else None
                c = corrected_centre(c, c_id, offsets, vel, cam)
                e0 = float(np.linalg.norm(c - P))
                e1 = e0
                tpl = templates.get(c_id)
                if tpl is not None:
                    parked = not bool(obj["moving"][k])  # a parked tank's turret slews
                    view = (tpl, masks[iid], d, seq.meta.K, T[f], c)
                    how = {"slewing": parked, "planar": plane_depth and iid in planes}
                    if heading == "gt":
                        fit = fit_body(*view, (yaw,), **how)
                    else:  # as SLAM does for a parked target: screened over frames, then kept
                        hs = searches.setdefault(iid, HeadingSearch(yaw_hypotheses))
                        if hs.done:
                            fit = fit_body(*view, (hs.best,), **how)
                        else:
                            fit = fit_body(*view, (), search=hs, **how)
                    if fit is not None:
                        e1 = float(np.linalg.norm(fit.centre - P))
                per.setdefault(c_id, []).append((e0, e1))

    def rms(v):
        return float(np.sqrt(np.mean(np.square(v)))) if len(v) else None

    allv = np.array([x for v in per.values() for x in v]).reshape(-1, 2)
    return {
        "views": len(allv),
        "centroid_rmse_m": rms(allv[:, 0]),
        "body_rmse_m": rms(allv[:, 1]),
        "centroid_median_m": float(np.median(allv[:, 0])) if len(allv) else None,
        "body_median_m": float(np.median(allv[:, 1])) if len(allv) else None,
        "per_class": {c: (rms(np.array(v)[:, 0]), rms(np.array(v)[:, 1]), len(v)) for c, v in sorted(per.items())},
    }


# --------------------------------------------------------------------------- CLI
def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m perception.slam.bodies", description=__doc__.split("\n\n")[0])
    p.add_argument("--data", help="dataset of `bfm dataset` to learn from (its train split is used)")
    p.add_argument("--out", default=str(DEFAULT_TEMPLATES))
    p.add_argument("--sequences", type=int, default=0, help="use only the first N training sequences (0 = all)")
    p.add_argument("--frame-step", type=int, default=2)
    p.add_argument("--voxel", type=float, default=VOXEL_M, help="voxel size, m")
    p.add_argument("--evaluate", nargs="+", metavar="SEQ", help="instead: score per-frame centres on these sequences")
    p.add_argument("--templates", default=str(DEFAULT_TEMPLATES), help="with --evaluate: the templates to score")
    p.add_argument(
        "--depth", choices=("stereo", "gt", "plane"), default="stereo", help="with --evaluate (plane: GT-depth planes)"
    )
    p.add_argument("--heading", choices=("gt", "none"), default="gt", help="with --evaluate")
    p.add_argument(
        "--plane-depth",
        action="store_true",
        help="with --evaluate: a fit's cost compares a mask's depth plane with the body's plane "
        "(SlamConfig.body_plane_depth)",
    )
    a = p.parse_args(argv)
    if a.evaluate:
        from perception.slam.shapes import load_offsets
        from sim import format as fmt

        if not Path(a.templates).exists():
            p.error(f"--templates {a.templates}: no such file (learn one with --data DIR --out PATH)")
        tpls = load_templates(a.templates)
        r = evaluate_fits(
            [Path(x) for x in a.evaluate], tpls, load_offsets(), a.depth, a.heading, plane_depth=a.plane_depth
        )
        print(
            f"{r['views']} views ({a.depth} depth, heading {a.heading}): centre RMSE centroid model "
            f"{r['centroid_rmse_m']:.2f} m -> body fit {r['body_rmse_m']:.2f} m (median {r['centroid_median_m']:.2f} "
            f"-> {r['body_median_m']:.2f} m)"
        )
        for c, (e0, e1, n) in r["per_class"].items():
            print(f"  {fmt.CLASSES.get(c, c):18s} {n:4d} views: {e0:.2f} -> {e1:.2f} m")
        return 0
    if not a.data:
        p.error("give --data DIR to learn templates")
    from perception.slam.shapes import train_sequences

    try:
        seqs = train_sequences(a.data, a.sequences)
    except ValueError as e:
        p.error(str(e))
    tpls, stats = learn_templates(lambda: _views(seqs, a.frame_step, 300, True), a.voxel)
    extra = {
        "what": "occupied voxels (integer coordinates i: centre (i + 0.5) * voxel_m) of each class's body in the "
        "target frame (x forward, y left, z up, origin at the target's centre), learned by space carving",
        "command": "python -m perception.slam.bodies " + " ".join(argv if argv is not None else sys.argv[1:]),
        "data": str(a.data),
        "sequences": [s.name for s in seqs],
        "stats": {str(c): s for c, s in stats.items()},
    }
    save_templates(a.out, tpls, extra)
    for c, s in stats.items():
        print(f"class {c}: {s['voxels']} voxels occupied, {s['swept']} swept by moving parts, from {s['views']} views")
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
