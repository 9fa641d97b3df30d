"""The world description: a passive scene model resolved from a scenario and a seed.

``build_world(scenario, seed)`` places the terrain, clutter, targets and the agent and gives
each moving thing its :class:`~sim.motion.Motion`. Nothing here knows MuJoCo: ``sim.mjcf``
turns a World into a model, ``sim.generate`` samples it over time. One seeded generator is
passed down; the same scenario and seed give the same world.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from sim.config import UNITS, Scenario, TargetConfig
from sim.format import CLASS_IDS
from sim.geometry import R_MJCAM_CV, fovy_from_fovx, intrinsics_from_fovy, make_T, rpy_to_rot
from sim.motion import JointMotion, Motion, dense_grid, integrate_planar, path_motion_samples, smooth_bump
from sim.terrain import Terrain
from sim.units import build_unit

DISPLAY = {
    "apc": "APC",
    "apc_camo": "APC",
    "tank": "Tank",
    "tank_camo": "Tank",
    "ml": "ML",
    "hel": "Hel",
    "uav": "UAV",
    "jeep": "Jeep",
    "mrapv": "MRAPV",
    "truck": "Truck",
}
PAINT_FOR_GROUND = {"woodland": "olive", "desert": "sand", "urban": "grey"}

LIGHTING_PRESETS = {
    # sun direction (towards the ground), diffuse, ambient, sky colours (zenith, horizon), fog colour
    "noon": dict(
        dir=(0.25, 0.15, -1.0),
        diffuse=(0.75, 0.74, 0.70),
        ambient=(0.42, 0.42, 0.44),
        sky=((0.40, 0.58, 0.86), (0.82, 0.87, 0.93)),
        fog=(0.78, 0.82, 0.88),
    ),
    "low_sun": dict(
        dir=(0.9, 0.35, -0.32),
        diffuse=(0.80, 0.70, 0.55),
        ambient=(0.36, 0.34, 0.34),
        sky=((0.38, 0.52, 0.78), (0.95, 0.80, 0.62)),
        fog=(0.88, 0.80, 0.70),
    ),
    "dusk": dict(
        dir=(-0.9, 0.4, -0.12),
        diffuse=(0.45, 0.32, 0.24),
        ambient=(0.22, 0.22, 0.28),
        sky=((0.16, 0.18, 0.34), (0.72, 0.46, 0.36)),
        fog=(0.42, 0.36, 0.40),
    ),
    "overcast": dict(
        dir=(0.1, 0.2, -1.0),
        diffuse=(0.30, 0.30, 0.30),
        ambient=(0.58, 0.58, 0.60),
        sky=((0.62, 0.64, 0.67), (0.80, 0.81, 0.82)),
        fog=(0.74, 0.75, 0.77),
    ),
}
SAMPLE_DT = 0.005  # spline knot spacing of every trajectory, s


@dataclass
class Target:
    id: int
    unit: str
    class_id: int
    name: str
    camouflaged: bool
    paint: str  # camouflage pattern name or plain paint name
    motion: Motion
    behaviour: str


@dataclass
class Clutter:
    kind: str  # rock | tree | conifer | bush | wall | ruin
    pos: np.ndarray  # (3,) world position of the base
    size: np.ndarray  # (3,) half sizes / radii, m
    yaw: float
    variant: int = 0


@dataclass
class Rig:
    width: int
    height: int
    fovy_rad: float
    K: np.ndarray
    baseline_m: float
    T_body_cam0: np.ndarray  # OpenCV camera frame in the body frame
    max_range_m: float

    @property
    def T_body_cam1(self) -> np.ndarray:
        return self.T_body_cam0 @ make_T(np.eye(3), [self.baseline_m, 0.0, 0.0])

    @property
    def R_body_mjcam(self) -> np.ndarray:
        return self.T_body_cam0[:3, :3] @ R_MJCAM_CV


@dataclass
class World:
    scenario: Scenario
    seed: int
    terrain: Terrain
    agent: Motion
    rig: Rig
    targets: list[Target]
    clutter: list[Clutter]
    lighting: dict
    haze: float
    ground: str
    times: np.ndarray = field(default_factory=lambda: np.zeros(0))  # frame times, s

    @property
    def t_ns(self) -> np.ndarray:
        return np.rint(self.times * 1e9).astype(np.int64)

    def sample(self, times: np.ndarray | None = None) -> Snapshots:
        """Poses, velocities and joint angles of everything at the given times (default: frames)."""
        t = self.times if times is None else np.atleast_1d(np.asarray(times, float))
        targets = {}
        for tg in self.targets:
            angles = {j.part: j.angle(t) for j in tg.motion.joints}
            targets[tg.id] = (tg.motion.T(t), tg.motion.velocity(t), angles)
        return Snapshots(t, self.agent.T(t), targets)


@dataclass
class Snapshots:
    """The world sampled at times t (N,): T_world_body of the agent (N, 4, 4) and, per target id,
    (T_world_target (N, 4, 4), velocity in world (N, 3) m/s, {part: angle (N,) rad})."""

    t: np.ndarray
    T_world_body: np.ndarray
    targets: dict[int, tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]]


def make_rig(cfg: Scenario, yaw_deg: float = 0.0) -> Rig:
    c = cfg.camera
    fovy = fovy_from_fovx(c.width, c.height, np.radians(c.hfov_deg))
    K = intrinsics_from_fovy(c.width, c.height, fovy)
    # OpenCV camera looking along body +x: z_cam = x_body, x_cam = -y_body, y_cam = -z_body
    R_body_cv0 = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    R = rpy_to_rot(0.0, np.radians(c.tilt_deg), np.radians(yaw_deg)) @ R_body_cv0
    # the mount point is the rig's centre: cam0 sits half a baseline to the left of it
    left = R[:, 0] * (-0.5 * c.baseline_m)
    T = make_T(R, np.asarray(c.mount_xyz_m, float) + left)
    return Rig(c.width, c.height, fovy, K, c.baseline_m, T, c.max_range_m)


def _agent_motion(
    cfg: Scenario, rng: np.random.Generator, terrain: Terrain | None, t_end: float, orbit_radius: float
) -> Motion:
    a = cfg.agent
    t = dense_grid(-2.0, t_end + 2.0, SAMPLE_DT)
    p1, p2 = rng.uniform(6, 14, 2)
    f1, f2 = rng.uniform(0, 2 * np.pi, 2)
    speed = a.speed_mps * (
        1 + a.speed_variation * 0.5 * (np.sin(2 * np.pi * t / p1 + f1) + np.sin(2 * np.pi * t / p2 + f2))
    )
    speed = np.maximum(speed, 0.2 * a.speed_mps)
    wander = np.radians(4.0) * np.sin(2 * np.pi * t / rng.uniform(8, 16) + rng.uniform(0, 2 * np.pi))
    yaw_rate = wander
    if orbit_radius > 0:  # orbit: circle the targets counter-clockwise
        yaw_rate = yaw_rate + speed / orbit_radius
    turns = [(tr.t_s, np.radians(tr.yaw_rate_dps), tr.duration_s) for tr in a.turns]
    for _ in range(a.random_turns):
        turns.append(
            (
                rng.uniform(0.1, 0.9) * t_end,
                np.radians(rng.uniform(60, 180)) * rng.choice([-1, 1]),
                rng.uniform(0.5, 1.5),
            )
        )
    for t0, rate, dur in turns:
        yaw_rate = yaw_rate + rate * smooth_bump((t - t0) / dur)
    yaw0 = rng.uniform(-np.pi, np.pi)
    xy, yaw = integrate_planar(t, speed, yaw_rate, (0.0, 0.0), yaw0)
    # start the run (t = 0) at the origin
    i0 = int(round(2.0 / SAMPLE_DT))
    xy = xy - xy[i0]
    vib = ()
    if a.vibration_deg > 0:
        amp = np.radians(a.vibration_deg)
        # two slow and two faster rocking modes in roll and pitch (0.5-2 Hz)
        vib = tuple(
            (
                amp * rng.uniform(0.5, 1.0) * (0.6 if i >= 2 else 1.0),
                rng.uniform(0.5, 1.0) * (2.0 if i >= 2 else 1.0),
                rng.uniform(0, 2 * np.pi),
                ax,
            )
            for i, ax in enumerate((0, 1, 0, 1))
        )
    mode = "ground" if a.kind == "ground" else "air"
    return Motion(
        mode,
        t,
        xy,
        yaw,
        terrain,
        ride_height=0.9 if mode == "ground" else a.altitude_m,
        vibration=vib if mode == "ground" else tuple(v for v in vib[:2]),
        pitch_bias=0.0,
    )


def _target_motion(
    tc: TargetConfig,
    k: int,
    rng: np.random.Generator,
    terrain: Terrain,
    agent: Motion,
    rig_yaw: float,
    hfov: float,
    t_end: float,
    maneuvers: bool,
    group: dict,
) -> Motion:
    unit = build_unit(tc.unit)
    t = dense_grid(-2.0, t_end + 2.0, SAMPLE_DT)
    if k == 0:  # the group's anchor: where its first unit is in front of the agent
        t_app = tc.appear_s if tc.appear_s >= 0 else rng.uniform(0.25, 0.75) * t_end
        axy, ayaw = agent.planar(t_app)
        look = ayaw[0] + rig_yaw
        d = rng.uniform(*tc.distance_m)
        bearing = rng.uniform(-0.45, 0.45) * hfov
        anchor = axy[0] + d * np.array([np.cos(look + bearing), np.sin(look + bearing)])
        cross = look + np.pi / 2 * rng.choice([-1, 1]) + rng.uniform(-0.4, 0.4)
        direction = cross if tc.crossing else look + rng.uniform(-0.3, 0.3) + (np.pi if rng.random() < 0.5 else 0)
        group.update(anchor=anchor, direction=direction, t_app=t_app, phase=rng.uniform(0, 2 * np.pi))
    joints = []
    ground_mode = tc.unit not in ("hel", "uav")
    if tc.behaviour in ("drive", "fly"):
        gap = max(unit.extents[0] + 8.0, 15.0)
        t_anchor = group["t_app"] + k * gap / max(tc.speed_mps, 0.1)  # a column: each one passes later
        weave = (6.0 if maneuvers else 2.0) if ground_mode else 8.0
        xy, yaw = path_motion_samples(
            t,
            group["anchor"],
            group["direction"],
            tc.speed_mps,
            t_anchor,
            weave,
            90.0 if ground_mode else 150.0,
            group["phase"],
        )
        if ground_mode:
            mot = Motion(
                "ground",
                t,
                xy,
                yaw,
                terrain,
                ride_height=unit.ride_height,
                vibration=((np.radians(0.5), rng.uniform(1.0, 2.0), rng.uniform(0, 6.3), 1),),
            )
        else:
            ref = float(terrain.height(*group["anchor"]))
            mot = Motion(
                "air",
                t,
                xy,
                yaw,
                terrain,
                ride_height=tc.altitude_m + unit.ride_height,
                ref_z=ref,
                pitch_bias=np.radians(4.0) if tc.unit == "hel" else 0.0,
            )
    else:
        xy = group["anchor"] if k == 0 else group["anchor"] + rng.uniform(-14, 14, 2)  # scattered round the first
        yaw = rng.uniform(-np.pi, np.pi)
        if ground_mode or tc.behaviour == "parked":
            mot = parked(terrain, xy, yaw, unit.ride_height)
        else:  # hovering in place, rotors turning
            z = float(terrain.height(*xy)) + tc.altitude_m + unit.ride_height
            mot = Motion.fixed([xy[0], xy[1], z], rpy_to_rot(0.0, 0.0, yaw), terrain)
    moving = tc.behaviour in ("drive", "fly")
    # moving parts slew only on units that stand still: a target that drives stays one rigid body,
    # so its pose in objects.csv moves every pixel of it (what flow-based tracking assumes)
    if tc.unit in ("tank", "tank_camo") and not moving:
        joints.append(
            JointMotion(
                "turret",
                offset=rng.uniform(-0.5, 0.5),
                amp=np.radians(rng.uniform(40, 90)),
                period=rng.uniform(8, 14),
                phase=rng.uniform(0, 6.3),
            )
        )
        joints.append(
            JointMotion(
                "gun", offset=np.radians(3), amp=np.radians(4), period=rng.uniform(5, 9), phase=rng.uniform(0, 6.3)
            )
        )
    if tc.unit == "ml":
        raised = not moving
        joints.append(
            JointMotion(
                "rack",
                offset=np.radians(30 if raised else 0),
                amp=np.radians(15 if raised and maneuvers else (8 if raised else 0)),
                period=12.0,
                phase=rng.uniform(0, 6.3),
            )
        )
    if tc.unit == "hel" and tc.behaviour != "parked":
        joints += [
            JointMotion("rotor", rate=32.0, offset=rng.uniform(0, 6.3)),
            JointMotion("tail_rotor", rate=140.0, offset=rng.uniform(0, 6.3)),
        ]
    if tc.unit == "uav" and tc.behaviour != "parked":
        joints.append(JointMotion("prop", rate=180.0, offset=rng.uniform(0, 6.3)))
    mot.joints = joints
    return mot


def parked(terrain: Terrain, xy, yaw: float, ride: float) -> Motion:
    """A vehicle standing on the ground at xy with heading yaw."""
    xy = np.asarray(xy, float)
    tmp = Motion(
        "ground", np.array([0.0, 1.0, 2.0]), np.repeat(xy[None], 3, 0), np.full(3, yaw), terrain, ride_height=ride
    )
    p, R = tmp.pose(0.0)
    return Motion.fixed(p[0], R[0], terrain)


def random_targets(n: int, rng: np.random.Generator, t_end: float) -> list[TargetConfig]:
    """n units of Table 1 with random behaviour, speed, range and time of appearance."""
    out = []
    for i in range(n):
        unit = str(rng.choice(list(UNITS)))
        air = unit in ("hel", "uav")
        if air:
            behaviour = "fly" if unit == "uav" or i % 2 else "hover"
        else:
            behaviour = "parked" if i % 3 == 2 else "drive"  # a third stand still
        speed = float(rng.uniform(15, 35) if air else rng.uniform(3, 14))
        d0 = float(rng.uniform(18, 50))
        out.append(
            TargetConfig(
                unit=unit,
                behaviour=behaviour,
                speed_mps=speed,
                distance_m=[d0, d0 + 20.0],
                appear_s=float(rng.uniform(0.15, 0.85) * t_end),
                altitude_m=float(rng.uniform(8, 30)),
                crossing=bool(rng.random() < 0.7),
            )
        )
    return out


def _camouflage(tc: TargetConfig, cfg: Scenario, ground: str) -> tuple[bool, str]:
    if cfg.sampling.camouflage_occlusion:
        return True, ground
    if tc.camouflage == "none":
        return False, PAINT_FOR_GROUND[ground]
    if tc.camouflage == "auto":
        camo = UNITS[tc.unit][1]
        return camo, ground if camo else PAINT_FOR_GROUND[ground]
    return True, tc.camouflage


def _min_distance(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.min(np.linalg.norm(a - b, axis=1)))


def _clutter(
    cfg: Scenario,
    ground: str,
    rng: np.random.Generator,
    terrain: Terrain,
    paths: list[np.ndarray],
    targets: list[Target],
    agent: Motion,
    t_end: float,
) -> list[Clutter]:
    w = cfg.world
    out: list[Clutter] = []
    keep_out = np.concatenate(paths)[:, :2]
    clear = w.clear_radius_m
    ts = np.linspace(-1.0, t_end + 4.0, 64)
    axy, ayaw = agent.planar(ts)

    def place(kind: str, n: int, size_fn, spread=(8.0, 140.0)):
        tries = 0
        while n > 0 and tries < 40 * n + 200:
            tries += 1
            j = rng.integers(len(ts))
            side = rng.choice([-1, 1])
            ahead = rng.uniform(-10, 60)
            lat = side * rng.uniform(*spread)
            c, s = np.cos(ayaw[j]), np.sin(ayaw[j])
            xy = axy[j] + ahead * np.array([c, s]) + lat * np.array([-s, c])
            size = size_fn()
            if not terrain.contains(xy[0], xy[1], margin=10.0):
                continue
            if np.min(np.linalg.norm(keep_out - xy, axis=1)) < clear + float(np.max(size[:2])):
                continue
            z = float(terrain.height(*xy))
            out.append(
                Clutter(kind, np.array([xy[0], xy[1], z]), size, rng.uniform(-np.pi, np.pi), int(rng.integers(4)))
            )
            n -= 1

    place("rock", w.rocks, lambda: rng.uniform([0.4, 0.4, 0.3], [1.8, 1.6, 1.2]))
    n_con = w.trees // 3 if ground == "woodland" else 0
    place("tree", w.trees - n_con, lambda: np.array([rng.uniform(2.0, 4.0), 0.0, rng.uniform(5.0, 10.0)]))
    place("conifer", n_con, lambda: np.array([rng.uniform(1.5, 2.8), 0.0, rng.uniform(7.0, 14.0)]))
    place("bush", w.bushes, lambda: rng.uniform([0.7, 0.7, 0.5], [2.0, 1.8, 1.2]))
    n_bld = (w.ruins + 1) // 2  # half the ruins are shells of buildings, half lone walls
    place(
        "ruin",
        n_bld,
        lambda: np.array([rng.uniform(3.0, 7.0), rng.uniform(3.0, 6.0), rng.uniform(2.5, 7.0)]),
        spread=(12.0, 70.0),
    )
    place(
        "wall",
        w.ruins - n_bld,
        lambda: np.array([rng.uniform(3.0, 9.0), rng.uniform(0.2, 0.35), rng.uniform(1.5, 5.0)]),
        spread=(8.0, 60.0),
    )
    if cfg.sampling.camouflage_occlusion:  # partial occluders between the agent and each target
        for tg in targets:
            t_app = float(np.clip(t_end / 2, 0, t_end))
            p_t = tg.motion.pose(t_app)[0][0, :2]
            p_a = agent.planar(t_app)[0][0]
            d = p_a - p_t
            dist = np.linalg.norm(d)
            if dist < 12:
                continue
            u = d / dist
            for _ in range(2):
                xy = p_t + u * rng.uniform(5.0, 9.0) + np.array([-u[1], u[0]]) * rng.uniform(-4, 4)
                if np.min(np.linalg.norm(keep_out - xy, axis=1)) < 3.0:
                    continue
                kind = "wall" if ground == "urban" else "bush"
                size = (
                    np.array([rng.uniform(2, 4), 0.25, rng.uniform(1.2, 2.2)])
                    if kind == "wall"
                    else rng.uniform([1.2, 1.0, 1.0], [2.2, 1.8, 1.6])
                )
                out.append(
                    Clutter(
                        kind,
                        np.array([xy[0], xy[1], float(terrain.height(*xy))]),
                        size,
                        float(np.arctan2(u[1], u[0]) + np.pi / 2),
                    )
                )
    return out


def build_world(cfg: Scenario, seed: int) -> World:
    """Resolve a scenario and seed into a World (deterministic)."""
    rng = np.random.default_rng([seed, 1])
    t_end = cfg.duration_s
    times = np.arange(cfg.frames) / cfg.camera.hz
    s = cfg.sampling
    lighting_name = cfg.render.lighting
    haze = cfg.render.haze
    light = dict(LIGHTING_PRESETS[lighting_name])
    if s.lighting_variation:
        lighting_name = str(rng.choice(list(LIGHTING_PRESETS)))
        light = dict(LIGHTING_PRESETS[lighting_name])
        az = rng.uniform(-np.pi, np.pi)
        el = np.radians(rng.uniform(12, 75))
        light["dir"] = (np.cos(az) * np.cos(el), np.sin(az) * np.cos(el), -np.sin(el))
        haze = float(rng.uniform(0.0, 0.7))
    light["name"] = lighting_name
    ground = cfg.world.ground if cfg.world.ground != "random" else str(rng.choice(["woodland", "desert", "urban"]))
    rig_yaw = 0.0
    orbit_radius = 0.0
    if s.multi_angle or cfg.agent.path == "orbit":
        dists = [np.mean(t.distance_m) for t in cfg.targets] or [40.0]
        orbit_radius = float(np.mean(dists))
        rig_yaw = 90.0 - 0.15 * cfg.camera.hfov_deg  # look in towards the orbit's centre
    rig = make_rig(cfg, rig_yaw)
    # the agent's path is planned before the terrain exists: its xy does not depend on heights
    agent = _agent_motion(cfg, rng, None, t_end, orbit_radius)
    axy = agent.planar(np.linspace(-1, t_end + 1, 50))[0]
    centre = 0.5 * (axy.min(0) + axy.max(0))
    size = max(cfg.world.size_m, float(np.ptp(axy, axis=0).max()) + 300.0)
    terrain = Terrain.random(rng, centre, size, cfg.world.relief_m)
    agent.terrain = terrain
    if agent.mode == "air":
        agent.ref_z = float(terrain.height(0.0, 0.0))
    hfov = np.radians(cfg.camera.hfov_deg)
    check_t = np.arange(-0.5, t_end + 0.5, 0.1)
    agent_path = agent.pose(check_t)[0]
    targets: list[Target] = []
    paths = [agent_path]
    counters: dict[str, int] = {}
    for tc in list(cfg.targets) + random_targets(cfg.random_targets, rng, t_end):
        group: dict = {}
        for k in range(tc.count):
            for _attempt in range(30):
                g = {} if k == 0 else group
                mot = _target_motion(tc, k, rng, terrain, agent, np.radians(rig_yaw), hfov, t_end, s.maneuvers, g)
                path = mot.pose(check_t)[0]
                unit = build_unit(tc.unit)
                r = 0.5 * float(np.linalg.norm(unit.extents[:2]))
                ok = _min_distance(path, agent_path) > r + 6.0 and all(
                    _min_distance(path, q) > r + 4.0 for q in paths[1:]
                )
                if ok:
                    break
            group = g
            paths.append(path)
            disp = DISPLAY[tc.unit]
            counters[disp] = counters.get(disp, 0) + 1
            camo, paint = _camouflage(tc, cfg, ground)
            targets.append(
                Target(
                    len(targets) + 1,
                    tc.unit,
                    CLASS_IDS[UNITS[tc.unit][0]],
                    f"{disp}#{counters[disp]}",
                    camo,
                    paint,
                    mot,
                    tc.behaviour,
                )
            )
    clutter = _clutter(cfg, ground, rng, terrain, paths, targets, agent, t_end)
    return World(cfg, seed, terrain, agent, rig, targets, clutter, light, haze, ground, times)
