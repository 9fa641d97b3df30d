"""The sequence on disk (schema_version 1): layout, file formats, reader and writer.

This is the contract every later stage reads (DESIGN.md, "Sequence on disk"). No MuJoCo here:
the same reader serves simulated sequences and real recordings in the same layout.

::

    <seq>/meta.json                  schema_version (1), scenario (resolved config), seed,
                                     image_size [W, H], camera_hz, K 3x3 (shared by the pair),
                                     baseline_m, T_body_cam0 4x4, T_body_imu 4x4, imu_hz,
                                     imu_noise {...}, depth_scale_m, classes {"1": name, ...},
                                     instances [{id, class_id, name, camouflaged}]
    <seq>/frames.csv                 frame,t_ns
    <seq>/cam0/rgb/%06d.png          left image, uint8 RGB (H, W, 3)
    <seq>/cam1/rgb/%06d.png          right image of the rectified pair (same K, +x baseline)
    <seq>/cam0/depth/%06d.png        uint16 (H, W); depth_m = value * depth_scale_m (planar z);
                                     0 = no surface (sky) or beyond range
    <seq>/cam0/instance/%06d.png     uint16 (H, W) instance id, 0 = background / static world
    <seq>/cam0/flow/%06d.flo         Middlebury .flo, float32 (H, W, 2) (u=dx, v=dy) px, t -> t+1;
                                     no file for the last frame
    <seq>/cam0/flow_valid/%06d.png   uint8 (H, W), 1 where the point stays visible at t+1
    <seq>/imu.csv                    t_ns,wx,wy,wz,ax,ay,az  rad/s, m/s^2, IMU frame, specific force
    <seq>/gt/cam0.tum                T_world_cam0 per frame, TUM: t[s] tx ty tz qx qy qz qw
    <seq>/gt/body.tum                T_world_body (body = IMU frame) per frame
    <seq>/gt/objects.csv             frame,t_ns,instance_id,class_id,x,y,z,qx,qy,qz,qw,vx,vy,vz,
                                     moving,pixels  (pose of each target's rigid-body centre in
                                     world, velocity in world m/s, pixels visible in cam0)
    <seq>/gt/imu_bias.csv            t_ns,bgx,bgy,bgz,bax,bay,baz: the true IMU biases (extra)
    <seq>/annotations/coco.json      COCO instances of the cam0 frames; image_id = frame index

Every writer here has a reader, and every reader refuses malformed input with a
:class:`FormatError` that names the file and the problem.
"""

from __future__ import annotations

import csv
import io
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from sim.geometry import make_T, quat_to_rot, rot_to_quat

SCHEMA_VERSION = 1
DEPTH_SCALE_M = 0.01
FLO_MAGIC = 202021.25

#: category ids of DESIGN.md / paper Table 1
CLASSES: dict[int, str] = {
    1: "transport vehicle",
    2: "tank",
    3: "missile launcher",
    4: "helicopter",
    5: "uav",
    6: "jeep",
    7: "mrap vehicle",
    8: "truck",
}
CLASS_IDS: dict[str, int] = {v: k for k, v in CLASSES.items()}
#: the classes that fly (their tracks manoeuvre harder than ground vehicles)
AIRCRAFT_CLASSES: frozenset[int] = frozenset({CLASS_IDS["helicopter"], CLASS_IDS["uav"]})

OBJECTS_COLUMNS = [
    "frame",
    "t_ns",
    "instance_id",
    "class_id",
    "x",
    "y",
    "z",
    "qx",
    "qy",
    "qz",
    "qw",
    "vx",
    "vy",
    "vz",
    "moving",
    "pixels",
]
IMU_COLUMNS = ["t_ns", "wx", "wy", "wz", "ax", "ay", "az"]
BIAS_COLUMNS = ["t_ns", "bgx", "bgy", "bgz", "bax", "bay", "baz"]
TARGET_COLUMNS = ["frame", "t_ns", "track_id", "class_id", "x", "y", "z", "vx", "vy", "vz", "moving"]

