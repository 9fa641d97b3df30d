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


def prepare_output(out: Path, overwrite: bool, allowed: set[str] = SEQUENCE_ENTRIES, kind: str = "sequence") -> None:
    """Refuse a folder that holds data unless overwrite; with overwrite remove only the entries
    a ``kind`` folder may hold (``allowed``), and refuse a folder holding anything else."""
    if out.exists() and not out.is_dir():
        raise OutputError(f"{out} exists and is not a folder")
    if out.is_dir() and any(out.iterdir()):
        entries = {p.name for p in out.iterdir()}
        if not overwrite:
            raise OutputError(
                f"{out} already holds data ({', '.join(sorted(entries)[:5])}); "
                f"pass --overwrite to replace a {kind} there, or choose another --out"
            )
        foreign = sorted(entries - allowed)
        if foreign:
            raise OutputError(
                f"{out} holds files that are not part of a {kind} ({', '.join(foreign[:5])}); "
                f"--overwrite only replaces a {kind}: choose another --out"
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
    from sim.mjcf import compile_world
    from sim.render import SceneRenderer, import_mujoco, rgb_renderer

    out = Path(out)
    seed = cfg.seed if seed is None else int(seed)
    mujoco = import_mujoco()  # a missing GL backend fails here, before anything is written
    prepare_output(out, overwrite)
    t_start = time.perf_counter()
    world = build_world(cfg, seed)
    comp = compile_world(world)

    data = mujoco.MjData(comp.model)
    rig = world.rig
    n = cfg.frames
    bar = _progress(n, progress)
    writer = SequenceWriter(out, world, comp, modalities)
    renderer = rgb_renderer(comp.model, world, cfg.render)
    labeller = SceneRenderer(comp.model, rig.width, rig.height, multisample=False)  # ids and depth, one exact pass
    try:
        t_loop = time.perf_counter()
        snap = world.sample()
        for i in range(n):
            body_T = comp.pose(data, snap, i)
            rgb0 = renderer.rgb(data, comp.cam_ids[0])
            rgb1 = renderer.rgb(data, comp.cam_ids[1]) if writer.stereo else None
            geom, depth_f = labeller.geom_ids_depth(data, comp.cam_ids[0])
            targets = {tg.id: (snap.targets[tg.id][0][i], snap.targets[tg.id][1][i]) for tg in world.targets}
            writer.frame(int(world.t_ns[i]), snap.T_world_body[i], body_T, rgb0, rgb1, geom, depth_f, targets)
            bar(i + 1)
        # IMU from the first frame to the last, at a whole multiple of the frame rate
        ratio = int(round(cfg.imu.hz / cfg.camera.hz))
        k = np.arange((n - 1) * ratio + 1)
        imu_ns = np.rint(k * (1e9 / cfg.imu.hz)).astype(np.int64) + int(world.t_ns[0])
        gyro, acc, bg, ba = imu_measurements(world.agent, imu_ns / 1e9, cfg.imu, np.random.default_rng([seed, 2]))
        writer.finish(seed, imu_ns, gyro, acc, bg, ba)
    finally:
        renderer.close()
        labeller.close()
        writer.close()
    now = time.perf_counter()
    return Summary(out, n, len(world.targets), len(writer.seen), now - t_start, now - t_loop)


class SequenceWriter:
    """Writes a sequence frame by frame (sim.format layout): images, depth, instances, GT flow of
    the previous frame (it needs this frame's depth and poses), objects, COCO; ``finish`` writes
    the tables, the IMU and meta.json. Used by `bfm generate` and by the Gymnasium environment's
    recorder (``record=``), so both write the same bytes for the same frames."""

    def __init__(self, out: Path, world: World, comp, modalities: str = "full", extra_meta: dict | None = None):
        self.out, self.world, self.comp, self.modalities = Path(out), world, comp, modalities
        self.stereo = "cam1/rgb" in fmt.MODALITY_SETS[modalities]
        self.flow = "cam0/flow" in fmt.MODALITY_SETS[modalities]
        self.extra_meta = extra_meta or {}
        self.class_of = {tg.id: tg.class_id for tg in world.targets}
        self.t_ns: list[int] = []
        self.cam_T, self.body_T, self.obj_rows, self.annotations = [], [], [], []
        self.seen: set[int] = set()
        self.pool = ThreadPoolExecutor(max_workers=2)
        self.jobs = []
        self.prev = None

    def frame(self, t_ns: int, T_wb, body_T, rgb0, rgb1, geom, depth_f, targets: dict) -> tuple:
        """Write the next frame. targets: {id: (T_world_target 4x4, velocity (3,) m/s)}. Returns
        (instance image uint16, GT flow of the previous frame to this one or None)."""
        out, comp, rig, pool = self.out, self.comp, self.world.rig, self.pool
        i = len(self.t_ns)
        ds = fmt.DEPTH_SCALE_M
        T_wc0 = T_wb @ rig.T_body_cam0
        body = np.where(geom >= 0, comp.model.geom_bodyid[np.maximum(geom, 0)], -1)
        inst = np.where(geom >= 0, comp.geom_instance[np.maximum(geom, 0)], 0).astype(np.uint16)
        depth_q = fmt.encode_depth(depth_f, rig.max_range_m, ds)
        depth_m = fmt.decode_depth(depth_q, ds)
        self.jobs += [
            pool.submit(fmt.write_png, out / "cam0/rgb" / fmt.frame_name(i, "png"), rgb0),
            pool.submit(fmt.write_png, out / "cam0/depth" / fmt.frame_name(i, "png"), depth_q),
            pool.submit(fmt.write_png, out / "cam0/instance" / fmt.frame_name(i, "png"), inst),
        ]
        if self.stereo:
            self.jobs.append(pool.submit(fmt.write_png, out / "cam1/rgb" / fmt.frame_name(i, "png"), rgb1))
        flow_prev = None
        if self.prev is not None and self.flow:
            flow_prev = self._write_flow(i - 1, depth_m, T_wc0, body_T)
        ids, counts = np.unique(inst[inst > 0], return_counts=True)
        pix = dict(zip(ids.tolist(), counts.tolist(), strict=True))
        self.seen.update(k for k, c in pix.items() if c > 0)
        for tg in self.world.targets:
            T, v = targets[tg.id]
            q = rot_to_quat(T[:3, :3])
            speed = float(np.linalg.norm(v))
            self.obj_rows.append(
                [
                    i,
                    int(t_ns),
                    tg.id,
                    tg.class_id,
                    *_fmt(T[:3, 3]),
                    *_fmt([q[1], q[2], q[3], q[0]]),
                    *_fmt(v),
                    int(speed > MOVING_SPEED_MPS),
                    pix.get(tg.id, 0),
                ]
            )
        self.annotations += coco_annotations(inst, i, self.class_of, len(self.annotations) + 1)
        self.t_ns.append(int(t_ns))
        self.cam_T.append(T_wc0)
        self.body_T.append(T_wb)
        self.prev = (depth_m, depth_f, body, T_wc0, body_T)
        if len(self.jobs) > 64:  # surface write errors early and keep the queue short
            for j in [j for j in self.jobs if j.done()]:
                j.result()
            self.jobs = [j for j in self.jobs if not j.done()]
        return inst, flow_prev

    def _write_flow(self, i: int, depth_t1_m, T_wc_t1, body_T_t1) -> np.ndarray:
        depth_m, depth_f, body, T_wc, body_T = self.prev
        flow, valid = optical_flow(
            depth_m, body, self.world.rig.K, T_wc, T_wc_t1, body_T, body_T_t1, depth_t1_m, depth_f
        )
        out = self.out
        self.jobs.append(self.pool.submit(fmt.write_flo, out / "cam0/flow" / fmt.frame_name(i, "flo"), flow))
        self.jobs.append(
            self.pool.submit(fmt.write_png, out / "cam0/flow_valid" / fmt.frame_name(i, "png"), valid.astype(np.uint8))
        )
        return flow

    def finish(self, seed: int, imu_ns, gyro, accel, gyro_bias, accel_bias) -> None:
        """Wait for the frame files, then write frames.csv, gt/, imu.csv, COCO and meta.json."""
        for j in self.jobs:
            j.result()
        self.jobs = []
        _write_tables(
            self.out,
            self.world,
            np.array(self.t_ns, np.int64),
            np.array(self.cam_T),
            np.array(self.body_T),
            self.obj_rows,
            self.annotations,
            seed,
            self.modalities,
            (imu_ns, gyro, accel, gyro_bias, accel_bias),
            self.extra_meta,
        )

    def close(self) -> None:
        self.pool.shutdown(wait=True)


def _fmt(x) -> list[str]:
    return [f"{float(v):.9f}" for v in x]


def _write_tables(
    out: Path, world: World, t_ns, cam_T, body_T, obj_rows, annotations, seed: int, modalities: str, imu, extra_meta
) -> None:
    cfg = world.scenario
    rig = world.rig
    fmt.write_csv(out / "frames.csv", ["frame", "t_ns"], [[i, int(t)] for i, t in enumerate(t_ns)])
    fmt.write_tum(out / "gt/cam0.tum", t_ns, cam_T)
    fmt.write_tum(out / "gt/body.tum", t_ns, body_T)
    fmt.write_csv(out / "gt/objects.csv", fmt.OBJECTS_COLUMNS, obj_rows)
    imu_ns, gyro, acc, bg, ba = imu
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
            for i in range(len(t_ns))
        ],
        "categories": [{"id": k, "name": v, "supercategory": "combat unit"} for k, v in fmt.CLASSES.items()],
        "annotations": annotations,
    }
    (out / "annotations").mkdir(parents=True, exist_ok=True)
    (out / "annotations/coco.json").write_text(fmt.dumps_json(coco))
    meta = sequence_meta(world, seed, modalities, len(t_ns), extra_meta)
    (out / "meta.json").write_text(fmt.dumps_json(meta))


def sequence_meta(world: World, seed: int, modalities: str, frames: int, extra_meta: dict | None = None) -> dict:
    """The content of meta.json for a sequence of ``frames`` frames of ``world``."""
    cfg = world.scenario
    rig = world.rig
    from sim.render import import_mujoco

    mujoco = import_mujoco()

    return {
        "schema_version": fmt.SCHEMA_VERSION,
        "generator": {"name": "bfm", "mujoco": mujoco.__version__},
        "scenario": cfg.to_dict(),
        "seed": seed,
        "frames": frames,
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
        **(extra_meta or {}),
    }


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
