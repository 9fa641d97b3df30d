"""Scene priors of a sequence: instance segmentation, dense optical flow, stereo depth.

``PriorsComputer`` turns one frame (left, right and next left image) into the priors of that
frame; ``compute_priors`` writes them for a whole sequence to ``<seq>/priors/<name>/`` in the
layout of sim.format (instance/, detections/, flow/, depth/, priors.json with the settings and
per-stage ms/frame). ``gt_priors_frame`` gives the ground-truth priors of a frame (instance
masks with their classes and the GT flow; never depth, which SLAM always takes from stereo).

Consumers read priors through one interface, :class:`PriorsSource`: from files
(:class:`FilePriors`) or from the socket of `bfm priors --serve` (perception.protocol).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from sim import format as fmt
from sim.geometry import quat_to_rot

ASSETS = Path(__file__).resolve().parents[1] / "assets"
DEFAULT_SEG_WEIGHTS = ASSETS / "models" / "seg-cpu-small.pt"


@dataclass
class FramePriors:
    """Priors of frame i. instance: uint16 (H, W) tags or None; detections: [{"id", "class_id",
    "score", "box_xyxy"}]; flow: float32 (H, W, 2) t -> t+1 or None (last frame); depth_m:
    float32 (H, W) metres, 0 = unknown, or None; target_depth_m: the true depth (metres) that an
    error-budget oracle (``OraclePriors``) gives the targets' masks instead of their stereo, None
    in every ordinary run."""

    frame: int
    t_ns: int
    instance: np.ndarray | None = None
    detections: list[dict] = field(default_factory=list)
    flow: np.ndarray | None = None
    depth_m: np.ndarray | None = None
    target_depth_m: np.ndarray | None = None


class PriorsSource:
    """What SLAM reads: frames in order, ``get(i)`` -> FramePriors."""

    n: int

    def get(self, i: int) -> FramePriors:  # pragma: no cover - interface
        raise NotImplementedError

    def close(self) -> None:
        pass


class FilePriors(PriorsSource):
    """Priors written under <seq>/priors/<name>/ (missing kinds come back as None)."""

    def __init__(self, seq: fmt.Sequence, name: str):
        self.seq = seq
        self.p = fmt.Priors(seq.root, name)
        self.n = seq.n

    def get(self, i: int) -> FramePriors:
        fp = FramePriors(i, int(self.seq.t_ns[i]))
        r = self.p.root
        if (r / "instance" / fmt.frame_name(i, "png")).exists():
            fp.instance = self.p.instance(i)
            fp.detections = self.p.detections(i)
        if (r / "flow" / fmt.frame_name(i, "flo")).exists():
            fp.flow = self.p.flow(i)
        if (r / "depth" / fmt.frame_name(i, "png")).exists():
            fp.depth_m = self.p.depth_m(i, self.seq.meta.depth_scale_m)
        return fp


class GTPriors(PriorsSource):
    """Ground-truth instance masks (with GT classes, score 1) and GT flow; no depth."""

    def __init__(self, seq: fmt.Sequence):
        self.seq = seq
        self.n = seq.n

    def get(self, i: int) -> FramePriors:
        return gt_priors_frame(self.seq, i)


#: the oracles of ``--priors oracle:NAME``: what each gives SLAM beyond the GT priors
ORACLES = {
    "target-depth": "the true depth inside every target's mask (the targets' stereo made perfect)",
    "parked-heading": "the true heading of every target the ground truth has parked or hovering (its "
    "heading search skipped)",
}


class OraclePriors(GTPriors):
    """The GT priors and, for an error budget, some of the truth they leave out (``ORACLES``,
    joined by ``+``: ``oracle:target-depth+parked-heading``): run with it, SLAM shows how much of
    its target error the targets' stereo, or their heading search, causes. Never a prior of a fair
    comparison (the issue's rule: depth comes from the stereo pair); the run's run.json names it as
    its priors (``oracle:NAME``). The headings go in the detections (``oracle_R_cam_obj``: the
    target's orientation in the camera, so that SLAM turns it into its own world by its own pose)."""

    def __init__(self, seq: fmt.Sequence, oracle: str):
        names = oracle.split("+")
        bad = [n for n in names if n not in ORACLES]
        if bad:
            raise ValueError(
                f"unknown oracle {oracle!r}: use oracle:NAME, NAME one of {', '.join(ORACLES)} (or several joined by +)"
            )
        if "target-depth" in names and "cam0/depth" not in seq.modalities:
            raise ValueError(f"oracle:{oracle} needs the sequence's true depth (cam0/depth); {seq.root} has none")
        super().__init__(seq)
        self.names = set(names)
        self._obj = seq.objects() if "parked-heading" in self.names else None

    def get(self, i: int) -> FramePriors:
        fp = super().get(i)
        if "target-depth" in self.names:
            fp.target_depth_m = self.seq.depth_m(i).astype(np.float32)
        if self._obj is not None:
            o = self._obj
            R_cw = self.seq.T_world_cam0[i][:3, :3].T
            rows = {int(o["instance_id"][k]): k for k in np.flatnonzero(o["frame"] == i)}
            for d in fp.detections:
                k = rows.get(int(d["id"]))
                if k is not None and not o["moving"][k]:
                    q = np.array([o["qw"][k], o["qx"][k], o["qy"][k], o["qz"][k]])
                    d["oracle_R_cam_obj"] = (R_cw @ quat_to_rot(q)).tolist()
        return fp


def gt_priors_frame(seq: fmt.Sequence, i: int, min_pixels: int = 1) -> FramePriors:
    inst = seq.instance(i)
    flow = seq.flow(i) if i < seq.n - 1 and "cam0/flow" in seq.modalities else None
    return FramePriors(i, int(seq.t_ns[i]), inst, gt_detections(inst, seq.meta.class_of, min_pixels), flow, None)


def gt_detections(inst: np.ndarray, class_of: dict[int, int], min_pixels: int = 1) -> list[dict]:
    """Detections (class, score 1, box) of the instances of a ground-truth instance image."""
    from scipy.ndimage import find_objects

    counts = np.bincount(inst.ravel())
    boxes = find_objects(inst)  # each instance's bounding rows and columns (instance j at j - 1)
    dets = []
    for j in np.flatnonzero(counts[1:]).tolist():
        j += 1
        if counts[j] < min_pixels:
            continue
        rows, cols = boxes[j - 1]
        dets.append(
            {
                "id": j,
                "class_id": class_of[j],
                "score": 1.0,
                "box_xyxy": [float(cols.start), float(rows.start), float(cols.stop), float(rows.stop)],
            }
        )
    return dets


class PriorsComputer:
    """Computes the priors of one frame; keeps per-stage timings (ms)."""

    def __init__(
        self,
        K: np.ndarray,
        baseline_m: float,
        seg_weights: str | Path | None = DEFAULT_SEG_WEIGHTS,
        flow: str = "dis",
        device: str | None = None,
        flow_weights: str | Path | None = None,
        stereo_params=None,
    ):
        """stereo_params: the SGM's SGMParams (default: SGMParams())."""
        from perception.flow.dis import DISFlow
        from perception.stereo.sgm import SGMStereo

        self.segmenter = None
        if seg_weights is not None:
            from perception.segmentation.infer import Segmenter

            self.segmenter = Segmenter(seg_weights, device=device)
        if flow == "dis":
            self.flow = DISFlow()
        elif flow == "raft":
            from perception.flow.raft import RAFTFlow

            self.flow = RAFTFlow(flow_weights, device=device)
        else:
            raise ValueError(f"unknown flow method '{flow}'; choose dis or raft")
        self.flow_name = flow
        self.K = np.asarray(K, float)
        self.stereo = SGMStereo(K[0, 0], baseline_m, stereo_params)
        self.timings: dict[str, list[float]] = {"segmentation": [], "flow": [], "stereo": []}

    def settings(self) -> dict:
        return {
            "segmentation": self.segmenter.info if self.segmenter else None,
            "flow": self.flow_name,
            "flow_derotated_by_gyro": self.flow_name == "dis",
            "stereo": self.stereo.settings(),
        }

    def frame(
        self,
        i: int,
        t_ns: int,
        left: np.ndarray,
        right: np.ndarray | None,
        next_left: np.ndarray | None,
        R_c1_c0: np.ndarray | None = None,
    ):
        """Priors of one frame; R_c1_c0 (camera rotation to the next frame, e.g. from the gyro)
        lets DIS estimate only the residual flow."""
        fp = FramePriors(i, t_ns)
        if self.segmenter is not None:
            t = time.perf_counter()
            fp.instance, fp.detections = self.segmenter(left)
            self.timings["segmentation"].append(1000 * (time.perf_counter() - t))
        if next_left is not None:
            fp.flow = self.flow_between(left, next_left, R_c1_c0)
        if right is not None:
            t = time.perf_counter()
            fp.depth_m = self.stereo(left, right)
            self.timings["stereo"].append(1000 * (time.perf_counter() - t))
        return fp

    def flow_between(self, left: np.ndarray, next_left: np.ndarray, R_c1_c0: np.ndarray | None = None) -> np.ndarray:
        """Dense flow left -> next_left (float32 (H, W, 2)), de-rotated by R_c1_c0 where DIS runs."""
        t = time.perf_counter()
        if R_c1_c0 is not None and self.flow_name == "dis":
            flow = self.flow(left, next_left, self.K, R_c1_c0)
        else:
            flow = self.flow(left, next_left)
        self.timings["flow"].append(1000 * (time.perf_counter() - t))
        return flow

    def ms_per_frame(self) -> dict[str, float]:
        return {k: float(np.median(v)) for k, v in self.timings.items() if v}


def gyro_rotations(seq: fmt.Sequence) -> list[np.ndarray]:
    """R_c1_c0 of every frame pair from the gyro (piecewise-constant integration of imu.csv): the
    rotation taking directions of camera t into camera t+1. Biases are left in (a few mrad/s)."""
    imu = seq.imu()
    w = np.column_stack([imu["wx"], imu["wy"], imu["wz"]])
    R_imu_cam = (np.linalg.inv(seq.meta.T_body_imu) @ seq.meta.T_body_cam0)[:3, :3]
    return [gyro_rotation(imu["t_ns"], w, int(seq.t_ns[i]), int(seq.t_ns[i + 1]), R_imu_cam) for i in range(seq.n - 1)]


def gyro_rotation(t_ns: np.ndarray, gyro: np.ndarray, t0: int, t1: int, R_imu_cam: np.ndarray) -> np.ndarray:
    """R_c1_c0 over [t0, t1) from gyro samples (each holds until the next one)."""
    from sim.geometry import so3_exp

    R = np.eye(3)
    for j in range(max(int(np.searchsorted(t_ns, t0, "right")) - 1, 0), int(np.searchsorted(t_ns, t1, "left"))):
        a, b = max(int(t_ns[j]), t0), min(int(t_ns[j + 1]) if j + 1 < len(t_ns) else t1, t1)
        if b > a:
            R = R @ so3_exp(gyro[j] * (b - a) * 1e-9)
    return (R_imu_cam.T @ R @ R_imu_cam).T


def sequence_frames(seq: fmt.Sequence, computer: PriorsComputer, derotate: bool = True):
    """Priors of every frame of a sequence, in order. ``derotate``: de-rotate the flow with the
    gyro of imu.csv when the sequence has one (EPE 5.1 -> 1.8 px on `default`'s fast turn)."""
    rots = gyro_rotations(seq) if derotate and (seq.root / "imu.csv").exists() and seq.n > 1 else None
    for i in range(seq.n):
        left = seq.rgb(i)
        right = seq.rgb(i, 1) if "cam1/rgb" in seq.modalities else None
        nxt = seq.rgb(i + 1) if i < seq.n - 1 else None
        R = rots[i] if rots is not None and i < seq.n - 1 else None
        yield computer.frame(i, int(seq.t_ns[i]), left, right, nxt, R)


def write_frame(root: Path, fp: FramePriors, max_range_m: float) -> None:
    fmt.write_priors_frame(root, fp.frame, fp.instance, fp.detections, fp.flow, fp.depth_m, max_range_m)


def compute_priors(
    seq_dir: str | Path,
    name: str = "default",
    seg_weights: str | Path | None = DEFAULT_SEG_WEIGHTS,
    flow: str = "dis",
    overwrite: bool = False,
    progress: bool = True,
    device: str | None = None,
    flow_weights: str | Path | None = None,
    stereo_params=None,
) -> dict:
    """Write the priors of a sequence; returns {"root", "frames", "timing_ms_per_frame"}.
    stereo_params: the SGM's SGMParams (default: SGMParams())."""
    import shutil
    import sys

    seq = fmt.Sequence(seq_dir)
    root = seq.root / "priors" / name
    if root.exists() and any(root.iterdir()):
        if not overwrite:
            raise ValueError(f"{root} already holds priors; pass --overwrite to replace them, or choose another --name")
        shutil.rmtree(root)
    computer = PriorsComputer(seq.meta.K, seq.meta.baseline_m, seg_weights, flow, device, flow_weights, stereo_params)
    max_range = float(seq.meta.raw.get("max_range_m", 300.0))
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=seq.n, unit="frame", desc="priors", file=sys.stderr)
    for fp in sequence_frames(seq, computer):
        write_frame(root, fp, max_range)
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    timing = computer.ms_per_frame()
    meta = {"name": name, "sequence": str(seq.root), "settings": computer.settings(), "timing_ms_per_frame": timing}
    root.mkdir(parents=True, exist_ok=True)
    (root / "priors.json").write_text(fmt.dumps_json(meta))
    return {"root": str(root), "frames": seq.n, "timing_ms_per_frame": timing}