#: per-frame image folders and their extension; flow folders have one file fewer
FRAME_DIRS = {
    "cam0/rgb": "png",
    "cam1/rgb": "png",
    "cam0/depth": "png",
    "cam0/instance": "png",
}
FLOW_DIRS = {"cam0/flow": "flo", "cam0/flow_valid": "png"}
#: what a sequence may hold per frame (meta.json "modalities"; absent = "full")
MODALITY_SETS = {
    "full": ("cam0/rgb", "cam1/rgb", "cam0/depth", "cam0/instance", "cam0/flow", "cam0/flow_valid"),
    "seg": ("cam0/rgb", "cam0/depth", "cam0/instance"),
}
REQUIRED_FILES = [
    "meta.json",
    "frames.csv",
    "imu.csv",
    "gt/cam0.tum",
    "gt/body.tum",
    "gt/objects.csv",
    "annotations/coco.json",
]


class FormatError(ValueError):
    """A file of the sequence format is missing or malformed (the message names it)."""


def frame_name(i: int, ext: str) -> str:
    return f"{i:06d}.{ext}"


# --------------------------------------------------------------------------- images
def write_png(path: Path, image: np.ndarray, compression: int = 1) -> None:
    """Write uint8 RGB (H, W, 3), or uint8 / uint16 single-channel (H, W) images as PNG."""
    path.parent.mkdir(parents=True, exist_ok=True)
    img = np.ascontiguousarray(image)
    if img.ndim == 3:
        if img.dtype != np.uint8 or img.shape[2] != 3:
            raise ValueError(f"{path}: colour images must be uint8 (H, W, 3), got {img.dtype} {img.shape}")
        img = img[..., ::-1]  # cv2 writes BGR
    elif img.dtype not in (np.uint8, np.uint16):
        raise ValueError(f"{path}: single-channel images must be uint8 or uint16, got {img.dtype}")
    ok, buf = cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, compression])
    if not ok:
        raise OSError(f"could not encode {path}")
    path.write_bytes(buf.tobytes())


def read_png(path: Path, dtype: type | None = None, channels: int | None = None) -> np.ndarray:
    """Read a PNG written by :func:`write_png` (RGB order for colour images). An 8-bit RGB image
    asked for as such (the cameras') is decoded by libspng (pyspng): the same pixels as OpenCV's
    libpng, in about 60 % of the time with OpenCV's colour swap (a throwaway timing, session 36;
    SLAM reads two a frame, on the core its stereo needs)."""
    if not Path(path).exists():
        raise FormatError(f"{path}: file missing")
    if dtype is np.uint8 and channels == 3:
        import pyspng

        try:
            img = pyspng.load(Path(path).read_bytes())
        except Exception:  # not a PNG libspng reads: OpenCV's decoder says what it is below
            img = None
        if img is not None and img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] == 3:
            return img
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise FormatError(f"{path}: not a readable PNG")
    if img.ndim == 3:  # cv2 reads BGR(A); cvtColor is ~50x faster than a reversed-slice copy
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGB if img.shape[2] == 4 else cv2.COLOR_BGR2RGB)
    if dtype is not None and img.dtype != dtype:
        raise FormatError(f"{path}: expected {np.dtype(dtype).name}, found {img.dtype}")
    if channels is not None and (img.shape[2] if img.ndim == 3 else 1) != channels:
        raise FormatError(f"{path}: expected {channels} channel(s), found shape {img.shape}")
    return img


def encode_depth(depth_m: np.ndarray, max_range_m: float, scale_m: float = DEPTH_SCALE_M) -> np.ndarray:
    """uint16 depth image: round(depth / scale); 0 where depth is not finite, <= 0 or > max range."""
    d = np.asarray(depth_m, dtype=np.float64)
    ok = np.isfinite(d) & (d > 0) & (d <= max_range_m)
    q = np.zeros(d.shape, np.uint16)
    q[ok] = np.clip(np.rint(d[ok] / scale_m), 1, 65535).astype(np.uint16)
    return q


def decode_depth(depth_u16: np.ndarray, scale_m: float = DEPTH_SCALE_M) -> np.ndarray:
    """float32 metres from a uint16 depth image; 0 stays 0 (no surface)."""
    return depth_u16.astype(np.float32) * np.float32(scale_m)


# --------------------------------------------------------------------------- flow
def write_flo(path: Path, flow_uv: np.ndarray) -> None:
    """Middlebury .flo: float32 magic 202021.25, int32 width, int32 height, float32 (u, v) rows."""
    f = np.asarray(flow_uv, dtype=np.float32)
    if f.ndim != 3 or f.shape[2] != 2:
        raise ValueError(f"{path}: flow must be (H, W, 2), got {f.shape}")
    path.parent.mkdir(parents=True, exist_ok=True)
    h, w = f.shape[:2]
    header = np.array([FLO_MAGIC], np.float32).tobytes() + np.array([w, h], np.int32).tobytes()
    path.write_bytes(header + np.ascontiguousarray(f).tobytes())


