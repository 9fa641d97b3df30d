"""`bfm generate`: simulate a scenario and write one labelled sequence (sim.format layout).

``generate(scenario, out, seed)`` is the library call; the CLI only parses arguments.
The same scenario and seed give the same bytes.
"""

from __future__ import annotations

import shutil
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sim import format as fmt
from sim.config import Scenario
from sim.geometry import rot_to_quat
from sim.groundtruth import coco_annotations, imu_measurements, optical_flow
from sim.world import World, build_world

#: what a sequence folder may hold; --overwrite removes these and nothing else
SEQUENCE_ENTRIES = {"meta.json", "frames.csv", "imu.csv", "cam0", "cam1", "gt", "annotations", "priors", "preview"}
MOVING_SPEED_MPS = 0.05  # objects.csv 'moving' = speed of the rigid-body centre above this


class OutputError(ValueError):
    pass


@dataclass
class Summary:
    out: Path
    frames: int
    targets: int
    targets_seen: int
    seconds: float  # end to end: world, model, renderer, frames, tables
    frame_seconds: float = 0.0  # the per-frame loop and the tables alone

    @property
    def frame_fps(self) -> float:
        return self.frames / max(self.frame_seconds, 1e-9)

    @property
    def fps(self) -> float:
        return self.frames / max(self.seconds, 1e-9)

    def line(self) -> str:
        return (
            f"wrote {self.out}: {self.frames} frames, {self.targets_seen}/{self.targets} targets seen, "
            f"{self.seconds:.1f} s, {self.fps:.2f} frames/s"
        )


def prepare_output(out: Path, overwrite: bool) -> None:
    """Refuse a folder that holds data unless overwrite; with overwrite remove only sequence files."""
    if out.exists() and not out.is_dir():
        raise OutputError(f"{out} exists and is not a folder")
    if out.is_dir() and any(out.iterdir()):
        entries = {p.name for p in out.iterdir()}
        if not overwrite:
            raise OutputError(
                f"{out} already holds data ({', '.join(sorted(entries)[:5])}); "
                "pass --overwrite to replace a sequence there, or choose another --out"
            )
        foreign = sorted(entries - SEQUENCE_ENTRIES)
        if foreign:
            raise OutputError(
                f"{out} holds files that are not part of a sequence ({', '.join(foreign[:5])}); "
                "--overwrite only replaces sequences: choose another --out"
            )
        for name in entries:
            p = out / name
            shutil.rmtree(p) if p.is_dir() else p.unlink()
    out.mkdir(parents=True, exist_ok=True)


