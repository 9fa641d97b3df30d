"""External baseline: the real ORB-SLAM3 stereo through the optional `pyorbslam3` package (GPL,
not a dependency: `pip install pyorbslam3`), run in its own process.

    bfm baseline orbslam3 --seq DIR --out RUN --vocabulary PATH[.gz]

Writes the run output of DESIGN.md: trajectory.tum (T_world_cam0 per frame, ORB-SLAM3's world is
its first camera), an empty targets.csv, run.json ({"lost": frames without a valid pose, timing}).
A frame without a valid pose keeps the last valid one (and is reported lost), so the trajectory
has every frame. ORB-SLAM3's bag of words only serves relocalisation and loop closure; the
vocabulary in ../shared/orb_vocabulary/ is a stand-in for the official ORBvoc.txt.
"""

from __future__ import annotations

import argparse
import gzip
import importlib.util
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from sim import format as fmt

INSTALL_HINT = "pyorbslam3 is not installed (an optional GPL package: pip install pyorbslam3)"


def available() -> bool:
    return importlib.util.find_spec("pyorbslam3") is not None


def settings_yaml(meta: fmt.Meta, features: int = 1500) -> str:
    """ORB-SLAM3 (settings v1.0) for our rectified pair, given as two identical pinhole cameras
    without distortion and the right camera at +b along x (the "Rectified" type crashes when
    ORB-SLAM3 prints its settings)."""
    K, b = meta.K, meta.baseline_m
    lines = ["%YAML:1.0", 'File.version: "1.0"', 'Camera.type: "PinHole"']
    for c in (1, 2):
        lines += [
            f"Camera{c}.fx: {K[0, 0]:.6f}",
            f"Camera{c}.fy: {K[1, 1]:.6f}",
            f"Camera{c}.cx: {K[0, 2]:.6f}",
            f"Camera{c}.cy: {K[1, 2]:.6f}",
        ] + [f"Camera{c}.{k}: 0.0" for k in ("k1", "k2", "p1", "p2")]
    T = [1, 0, 0, b, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]
    lines += [
        "Stereo.T_c1_c2: !!opencv-matrix",
        "  rows: 4",
        "  cols: 4",
        "  dt: f",
        "  data: [" + ", ".join(f"{x:.6f}" for x in T) + "]",
        "Stereo.ThDepth: 40.0",
        f"Camera.width: {meta.width}",
        f"Camera.height: {meta.height}",
        f"Camera.fps: {max(1, round(meta.camera_hz))}",
        "Camera.RGB: 1",
        f"ORBextractor.nFeatures: {features}",
        "ORBextractor.scaleFactor: 1.2",
        "ORBextractor.nLevels: 8",
        "ORBextractor.iniThFAST: 20",
        "ORBextractor.minThFAST: 7",
        "Viewer.KeyFrameSize: 0.05",
        "Viewer.KeyFrameLineWidth: 1.0",
        "Viewer.GraphLineWidth: 0.9",
        "Viewer.PointSize: 2.0",
        "Viewer.CameraSize: 0.08",
        "Viewer.CameraLineWidth: 3.0",
        "Viewer.ViewpointX: 0.0",
        "Viewer.ViewpointY: -0.7",
        "Viewer.ViewpointZ: -1.8",
        "Viewer.ViewpointF: 500.0",
        "",
    ]
    return "\n".join(lines)


def vocabulary_file(path: Path, tmp: Path) -> Path:
    if not path.exists():
        raise FileNotFoundError(
            f"ORB vocabulary {path} does not exist (../shared/orb_vocabulary/synthvoc_k10L6.txt.gz "
            "is one, or the official ORBvoc.txt)"
        )
    if path.suffix == ".gz":
        out = tmp / path.stem
        with gzip.open(path, "rb") as src, out.open("wb") as dst:
            shutil.copyfileobj(src, dst)
        return out
    return path


def run_inprocess(seq_dir: Path, out: Path, vocabulary: Path) -> dict:
    import pyorbslam3 as pos

    seq = fmt.Sequence(seq_dir)
    out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as td:
        td = Path(td)
        (td / "stereo.yaml").write_text(settings_yaml(seq.meta))
        voc = vocabulary_file(vocabulary, td)
        slam = pos.Slam(str(voc), str(td / "stereo.yaml"), pos.Sensor.STEREO)
        poses, lost, last = [], [], np.eye(4)
        t0 = time.perf_counter()
        try:
            for i in range(seq.n):
                r = slam.track_stereo(seq.rgb(i, 0), seq.rgb(i, 1), float(seq.t_ns[i]) * 1e-9)
                if r.pose_valid:
                    last = np.asarray(r.pose_wc, float)
                else:
                    lost.append(i)
                poses.append(last.copy())
        finally:
            secs = time.perf_counter() - t0
            slam.shutdown()
    fmt.write_tum(out / "trajectory.tum", seq.t_ns, np.array(poses))
    fmt.write_csv(out / "targets.csv", fmt.TARGET_COLUMNS, [])
    meta = {
        "mode": "orbslam3-stereo",
        "frames": seq.n,
        "frames_lost": len(lost),
        "lost": lost,
        "timing": {"slam_fps": seq.n / max(secs, 1e-9), "seconds": secs},
        "sequence": str(seq_dir),
    }
    (out / "run.json").write_text(fmt.dumps_json(meta))
    return meta


def run(seq_dir: str | Path, out: str | Path, vocabulary: str | Path, timeout_s: float = 3600) -> dict:
    """Run ORB-SLAM3 in its own process (its crashes and GPL code stay out of ours)."""
    if not available():
        raise RuntimeError(INSTALL_HINT)
    cmd = [
        sys.executable,
        "-m",
        "eval.baselines.orbslam3",
        "--seq",
        str(seq_dir),
        "--out",
        str(out),
        "--vocabulary",
        str(vocabulary),
    ]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s)
    if p.returncode != 0:
        raise RuntimeError(f"ORB-SLAM3 failed (exit {p.returncode}): {p.stderr.strip()[-500:]}")
    return json.loads((Path(out) / "run.json").read_text())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="ORB-SLAM3 stereo on a bfm sequence (in this process)")
    ap.add_argument("--seq", type=Path, required=True)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--vocabulary", type=Path, required=True)
    a = ap.parse_args(argv)
    run_inprocess(a.seq, a.out, a.vocabulary)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