def read_flo(path: Path) -> np.ndarray:
    """(H, W, 2) float32 flow from a Middlebury .flo file."""
    path = Path(path)
    if not path.exists():
        raise FormatError(f"{path}: file missing")
    data = path.read_bytes()
    if len(data) < 12:
        raise FormatError(f"{path}: truncated header ({len(data)} bytes)")
    magic = np.frombuffer(data[:4], np.float32)[0]
    if magic != np.float32(FLO_MAGIC):
        raise FormatError(f"{path}: bad magic {magic!r}, expected {FLO_MAGIC}")
    w, h = (int(x) for x in np.frombuffer(data[4:12], np.int32))
    if w <= 0 or h <= 0 or w > 100_000 or h > 100_000:
        raise FormatError(f"{path}: implausible size {w}x{h}")
    need = 12 + w * h * 2 * 4
    if len(data) != need:
        raise FormatError(f"{path}: {len(data)} bytes, expected {need} for {w}x{h}")
    return np.frombuffer(data[12:], np.float32).reshape(h, w, 2).copy()


# --------------------------------------------------------------------------- TUM
def write_tum(path: Path, t_ns: np.ndarray, T_world_x: np.ndarray) -> None:
    """TUM trajectory: one line per pose, 't tx ty tz qx qy qz qw' (t in seconds)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    q = rot_to_quat(T_world_x[:, :3, :3])  # wxyz
    lines = []
    for tn, T, qq in zip(t_ns, T_world_x, q, strict=True):
        t = T[:3, 3]
        lines.append(
            f"{int(tn) // 1_000_000_000}.{int(tn) % 1_000_000_000:09d} {t[0]:.9f} {t[1]:.9f} {t[2]:.9f} "
            f"{qq[1]:.12f} {qq[2]:.12f} {qq[3]:.12f} {qq[0]:.12f}"
        )
    path.write_text("\n".join(lines) + "\n")


def read_tum(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(t_ns int64 (N,), T_world_x (N, 4, 4)) from a TUM file; '#' lines are comments."""
    path = Path(path)
    if not path.exists():
        raise FormatError(f"{path}: file missing")
    ts, Ts = [], []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        parts = s.split()
        if len(parts) != 8:
            raise FormatError(f"{path}:{n}: {len(parts)} columns, expected 8 (t tx ty tz qx qy qz qw)")
        try:
            vals = [float(p) for p in parts]
        except ValueError as e:
            raise FormatError(f"{path}:{n}: {e}") from None
        if not np.all(np.isfinite(vals)):
            raise FormatError(f"{path}:{n}: non-finite value")
        q = np.array([vals[7], vals[4], vals[5], vals[6]])
        if np.linalg.norm(q) < 1e-6:
            raise FormatError(f"{path}:{n}: zero quaternion")
        ts.append(_seconds_to_ns(parts[0]))
        Ts.append(make_T(quat_to_rot(q), vals[1:4]))
    if not Ts:
        raise FormatError(f"{path}: no poses")
    return np.array(ts, np.int64), np.array(Ts)


def _seconds_to_ns(text: str) -> int:
    """Exact nanoseconds of a decimal seconds string ('12.000000001'); other forms via float."""
    sec, dot, frac = text.partition(".")
    if sec.isdigit() and (not dot or frac.isdigit()) and len(frac) <= 9:
        return int(sec) * 1_000_000_000 + int((frac + "000000000")[:9])
    return int(round(float(text) * 1e9))