def generate(
    cfg: Scenario,
    out: str | Path,
    seed: int | None = None,
    overwrite: bool = False,
    progress: bool = True,
    modalities: str = "full",
) -> Summary:
    """Simulate ``cfg`` and write the sequence to ``out``. Returns a Summary.

    modalities: "full" (everything of the format) or "seg" (left image, depth, instances, COCO,
    poses and IMU: no right image, no flow; for segmentation training sets, ~1.8x faster).
    meta.json lists the per-frame folders written under "modalities"."""
    if modalities not in fmt.MODALITY_SETS:
        raise ValueError(f"modalities must be one of {', '.join(fmt.MODALITY_SETS)}, got {modalities!r}")
    stereo = "cam1/rgb" in fmt.MODALITY_SETS[modalities]
    flow = "cam0/flow" in fmt.MODALITY_SETS[modalities]
    from sim.mjcf import compile_world
    from sim.render import SceneRenderer, import_mujoco

    out = Path(out)
    seed = cfg.seed if seed is None else int(seed)
    mujoco = import_mujoco()  # a missing GL backend fails here, before anything is written
    prepare_output(out, overwrite)
    t_start = time.perf_counter()
    world = build_world(cfg, seed)
    comp = compile_world(world)

    data = mujoco.MjData(comp.model)
    rig = world.rig
    W, H = rig.width, rig.height
    K = rig.K
    n = cfg.frames
    t_ns = world.t_ns
    T_body_cam0 = rig.T_body_cam0
    class_of = {tg.id: tg.class_id for tg in world.targets}
    ds = fmt.DEPTH_SCALE_M
    cam_T, body_T_list, obj_rows, annotations = [], [], [], []
    seen: set[int] = set()
    pool = ThreadPoolExecutor(max_workers=2)
    jobs = []
    bar = _progress(n, progress)
    renderer = SceneRenderer(comp.model, W, H, shadows=cfg.render.shadows, fog=world.haze > 0)
    labeller = SceneRenderer(comp.model, W, H, multisample=False)  # ids and depth from one exact pass
    try:
        prev = None
        t_loop = time.perf_counter()
        snap = world.sample()
        for i in range(n):
            body_T = comp.pose(data, snap, i)
            T_wb = snap.T_world_body[i]
            T_wc0 = T_wb @ T_body_cam0
            rgb0 = renderer.rgb(data, comp.cam_ids[0])
            rgb1 = renderer.rgb(data, comp.cam_ids[1]) if stereo else None
            geom, depth_f = labeller.geom_ids_depth(data, comp.cam_ids[0])
            body = np.where(geom >= 0, comp.model.geom_bodyid[np.maximum(geom, 0)], -1)
            inst = np.where(geom >= 0, comp.geom_instance[np.maximum(geom, 0)], 0).astype(np.uint16)
            depth_q = fmt.encode_depth(depth_f, rig.max_range_m, ds)
            depth_m = fmt.decode_depth(depth_q, ds)
            jobs += [
                pool.submit(fmt.write_png, out / "cam0/rgb" / fmt.frame_name(i, "png"), rgb0),
                pool.submit(fmt.write_png, out / "cam0/depth" / fmt.frame_name(i, "png"), depth_q),
                pool.submit(fmt.write_png, out / "cam0/instance" / fmt.frame_name(i, "png"), inst),
            ]
            if stereo:
                jobs.append(pool.submit(fmt.write_png, out / "cam1/rgb" / fmt.frame_name(i, "png"), rgb1))
            if prev is not None and flow:
                _write_flow(pool, jobs, out, i - 1, prev, depth_m, T_wc0, body_T, K)
            ids, counts = np.unique(inst[inst > 0], return_counts=True)
            pix = dict(zip(ids.tolist(), counts.tolist(), strict=True))
            seen.update(k for k, c in pix.items() if c > 0)
            for tg in world.targets:
                T, v = snap.targets[tg.id][0][i], snap.targets[tg.id][1][i]
                q = rot_to_quat(T[:3, :3])
                speed = float(np.linalg.norm(v))
                obj_rows.append(
                    [
                        i,
                        int(t_ns[i]),
                        tg.id,
                        tg.class_id,
                        *_fmt(T[:3, 3]),
                        *_fmt([q[1], q[2], q[3], q[0]]),
                        *_fmt(v),
                        int(speed > MOVING_SPEED_MPS),
                        pix.get(tg.id, 0),
                    ]
                )
            annotations += coco_annotations(inst, i, class_of, len(annotations) + 1)
            cam_T.append(T_wc0)
            body_T_list.append(T_wb)
            prev = (depth_m, depth_f, body, T_wc0, body_T)
            bar(i + 1)
            if len(jobs) > 64:  # surface write errors early and keep the queue short
                for j in [j for j in jobs if j.done()]:
                    j.result()
                jobs = [j for j in jobs if not j.done()]
        for j in jobs:
            j.result()
    finally:
        renderer.close()
        labeller.close()
        pool.shutdown(wait=True)
    _write_tables(out, world, t_ns, np.array(cam_T), np.array(body_T_list), obj_rows, annotations, seed, modalities)
    now = time.perf_counter()
    return Summary(out, n, len(world.targets), len(seen), now - t_start, now - t_loop)


def _fmt(x) -> list[str]:
    return [f"{float(v):.9f}" for v in x]


def _write_flow(pool, jobs, out: Path, i: int, prev, depth_t1_m, T_wc_t1, body_T_t1, K) -> None:
    depth_m, depth_f, body, T_wc, body_T = prev
    flow, valid = optical_flow(depth_m, body, K, T_wc, T_wc_t1, body_T, body_T_t1, depth_t1_m, depth_f)
    jobs.append(pool.submit(fmt.write_flo, out / "cam0/flow" / fmt.frame_name(i, "flo"), flow))
    jobs.append(pool.submit(fmt.write_png, out / "cam0/flow_valid" / fmt.frame_name(i, "png"), valid.astype(np.uint8)))


