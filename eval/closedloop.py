"""`bfm run`: a closed-loop scenario. A policy drives the agent of ``bfm/Recon-v0`` from the
online perception output while the SLAM module runs frame by frame.

    bfm run --scenario default --policy track --steps 100 --out runs/loop

writes the run output of `bfm slam` (trajectory.tum, targets.csv, map.ply, run.json, which also
holds the episode: policy, steps, reward, how it ended) plus the sequence the agent lived through
(``RUN/sequence/``, the sequence format with all ground truth), so that
``bfm eval --seq RUN/sequence --run RUN`` scores it like any other run.

Frames: SLAM estimates poses in its own world frame (the first camera, gravity-aligned once the
IMU is initialised). The policies steer in the scenario's map frame; the runner anchors SLAM's
trajectory there with the launch pose (the one fix an operator has at the start, from
``info["T_world_cam0"]`` of reset) and nothing else from ground truth.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

from perception.slam.system import SlamConfig
from sim.geometry import inv_T

RUN_ENTRIES = {"trajectory.tum", "targets.csv", "map.ply", "run.json", "sequence"}


def run_closed_loop(
    scenario: str,
    policy: str,
    out: str | Path,
    steps: int | None = None,
    seed: int = 0,
    priors: str = "learned",
    cfg: SlamConfig | None = None,
    size: tuple[int, int] | None = None,
    waypoints: np.ndarray | None = None,
    seg_weights: str | Path | None = None,
    feed: str | None = None,
    overwrite: bool = False,
    progress: bool = True,
) -> dict:
    """Run one episode; returns the run.json content."""
    from perception.online import PerceptionWrapper
    from perception.priors import DEFAULT_SEG_WEIGHTS
    from sim.env import ReconEnv
    from sim.generate import prepare_output
    from sim.policies import POLICIES, Patrol, Track, Waypoints

    if policy not in POLICIES:
        raise ValueError(f"unknown policy {policy!r}; choose one of {', '.join(POLICIES)}")
    if policy == "waypoints" and waypoints is None:
        raise ValueError("--policy waypoints needs --waypoints X,Y[;X,Y...] (map metres)")
    if steps is not None and steps < 1:
        raise ValueError(f"--steps must be at least 1, got {steps}")
    cfg = (cfg or SlamConfig()).resolved()
    out = Path(out)
    env = ReconEnv(scenario, size=size, max_steps=steps, record=None)  # a bad scenario fails before any write
    prepare_output(out, overwrite, RUN_ENTRIES, "closed-loop run")
    env.record = str(out / "sequence")
    server = None
    if feed:
        from perception.feed import FeedServer

        try:
            server = FeedServer(feed)
        except OSError as e:  # the feed is an extra: the run goes on without it
            print(f"bfm run: warning: {e}; running without the live feed", file=sys.stderr)
    kw = {"feed": server}
    if priors == "learned":
        kw["seg_weights"] = seg_weights or DEFAULT_SEG_WEIGHTS
    live = PerceptionWrapper(env, priors=priors, cfg=cfg, **kw)
    t0 = time.perf_counter()
    bar = None
    try:
        obs, info = live.reset(seed=seed)
        T_body_cam0 = env.sensor_meta().T_body_cam0
        route = env.planned_route()
        cruise = env.cfg.agent.speed_mps
        if policy == "patrol":
            pol = Patrol(env.action_limits, cruise, route)
        elif policy == "waypoints":
            pol = Waypoints(env.action_limits, cruise, waypoints)
        else:
            pol = Track(env.action_limits, cruise, route)
        n_steps = env.max_steps
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=n_steps, unit="step", desc=f"run {policy}", file=sys.stderr)
        total_reward, terminated, truncated, k = 0.0, False, False, 0
        while not (terminated or truncated):
            est = live.last
            A = live.to_map()  # SLAM world -> map, anchored at the launch pose
            T_map_body = A @ est.T_world_cam0 @ inv_T(T_body_cam0)
            R, p = A[:3, :3], A[:3, 3]
            targets = [
                {**t, "position": list(R @ t["position"] + p), "velocity": list(R @ t["velocity"])} for t in est.targets
            ]
            action = pol.act(T_map_body, targets)
            obs, reward, terminated, truncated, info = live.step(action)
            total_reward += float(reward)
            k += 1
            if bar is not None:
                bar.update(1)
        seconds = time.perf_counter() - t0
        seen = list(info["localised"])
        localised = list(info["localised_estimates"])
    finally:
        if bar is not None:
            bar.close()
        env.close()  # finishes RUN/sequence
        if server is not None:
            server.close()
    slam = live.live.slam
    r = slam.result()
    episode = {
        "scenario": scenario,
        "policy": policy,
        "seed": seed,
        "steps": k,
        "reward": total_reward,
        "terminated": bool(terminated),
        "truncated": bool(truncated),
        "targets_localised": localised,  # an estimate of the right class within 5 m of the truth
        "targets_seen": seen,  # in view within range (the bare environment's reward)
        "waypoints": None if waypoints is None else np.asarray(waypoints).tolist(),
        "loop_steps_per_s": k / max(seconds, 1e-9),
        "perception_ms_per_frame": live.live.timing_ms(),
    }
    slam.write(
        out,
        r,
        {"sequence": str(out / "sequence"), "priors": priors if cfg.mode == "full" else None, "closed_loop": episode},
    )
    return json.loads((out / "run.json").read_text())