# --------------------------------------------------------------------------- CSV
def write_csv(path: Path, columns: list[str], rows: list[list[Any]]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(columns)
    w.writerows(rows)
    path.write_text(buf.getvalue())


def read_csv(path: Path, columns: list[str], int_columns: set[str] = frozenset()) -> dict[str, np.ndarray]:
    """Columns of a CSV file with exactly the given header, as arrays (int64 or float64)."""
    path = Path(path)
    if not path.exists():
        raise FormatError(f"{path}: file missing")
    lines = path.read_text().splitlines()
    if not lines:
        raise FormatError(f"{path}: empty file, expected header {','.join(columns)}")
    header = lines[0].strip().split(",")
    if header != columns:
        raise FormatError(f"{path}: header {lines[0]!r}, expected {','.join(columns)!r}")
    data: list[list[str]] = []
    for n, line in enumerate(lines[1:], 2):
        if not line.strip():
            continue
        parts = line.split(",")
        if len(parts) != len(columns):
            raise FormatError(f"{path}:{n}: {len(parts)} fields, expected {len(columns)}")
        data.append(parts)
    out: dict[str, np.ndarray] = {}
    for j, c in enumerate(columns):
        col = [r[j] for r in data]
        try:
            out[c] = np.array(
                [int(x) for x in col] if c in int_columns else [float(x) for x in col],
                dtype=np.int64 if c in int_columns else np.float64,
            )
        except ValueError as e:
            raise FormatError(f"{path}: column {c}: {e}") from None
        if c not in int_columns and not np.all(np.isfinite(out[c])):
            raise FormatError(f"{path}: column {c} holds non-finite values")
    return out


def read_frames_csv(path: Path) -> np.ndarray:
    """t_ns (N,) of frames.csv; frames must be 0..N-1 in order with increasing times."""
    d = read_csv(path, ["frame", "t_ns"], {"frame", "t_ns"})
    n = len(d["frame"])
    if n == 0:
        raise FormatError(f"{path}: no frames")
    if not np.array_equal(d["frame"], np.arange(n)):
        raise FormatError(f"{path}: frame column must be 0..{n - 1} in order")
    if np.any(np.diff(d["t_ns"]) <= 0):
        raise FormatError(f"{path}: t_ns must increase strictly")
    return d["t_ns"]


# --------------------------------------------------------------------------- JSON
def dumps_json(obj: Any) -> str:
    """Deterministic JSON text (sorted keys, fixed indentation, trailing newline)."""
    return json.dumps(obj, indent=1, sort_keys=True, default=_json_default) + "\n"


def _json_default(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.bool_):
        return bool(o)
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def read_json(path: Path) -> Any:
    path = Path(path)
    if not path.exists():
        raise FormatError(f"{path}: file missing")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise FormatError(f"{path}: invalid JSON: {e}") from None


# --------------------------------------------------------------------------- the sequence
META_KEYS = [
    "schema_version",
    "scenario",
    "seed",
    "image_size",
    "camera_hz",
    "K",
    "baseline_m",
    "T_body_cam0",
    "T_body_imu",
    "imu_hz",
    "imu_noise",
    "depth_scale_m",
    "classes",
    "instances",
]


@dataclass(frozen=True)
class Meta:
    """Parsed meta.json. K is 3x3, T_* are 4x4 float64 arrays."""

    raw: dict
    width: int
    height: int
    K: np.ndarray
    baseline_m: float
    T_body_cam0: np.ndarray
    T_body_imu: np.ndarray
    camera_hz: float
    imu_hz: float
    depth_scale_m: float
    instances: list[dict]

    @property
    def class_of(self) -> dict[int, int]:
        return {int(i["id"]): int(i["class_id"]) for i in self.instances}


def parse_meta(path: Path) -> Meta:
    return meta_from_dict(read_json(path), path)


def meta_from_dict(m: dict, path: Path | str = "meta.json") -> Meta:
    """Check and parse the content of a meta.json (``path`` names it in errors)."""
    if not isinstance(m, dict):
        raise FormatError(f"{path}: expected a JSON object")
    if type(m.get("schema_version")) is not int or m["schema_version"] != SCHEMA_VERSION:
        raise FormatError(
            f"{path}: schema_version {m.get('schema_version')!r}; this reader reads {SCHEMA_VERSION}. "
            "Regenerate the sequence with this version of bfm."
        )
    missing = [k for k in META_KEYS if k not in m]
    if missing:
        raise FormatError(f"{path}: missing keys {missing}")
    try:
        w, h = (int(x) for x in m["image_size"])
        K = np.array(m["K"], dtype=float)
        Tbc = np.array(m["T_body_cam0"], dtype=float)
        Tbi = np.array(m["T_body_imu"], dtype=float)
    except (TypeError, ValueError) as e:
        raise FormatError(f"{path}: malformed image_size/K/T_body_*: {e}") from None
    if K.shape != (3, 3) or Tbc.shape != (4, 4) or Tbi.shape != (4, 4):
        raise FormatError(f"{path}: K must be 3x3 and T_body_cam0 / T_body_imu 4x4")
    return Meta(
        m,
        w,
        h,
        K,
        float(m["baseline_m"]),
        Tbc,
        Tbi,
        float(m["camera_hz"]),
        float(m["imu_hz"]),
        float(m["depth_scale_m"]),
        list(m["instances"]),
    )


class Sequence:
    """Reader of a sequence folder. Opening checks that the layout is complete.

    >>> seq = Sequence("runs/demo/default")
    >>> rgb = seq.rgb(0)            # (H, W, 3) uint8
    >>> d = seq.depth_m(0)          # (H, W) float32 metres, 0 = no surface
    >>> T = seq.T_world_cam0        # (N, 4, 4)
    """

    def __init__(self, root: str | Path, check_files: bool = True):
        self.root = Path(root)
        if not self.root.is_dir():
            raise FormatError(f"{self.root}: not a sequence folder (it does not exist)")
        for f in ["meta.json", "frames.csv"]:
            if not (self.root / f).exists():
                raise FormatError(f"{self.root}: incomplete sequence, {f} is missing")
        self.meta = parse_meta(self.root / "meta.json")
        self.t_ns = read_frames_csv(self.root / "frames.csv")
        self.n = len(self.t_ns)
        if check_files:
            self._check_layout()

    def _check_layout(self) -> None:
        for f in REQUIRED_FILES:
            if not (self.root / f).exists():
                raise FormatError(f"{self.root}: incomplete sequence, {f} is missing")
        have = set(self.meta.raw.get("modalities", MODALITY_SETS["full"]))
        dirs = [(d, e, self.n) for d, e in FRAME_DIRS.items() if d in have]
        dirs += [(d, e, self.n - 1) for d, e in FLOW_DIRS.items() if d in have]
        for d, ext, count in dirs:
            for i in range(count):
                p = self.root / d / frame_name(i, ext)
                if not p.exists():
                    raise FormatError(f"{self.root}: incomplete sequence, {d}/{frame_name(i, ext)} is missing")

    @property
    def modalities(self) -> tuple[str, ...]:
        return tuple(self.meta.raw.get("modalities", MODALITY_SETS["full"]))

    def path(self, sub: str, i: int) -> Path:
        ext = FRAME_DIRS.get(sub) or FLOW_DIRS.get(sub) or "png"
        return self.root / sub / frame_name(i, ext)

    # per-frame data
    def rgb(self, i: int, cam: int = 0) -> np.ndarray:
        return read_png(self.path(f"cam{cam}/rgb", i), np.uint8, 3)

    def depth_m(self, i: int) -> np.ndarray:
        return decode_depth(read_png(self.path("cam0/depth", i), np.uint16, 1), self.meta.depth_scale_m)

    def instance(self, i: int) -> np.ndarray:
        return read_png(self.path("cam0/instance", i), np.uint16, 1)

    def flow(self, i: int) -> np.ndarray:
        return read_flo(self.path("cam0/flow", i))

    def flow_valid(self, i: int) -> np.ndarray:
        return read_png(self.path("cam0/flow_valid", i), np.uint8, 1) > 0

    # whole-sequence data
    @property
    def T_world_cam0(self) -> np.ndarray:
        return self._tum("gt/cam0.tum")

    @property
    def T_world_body(self) -> np.ndarray:
        return self._tum("gt/body.tum")

    def _tum(self, name: str) -> np.ndarray:
        t, T = read_tum(self.root / name)
        if len(t) != self.n or not np.array_equal(t, self.t_ns):
            raise FormatError(f"{self.root / name}: {len(t)} poses whose times differ from frames.csv ({self.n})")
        return T

    def imu(self) -> dict[str, np.ndarray]:
        return read_csv(self.root / "imu.csv", IMU_COLUMNS, {"t_ns"})

    def objects(self) -> dict[str, np.ndarray]:
        return read_csv(
            self.root / "gt/objects.csv",
            OBJECTS_COLUMNS,
            {"frame", "t_ns", "instance_id", "class_id", "moving", "pixels"},
        )

    def coco(self) -> dict:
        return read_json(self.root / "annotations/coco.json")


def objects_rows_pose(obj: dict[str, np.ndarray], k: int) -> np.ndarray:
    """T_world_obj of row k of objects.csv columns."""
    q = np.array([obj["qw"][k], obj["qx"][k], obj["qy"][k], obj["qz"][k]])
    return make_T(quat_to_rot(q), [obj["x"][k], obj["y"][k], obj["z"][k]])


# --------------------------------------------------------------------------- priors and runs
def write_detections(path: Path, detections: list[dict]) -> None:
    """detections/%06d.json: [{"id": tag in the instance image, "class_id", "score", "box_xyxy"}]."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(dumps_json(detections))


def read_detections(path: Path) -> list[dict]:
    d = read_json(path)
    if not isinstance(d, list):
        raise FormatError(f"{path}: expected a list of detections")
    for k, det in enumerate(d):
        miss = [key for key in ("id", "class_id", "score", "box_xyxy") if key not in det]
        if miss:
            raise FormatError(f"{path}: detection {k} lacks {miss}")
    return d


def write_priors_frame(
    root: Path,
    i: int,
    instance: np.ndarray | None = None,
    detections: list[dict] | None = None,
    flow_uv: np.ndarray | None = None,
    depth_m: np.ndarray | None = None,
    max_range_m: float = 655.0,
) -> None:
    """Write what is given of frame i of a priors folder ``root`` (= <seq>/priors/<name>)."""
    root = Path(root)
    if instance is not None:
        write_png(root / "instance" / frame_name(i, "png"), instance.astype(np.uint16))
        write_detections(root / "detections" / frame_name(i, "json"), detections or [])
    if flow_uv is not None:
        write_flo(root / "flow" / frame_name(i, "flo"), flow_uv)
    if depth_m is not None:
        write_png(root / "depth" / frame_name(i, "png"), encode_depth(depth_m, max_range_m))


class Priors:
    """Reader of ``<seq>/priors/<name>/``: per-frame instance tags (uint16), detections, flow
    (.flo) and depth (uint16 like the GT depth), each optional per kind; ``priors.json`` carries
    the producer's settings and timing ({"timing_ms_per_frame": {stage: ms}})."""

    def __init__(self, seq_root: str | Path, name: str):
        self.root = Path(seq_root) / "priors" / name
        if not self.root.is_dir():
            have = (
                sorted(p.name for p in (Path(seq_root) / "priors").glob("*"))
                if (Path(seq_root) / "priors").is_dir()
                else []
            )
            raise FormatError(f"{self.root}: no priors named '{name}' (this sequence has: {', '.join(have) or 'none'})")
        self.name = name
        meta = self.root / "priors.json"
        self.meta = read_json(meta) if meta.exists() else {}

    def has(self, kind: str) -> bool:
        return (self.root / kind).is_dir()

    def instance(self, i: int) -> np.ndarray:
        return read_png(self.root / "instance" / frame_name(i, "png"), np.uint16, 1)

    def detections(self, i: int) -> list[dict]:
        return read_detections(self.root / "detections" / frame_name(i, "json"))

    def flow(self, i: int) -> np.ndarray:
        return read_flo(self.root / "flow" / frame_name(i, "flo"))

    def depth_m(self, i: int, scale_m: float = DEPTH_SCALE_M) -> np.ndarray:
        return decode_depth(read_png(self.root / "depth" / frame_name(i, "png"), np.uint16, 1), scale_m)


class Run:
    """Reader of a SLAM run folder: trajectory.tum (T_world_cam0 per frame), targets.csv,
    run.json ({"frames", "frames_lost", "lost": [frame, ...], "timing": {"slam_fps", ...}})."""

    def __init__(self, root: str | Path):
        self.root = Path(root)
        if not self.root.is_dir():
            raise FormatError(f"{self.root}: not a run folder (it does not exist)")
        for f in ("trajectory.tum", "run.json"):
            if not (self.root / f).exists():
                raise FormatError(f"{self.root}: incomplete run, {f} is missing")
        self.meta = read_json(self.root / "run.json")
        self.t_ns, self.T_world_cam0 = read_tum(self.root / "trajectory.tum")

    def targets(self) -> dict[str, np.ndarray]:
        p = self.root / "targets.csv"
        if not p.exists():
            return {
                c: np.zeros(0, np.int64 if c in ("frame", "t_ns", "track_id", "class_id", "moving") else float)
                for c in TARGET_COLUMNS
            }
        return read_csv(p, TARGET_COLUMNS, {"frame", "t_ns", "track_id", "class_id", "moving"})
