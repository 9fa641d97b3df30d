"""SLAM speed and memory over a long run (issue: >= 10 frames/s at 640x480 on 2 cores with the
priors precomputed; memory flat over 2,000 frames, the window bounds it).

    python -m eval.slam_bench [--scenario endurance] [--frames 2000] [--priors gt] [--out DIR] [--set KEY=VALUE ...]

Generates the scenario once into the benchmark cache (or reuses it), runs `bfm slam`'s
DynamicSLAM over its first ``--warm`` frames untimed (the compiled kernels compile or load
there) and then over it and samples the process's resident memory every ``--every`` frames. Prints
SLAM frames/s (the per-frame work, images and priors read from disk excluded, as ORB-SLAM's
figure is quoted), the process's CPU time per frame over the run (all threads, reading included:
on a shared machine steadier than frames/s, which its load moves) and the cores it kept busy, the
median per-stage ms, the RSS at a few points and its growth per 1,000 frames over the second half
of the run; writes slam_bench.json (and the run output) to --out.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np


def rss_mb() -> float:
    """Resident memory of this process (MB), from /proc (Linux)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def slam_bench(
    scenario: str = "endurance",
    frames: int | None = None,
    priors: str = "gt",
    out: str | Path = "runs/bench/slam",
    cache: str | Path = "runs/cache",
    every: int = 50,
    imu: str = "loose",
    progress: bool = True,
    limit: int | None = None,
    read_ahead: int = 2,
    settings: dict | None = None,
    warm: int = 20,
) -> dict:
    from eval.bench import sequence_for
    from perception.slam.system import DynamicSLAM, SlamConfig, open_priors
    from sim import format as fmt

    cfg = SlamConfig(**{"imu": imu, **(settings or {})}).resolved()  # a value it refuses: before any work
    seq_dir, reused = sequence_for(scenario, frames, Path(cache), progress)
    seq = fmt.Sequence(seq_dir)
    n = min(seq.n, limit) if limit else seq.n
    # a throwaway run over the first frames first: the compiled kernels (numba) are compiled there
    # (the first run after an install or a change to them: ~30 s) or loaded from their cache, and
    # not inside the timing
    t_warm = time.perf_counter()
    if warm > 0:
        pre = open_priors(seq, priors)
        try:
            DynamicSLAM(seq.meta, cfg, imu=seq.imu()).run(seq, pre, progress=False, read_ahead=0, limit=min(warm, n))
        finally:
            if pre is not None:
                pre.close()
    t_warm = time.perf_counter() - t_warm
    src = open_priors(seq, priors)
    slam = DynamicSLAM(seq.meta, cfg, imu=seq.imu())
    samples = []
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=n, unit="frame", desc="slam bench", file=sys.stderr)

    def on_frame(k):
        if k % every == 0 or k == n - 1:
            samples.append((k + 1, rss_mb()))
        if bar is not None:
            bar.update(1)

    t0, c0 = time.perf_counter(), time.process_time()
    try:
        slam.run(seq, src, progress=False, on_frame=on_frame, read_ahead=read_ahead, limit=n)
    finally:
        if src is not None:
            src.close()
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    if bar is not None:
        bar.close()
    r = slam.result()
    out = Path(out)
    slam.write(out, r, {"sequence": str(seq_dir), "priors": priors})
    fr = np.array([s[0] for s in samples], float)
    m = np.array([s[1] for s in samples])
    half = fr >= fr[-1] / 2
    # None where the second half holds fewer than two samples (a short run): NaN is not JSON
    slope = float(np.polyfit(fr[half], m[half], 1)[0] * 1000) if half.sum() >= 2 else None
    timing = {k: float(np.median(v)) for k, v in slam.timing.items() if v}
    res = {
        "sequence": str(seq_dir),
        "sequence_reused": reused,
        "frames": n,
        "image_size": [seq.meta.width, seq.meta.height],
        "priors": priors,
        "imu": imu,
        "read_ahead": read_ahead,
        "settings": settings or {},
        "warm_up": {"frames": min(warm, n) if warm > 0 else 0, "seconds": t_warm},
        "slam_fps": r["fps"],
        "loop_fps_with_reading": n / wall,
        # the work itself, steadier than frames/s on a shared machine: the process's CPU time over
        # the run (all its threads, the reading included) per frame, and the cores it kept busy
        "cpu_ms_per_frame": 1000 * cpu / n,
        "cores_busy": cpu / wall,
        "median_ms_per_stage": timing,
        "frames_lost": len(r["lost"]),
        "rss_mb": [[int(a), float(b)] for a, b in samples],
        "rss_growth_mb_per_1000_frames_second_half": slope,
        "tracks": len(slam.tracker.tracks),
    }
    (out / "slam_bench.json").write_text(json.dumps(res, indent=1) + "\n")
    return res


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m eval.slam_bench", description=__doc__.split("\n\n")[0])
    p.add_argument("--scenario", default="endurance")
    p.add_argument("--frames", type=int, help="frames (default: the scenario's)")
    p.add_argument("--priors", default="gt", help="gt or a priors name under the sequence")
    p.add_argument("--imu", choices=["loose", "tight", "off"], default="loose")
    p.add_argument("--out", default="runs/bench/slam")
    p.add_argument("--cache", default="runs/cache")
    p.add_argument("--every", type=int, default=50, help="sample memory every N frames")
    p.add_argument("--limit", type=int, help="only the first N frames of the sequence")
    p.add_argument("--quiet", action="store_true")
    p.add_argument(
        "--read-ahead",
        type=int,
        default=2,
        help="frames read and prepared ahead on two threads (0: all in the SLAM thread; frames/s excludes reading)",
    )
    p.add_argument("--set", nargs="+", default=[], metavar="KEY=VALUE", help="SlamConfig fields, as `bfm slam --set`")
    p.add_argument(
        "--warm",
        type=int,
        default=20,
        help="frames run once, untimed, before the timed run: the compiled kernels are compiled or loaded there",
    )
    a = p.parse_args(argv)
    from eval.sweep import parse_settings

    try:
        settings = parse_settings(a.set)
        if "imu" in settings:
            raise ValueError("--set imu: use --imu")
        args = (a.scenario, a.frames, a.priors, a.out, a.cache, a.every, a.imu, not a.quiet, a.limit, a.read_ahead)
        r = slam_bench(*args, settings, a.warm)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    pts = r["rss_mb"]
    marks = [pts[0], pts[len(pts) // 4], pts[len(pts) // 2], pts[-1]]
    print(
        f"{r['frames']} frames at {r['image_size'][0]}x{r['image_size'][1]}: SLAM {r['slam_fps']:.1f} frames/s "
        f"({r['loop_fps_with_reading']:.1f} with reading), {r['frames_lost']} lost; CPU {r['cpu_ms_per_frame']:.0f} ms "
        f"a frame on {r['cores_busy']:.2f} cores; RSS "
        + ", ".join(f"{m:.0f} MB at {k}" for k, m in marks)
        + "; growth "
        + (
            "n/a (too few memory samples: run more frames or lower --every)"
            if r["rss_growth_mb_per_1000_frames_second_half"] is None
            else f"{r['rss_growth_mb_per_1000_frames_second_half']:.1f} MB per 1000 frames (second half)"
        )
    )
    print("ms/frame: " + ", ".join(f"{k} {v:.1f}" for k, v in r["median_ms_per_stage"].items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
