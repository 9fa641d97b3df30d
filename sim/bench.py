"""Simulator benchmark (`make bench`): labelled stereo frames/s next to MuJoCo's own rendering rate.

In one run, on one scenario: (1) MuJoCo alone renders the left and right RGB images of every
frame of the sequence (same world, same trajectory, same renderer settings: the floor any
labelled generator pays); (2) `generate` writes the full labelled sequence (both images, depth,
instances, flow, IMU, poses, COCO). Reports both rates, their ratio and the peak memory, and
writes them as JSON. Run it on an otherwise idle machine; quote medians of repeats.
"""

from __future__ import annotations

import argparse
import json
import platform
import resource
import tempfile
import time
from pathlib import Path

import numpy as np

import sim  # noqa: F401 - registers bfm/Recon-v0
from sim import config
from sim.generate import generate
from sim.world import build_world


def mujoco_only_rate(cfg, seed: int) -> float:
    """Stereo pairs per second for rendering the sequence's RGB images with nothing else."""
    from sim.mjcf import compile_world
    from sim.render import import_mujoco, rgb_renderer

    mujoco = import_mujoco()
    world = build_world(cfg, seed)
    comp = compile_world(world)
    data = mujoco.MjData(comp.model)
    states = []
    snap = world.sample()
    for i in range(len(world.times)):  # pose the scene up front: only rendering is timed
        comp.pose(data, snap, i)
        states.append((data.mocap_pos.copy(), data.mocap_quat.copy(), data.qpos.copy()))
    with rgb_renderer(comp.model, world, cfg.render) as r:
        r.rgb(data, comp.cam_ids[0])  # warm-up
        t0 = time.perf_counter()
        for mp, mq, qp in states:
            data.mocap_pos[:], data.mocap_quat[:], data.qpos[:] = mp, mq, qp
            mujoco.mj_kinematics(comp.model, data)
            mujoco.mj_camlight(comp.model, data)
            r.rgb(data, comp.cam_ids[0])
            r.rgb(data, comp.cam_ids[1])
        dt = time.perf_counter() - t0
    return len(states) / dt


def env_steps_per_s(scenario: str, steps: int = 30, seed: int = 0) -> float:
    """Steps per second of bfm/Recon-v0 (rendering the stereo pair and the label pass per step)."""
    import gymnasium

    env = gymnasium.make("bfm/Recon-v0", scenario=scenario)
    env.reset(seed=seed)
    t0 = time.perf_counter()
    for _ in range(steps):
        env.step(np.array([0.4, 0.05] + [0.0] * (env.action_space.shape[0] - 2), np.float32))
    dt = time.perf_counter() - t0
    env.close()
    return steps / dt


def run(scenario: str, frames: int, repeats: int, out: Path | None, antialias: bool | None = None) -> dict:
    over = {"frames": frames}
    if antialias is not None:
        over["render"] = {"antialias": antialias}
    cfg = config.load(scenario, over)
    mj, gen, e2e = [], [], []
    for _ in range(repeats):
        mj.append(mujoco_only_rate(cfg, cfg.seed))
        with tempfile.TemporaryDirectory() as d:
            s = generate(cfg, Path(d) / "seq", progress=False)
            gen.append(s.frame_fps)
            e2e.append(s.fps)
    res = {
        "scenario": f"{cfg.name}-v{cfg.version}",
        "frames": frames,
        "image_size": [cfg.camera.width, cfg.camera.height],
        "antialias": cfg.render.antialias,
        "shadows": cfg.render.shadows,
        "repeats": repeats,
        "labelled_fps_median": float(np.median(gen)),
        "labelled_fps_end_to_end_median": float(np.median(e2e)),
        "mujoco_stereo_fps_median": float(np.median(mj)),
        "ratio_median": float(np.median(np.array(gen) / np.array(mj))),
        "labelled_fps_all": gen,
        "mujoco_stereo_fps_all": mj,
        "env_steps_per_s": env_steps_per_s(scenario),
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "machine": f"{platform.processor() or platform.machine()}, {__import__('os').cpu_count()} cores",
    }
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        (out / "sim_bench.json").write_text(json.dumps(res, indent=1) + "\n")
    return res


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenario", default="default")
    p.add_argument("--frames", type=int, default=40)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--out", type=Path, default=Path("runs/bench"))
    p.add_argument("--no-antialias", action="store_true", help="render without multisampling")
    a = p.parse_args(argv)
    r = run(a.scenario, a.frames, a.repeats, a.out, False if a.no_antialias else None)
    print(
        f"scenario {r['scenario']}, {r['frames']} frames at {r['image_size'][0]}x{r['image_size'][1]}, "
        f"antialias {r['antialias']}, shadows {r['shadows']}, {r['repeats']} repeats, {r['machine']}"
    )
    print(
        f"  labelled stereo frames/s (all modalities): {r['labelled_fps_median']:.2f} "
        f"({r['labelled_fps_end_to_end_median']:.2f} with world building and set-up)"
    )
    print(f"  MuJoCo alone, stereo RGB pairs/s:          {r['mujoco_stereo_fps_median']:.2f}")
    print(f"  ratio labelled / MuJoCo:                   {r['ratio_median']:.2f}")
    print(f"  Gymnasium env steps/s (bfm/Recon-v0):      {r['env_steps_per_s']:.2f}")
    print(f"  peak memory:                               {r['peak_rss_mb']:.0f} MB")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