def _write_tables(
    out: Path, world: World, t_ns, cam_T, body_T, obj_rows, annotations, seed: int, modalities: str
) -> None:
    cfg = world.scenario
    rig = world.rig
    fmt.write_csv(out / "frames.csv", ["frame", "t_ns"], [[i, int(t)] for i, t in enumerate(t_ns)])
    fmt.write_tum(out / "gt/cam0.tum", t_ns, cam_T)
    fmt.write_tum(out / "gt/body.tum", t_ns, body_T)
    fmt.write_csv(out / "gt/objects.csv", fmt.OBJECTS_COLUMNS, obj_rows)
    # IMU from the first frame to the last, at a whole multiple of the frame rate
    ratio = int(round(cfg.imu.hz / cfg.camera.hz))
    k = np.arange((cfg.frames - 1) * ratio + 1)
    imu_ns = np.rint(k * (1e9 / cfg.imu.hz)).astype(np.int64) + int(t_ns[0])
    rng = np.random.default_rng([seed, 2])
    gyro, acc, bg, ba = imu_measurements(world.agent, imu_ns / 1e9, cfg.imu, rng)
    fmt.write_csv(
        out / "imu.csv",
        fmt.IMU_COLUMNS,
        [
            [int(t), *(f"{x:.9g}" for x in g), *(f"{x:.9g}" for x in a)]
            for t, g, a in zip(imu_ns, gyro, acc, strict=True)
        ],
    )
    fmt.write_csv(
        out / "gt/imu_bias.csv",
        fmt.BIAS_COLUMNS,
        [[int(t), *(f"{x:.9g}" for x in g), *(f"{x:.9g}" for x in a)] for t, g, a in zip(imu_ns, bg, ba, strict=True)],
    )
    coco = {
        "info": {"description": f"bfm sequence, scenario {cfg.name}-v{cfg.version}, seed {seed}"},
        "images": [
            {"id": i, "file_name": f"cam0/rgb/{fmt.frame_name(i, 'png')}", "width": rig.width, "height": rig.height}
            for i in range(cfg.frames)
        ],
        "categories": [{"id": k, "name": v, "supercategory": "combat unit"} for k, v in fmt.CLASSES.items()],
        "annotations": annotations,
    }
    (out / "annotations").mkdir(parents=True, exist_ok=True)
    (out / "annotations/coco.json").write_text(fmt.dumps_json(coco))
    from sim.render import import_mujoco

    mujoco = import_mujoco()

    meta = {
        "schema_version": fmt.SCHEMA_VERSION,
        "generator": {"name": "bfm", "mujoco": mujoco.__version__},
        "scenario": cfg.to_dict(),
        "seed": seed,
        "frames": cfg.frames,
        "modalities": list(fmt.MODALITY_SETS[modalities]),
        "image_size": [rig.width, rig.height],
        "camera_hz": cfg.camera.hz,
        "K": rig.K.tolist(),
        "fovy_deg": float(np.degrees(rig.fovy_rad)),
        "baseline_m": rig.baseline_m,
        "max_range_m": rig.max_range_m,
        "T_body_cam0": rig.T_body_cam0.tolist(),
        "T_body_imu": np.eye(4).tolist(),
        "imu_hz": cfg.imu.hz,
        "imu_noise": {
            "gyro_noise_density_rad_s_sqrt_hz": cfg.imu.gyro_noise_density,
            "gyro_bias_random_walk_rad_s2_sqrt_hz": cfg.imu.gyro_bias_random_walk,
            "accel_noise_density_m_s2_sqrt_hz": cfg.imu.accel_noise_density,
            "accel_bias_random_walk_m_s3_sqrt_hz": cfg.imu.accel_bias_random_walk,
            "gyro_bias_init_rad_s": cfg.imu.gyro_bias_init,
            "accel_bias_init_m_s2": cfg.imu.accel_bias_init,
        },
        "gravity_mps2": 9.81,
        "depth_scale_m": fmt.DEPTH_SCALE_M,
        "classes": {str(k): v for k, v in fmt.CLASSES.items()},
        "instances": [
            {
                "id": tg.id,
                "class_id": tg.class_id,
                "name": tg.name,
                "camouflaged": tg.camouflaged,
                "unit": tg.unit,
                "behaviour": tg.behaviour,
                "paint": tg.paint,
            }
            for tg in world.targets
        ],
        "lighting": world.lighting["name"],
        "haze": world.haze,
    }
    (out / "meta.json").write_text(fmt.dumps_json(meta))


def _progress(n: int, enabled: bool):
    if not enabled:
        return lambda i: None
    from tqdm import tqdm

    bar = tqdm(total=n, unit="frame", desc="generate", file=sys.stderr, leave=False)

    def update(i: int) -> None:
        bar.update(i - bar.n)
        if i >= n:
            bar.close()

    return update
