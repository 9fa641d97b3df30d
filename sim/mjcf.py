"""World description -> MuJoCo model. The only module that writes MJCF.

``compile_world(world)`` returns a :class:`Compiled` with the MjModel and the tables ground
truth needs: for every geom, the instance id it belongs to (0 = static world); for every target,
its root (mocap) body and the qpos address of each moving part's hinge.

All geoms are visual only (contacts disabled): motion is kinematic, set from sim.motion.
"""

from __future__ import annotations

from dataclasses import dataclass
from xml.sax.saxutils import quoteattr

import numpy as np
import trimesh

from sim import textures
from sim.geometry import rot_to_quat
from sim.units import build_unit, obj_bytes
from sim.world import World

EXTENT = 100.0  # model.stat.extent: near / far / fog below are relative to it
ZNEAR_M = 0.2
ZFAR_M = 1500.0
CLUTTER_TEX = {
    "rock": {"woodland": (118, 112, 104), "desert": (168, 140, 104), "urban": (130, 128, 124)},
    "bark": {"woodland": (84, 66, 46), "desert": (104, 86, 60), "urban": (84, 70, 56)},
    "leaf": {"woodland": (58, 84, 40), "desert": (110, 116, 70), "urban": (70, 90, 56)},
    "bush": {"woodland": (66, 92, 44), "desert": (128, 122, 78), "urban": (80, 98, 60)},
    "wall": {"woodland": (150, 140, 124), "desert": (186, 166, 130), "urban": (160, 156, 148)},
}
MATERIALS = {  # shared materials of unit parts: rgba, texture or None, specular
    "dark": ((0.11, 0.11, 0.10, 1.0), 0.1),
    "metal": ((0.22, 0.23, 0.22, 1.0), 0.3),
    "glass": ((0.10, 0.13, 0.16, 1.0), 0.6),
    "rotor": ((0.12, 0.12, 0.12, 1.0), 0.2),
}


@dataclass
class Compiled:
    model: object  # mujoco.MjModel
    geom_instance: np.ndarray  # (ngeom,) int: target id or 0
    target_body: dict[int, int]  # target id -> root body id
    target_mocap: dict[int, int]  # target id -> mocap index
    target_joints: dict[int, dict[str, int]]  # target id -> part -> qpos address
    agent_mocap: int
    cam_ids: tuple[int, int]

    def pose(self, data, snap, i: int) -> np.ndarray:
        """Set snapshot ``i`` of a :class:`sim.world.Snapshots` into MjData; return the world pose
        of every body (nbody, 4, 4) after forward kinematics."""
        from sim.render import import_mujoco

        mujoco = import_mujoco()
        T = snap.T_world_body[i]
        data.mocap_pos[self.agent_mocap] = T[:3, 3]
        data.mocap_quat[self.agent_mocap] = rot_to_quat(T[:3, :3])
        for tid, (Tt, _, angles) in snap.targets.items():
            k = self.target_mocap[tid]
            data.mocap_pos[k] = Tt[i, :3, 3]
            data.mocap_quat[k] = rot_to_quat(Tt[i, :3, :3])
            for part, adr in self.target_joints[tid].items():
                data.qpos[adr] = angles[part][i] if part in angles else 0.0
        mujoco.mj_kinematics(self.model, data)
        mujoco.mj_camlight(self.model, data)
        nb = self.model.nbody
        body_T = np.zeros((nb, 4, 4))
        body_T[:, :3, :3] = data.xmat.reshape(nb, 3, 3)
        body_T[:, :3, 3] = data.xpos
        body_T[:, 3, 3] = 1.0
        return body_T


def _v(a) -> str:
    return " ".join(f"{float(x):.6g}" for x in np.ravel(a))


def _vx(a) -> str:
    """Exact text of floats (round-trips), for what ground truth depends on: the camera rig."""
    return " ".join(repr(float(x)) for x in np.ravel(a))


def _attr(**kw) -> str:
    return " ".join(f"{k}={quoteattr(str(v))}" for k, v in kw.items())


def _tag(element: str, /, **kw) -> str:
    """An empty MJCF element, e.g. _tag("geom", type="box", size="1 1 1")."""
    return f"<{element} {_attr(**kw)}/>"


class _Builder:
    def __init__(self):
        self.assets: dict[str, bytes] = {}
        self.asset_xml: list[str] = []
        self.body_xml: list[str] = []

    def texture_png(self, name: str, img: np.ndarray) -> None:
        fname = f"{name}.png"
        self.assets[fname] = textures.png_bytes(img)
        self.asset_xml.append(_tag("texture", name=name, type="2d", file=fname))

    def material(
        self,
        name: str,
        texture: str | None = None,
        rgba=(1, 1, 1, 1),
        repeat=(1, 1),
        specular=0.1,
        uniform: bool = False,
    ) -> None:
        a = dict(name=name, rgba=_v(rgba), specular=f"{specular:g}", shininess="0.1", reflectance="0")
        if texture:
            a.update(texture=texture, texrepeat=_v(repeat))
            if uniform:
                a["texuniform"] = "true"
        self.asset_xml.append(_tag("material", **a))

    def mesh(self, name: str, m: trimesh.Trimesh, uv_scale: float = 3.0) -> None:
        fname = f"{name}.obj"
        self.assets[fname] = obj_bytes(m, uv_scale)
        self.asset_xml.append(_tag("mesh", name=name, file=fname))


def world_xml(world: World) -> tuple[str, dict[str, bytes]]:
    cfg = world.scenario
    b = _Builder()
    seed = world.seed
    g = world.ground
    lt = world.lighting
    # ---- textures and materials
    b.texture_png("ground", textures.ground(g, seed))
    tile = 8.0
    b.material("ground", "ground", repeat=(world.terrain.size_m / tile, world.terrain.size_m / tile), specular=0.05)
    b.material("plain_ground", "ground", repeat=(400 / tile, 400 / tile), specular=0.05)
    for kind in ("rock", "bark", "leaf", "bush", "wall"):
        b.texture_png(f"tex_{kind}", textures.speckle(CLUTTER_TEX[kind][g], seed + len(kind)))
        b.material(kind, f"tex_{kind}", repeat=(2, 2), uniform=kind in ("wall", "bark"))
    paints = sorted({t.paint for t in world.targets})
    for p in paints:
        img = textures.camouflage(p, seed) if p in textures.CAMO_PALETTES else textures.plain(p, seed)
        b.texture_png(f"paint_{p}", img)
        b.material(f"paint_{p}", f"paint_{p}", specular=0.15)
    for name, (rgba, spec) in MATERIALS.items():
        b.material(name, rgba=rgba, specular=spec)
    zen, hor = lt["sky"]
    b.asset_xml.append(
        _tag(
            "texture", name="sky", type="skybox", builtin="gradient", rgb1=_v(zen), rgb2=_v(hor), width=256, height=256
        )
    )
    # ---- terrain
    H, hmin, hmax = world.terrain.grid()
    n = world.terrain.grid_n
    half = world.terrain.size_m / 2
    span = max(hmax - hmin, 1e-3)
    b.asset_xml.append(_tag("hfield", name="terrain", nrow=n, ncol=n, size=_v([half, half, span, 1.0])))
    cx, cy = world.terrain.centre
    body = b.body_xml
    body.append(
        _tag("geom", name="terrain", type="hfield", hfield="terrain", pos=_v([cx, cy, hmin]), material="ground")
    )
    body.append(
        _tag(
            "geom",
            name="outer_ground",
            type="plane",
            size=_v([3000, 3000, 50]),
            pos=_v([cx, cy, hmin - 0.3]),
            material="plain_ground",
        )
    )
    # ---- lights
    sun = np.asarray(lt["dir"], float)
    sun /= np.linalg.norm(sun)
    body.append(
        _tag(
            "light",
            name="sun",
            directional="true",
            pos=_v([cx, cy, hmax + 200]),
            dir=_v(sun),
            diffuse=_v(lt["diffuse"]),
            ambient=_v(lt["ambient"]),
            specular="0.2 0.2 0.2",
            castshadow="true" if cfg.render.shadows else "false",
        )
    )
    # ---- clutter (static world: instance 0)
    for i, c in enumerate(world.clutter):
        q = _v(rot_to_quat(_rz(c.yaw)))
        if c.kind == "rock":
            rng = np.random.default_rng([seed, 101, i])
            pts = rng.normal(size=(24, 3))
            pts /= np.linalg.norm(pts, axis=1, keepdims=True)
            pts *= c.size * rng.uniform(0.75, 1.0, (24, 1))
            b.mesh(f"rock{i}", trimesh.convex.convex_hull(pts), 1.5)
            body.append(
                _tag(
                    "geom",
                    type="mesh",
                    mesh=f"rock{i}",
                    pos=_v(c.pos + [0, 0, 0.3 * c.size[2]]),
                    quat=q,
                    material="rock",
                )
            )
        elif c.kind in ("tree", "conifer"):
            r, _, h = c.size
            trunk_h = h * (0.45 if c.kind == "tree" else 0.3)
            body.append(
                _tag(
                    "geom",
                    type="cylinder",
                    size=_v([0.12 * r, trunk_h / 2]),
                    pos=_v(c.pos + [0, 0, trunk_h / 2]),
                    material="bark",
                )
            )
            if c.kind == "tree":
                body.append(
                    _tag(
                        "geom",
                        type="ellipsoid",
                        size=_v([r, r * 0.9, (h - trunk_h) * 0.55]),
                        pos=_v(c.pos + [0, 0, trunk_h + (h - trunk_h) * 0.45]),
                        quat=q,
                        material="leaf",
                    )
                )
            else:
                cone = trimesh.creation.cone(radius=r, height=h - trunk_h * 0.6, sections=10)
                b.mesh(f"cone{i}", cone, 2.0)
                body.append(
                    _tag(
                        "geom",
                        type="mesh",
                        mesh=f"cone{i}",
                        pos=_v(c.pos + [0, 0, trunk_h * 0.6]),
                        quat=q,
                        material="leaf",
                    )
                )
        elif c.kind == "bush":
            body.append(
                _tag(
                    "geom",
                    type="ellipsoid",
                    size=_v(c.size),
                    pos=_v(c.pos + [0, 0, 0.45 * c.size[2]]),
                    quat=q,
                    material="bush",
                )
            )
        elif c.kind in ("wall", "ruin"):
            rng = np.random.default_rng([seed, 103, i])
            R = _rz(c.yaw)
            if c.kind == "wall":
                sides = [(np.zeros(2), c.size[0], 0.0)]
            else:  # the shell of a building: up to four walls round a footprint
                hx, hy = c.size[:2]
                sides = [(np.array([0, s * hy]), hx, 0.0) for s in (-1, 1)]
                sides += [(np.array([s * hx, 0]), hy, np.pi / 2) for s in (-1, 1)]
                sides = [sd for sd in sides if rng.random() < 0.8]
            for centre, half_len, ang in sides:
                body += _broken_wall(
                    c.pos + R @ np.array([centre[0], centre[1], 0.0]), half_len, c.yaw + ang, c.size[2], rng
                )
    # ---- targets
    for tg in world.targets:
        unit = build_unit(tg.unit)
        tag = f"t{tg.id}"
        for pname, part in unit.parts.items():
            for gi, geom in enumerate(part.geoms):
                name = f"{tg.unit}_{pname}_{gi}"
                if f"{name}.obj" not in b.assets:  # one mesh asset per unit type
                    b.mesh(name, geom.mesh)
        body.append(_unit_body(unit, "hull", tg, tag, top=True))
    # ---- agent and its stereo rig (MuJoCo camera frames)
    rig = world.rig
    qc = _vx(rot_to_quat(rig.R_body_mjcam))
    fovy = np.degrees(rig.fovy_rad)
    p0 = rig.T_body_cam0[:3, 3]
    p1 = rig.T_body_cam1[:3, 3]
    cams = [_tag("camera", name=f"cam{k}", pos=_vx(p), quat=qc, fovy=repr(float(fovy))) for k, p in enumerate((p0, p1))]
    body.append(f"<body {_attr(name='agent', mocap='true')}>{''.join(cams)}</body>")
    # ---- visual settings
    haze = world.haze
    fog_end = np.interp(haze, [0, 1], [4000.0, 180.0])
    fog_start = fog_end * np.interp(haze, [0, 1], [0.25, 0.0])
    fog = _v(list(lt["fog"]) + [1.0])
    vis = "".join(
        [
            "<visual>",
            _tag("global", offwidth=rig.width * cfg.render.supersample, offheight=rig.height * cfg.render.supersample),
            _tag("quality", offsamples=4 if cfg.render.antialias else 0, shadowsize=2048),
            _tag(
                "map",
                znear=f"{ZNEAR_M / EXTENT:.9g}",
                zfar=f"{ZFAR_M / EXTENT:.9g}",
                fogstart=f"{fog_start / EXTENT:.6g}",
                fogend=f"{fog_end / EXTENT:.6g}",
            ),
            _tag("headlight", active="1", ambient="0.05 0.05 0.05", diffuse="0.08 0.08 0.08", specular="0 0 0"),
            _tag("rgba", fog=fog, haze=fog),
            "</visual>",
        ]
    )
    xml = (
        f'<mujoco model="bfm">'
        f'<compiler angle="radian" autolimits="true"/>'
        f'<option><flag contact="disable" gravity="disable"/></option>'
        f'<statistic extent="{EXTENT:g}" center="{cx:.3f} {cy:.3f} 0"/>'
        f'<default><geom contype="0" conaffinity="0"/></default>'
        f"{vis}<asset>{''.join(b.asset_xml)}</asset>"
        f"<worldbody>{''.join(body)}</worldbody></mujoco>"
    )
    return xml, b.assets


def _broken_wall(base, half_len: float, yaw: float, height: float, rng, thick: float = 0.3) -> list[str]:
    """A wall of segments with broken tops and a gap or two; boxes sunk 0.2 m into the ground."""
    k = max(2, int(round(half_len / 1.5)))
    seg = 2 * half_len / k
    R = _rz(yaw)
    q = _v(rot_to_quat(R))
    out = []
    for j in range(k):
        if rng.random() < 0.2:
            continue
        h = height * rng.uniform(0.35, 1.0)
        p = np.asarray(base) + R @ np.array([(j + 0.5) * seg - half_len, 0, 0]) + [0, 0, h / 2 - 0.2]
        out.append(
            _tag(
                "geom",
                type="box",
                size=_v([seg / 2 * 0.98, thick / 2, h / 2 + 0.1]),
                pos=_v(p),
                quat=q,
                material="wall",
            )
        )
    return out


def _rz(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def _unit_body(unit, pname: str, tg, tag: str, top: bool = False) -> str:
    part = unit.parts[pname]
    attrs = {"name": f"{tag}_{pname}"}
    if top:
        attrs["mocap"] = "true"
    else:
        attrs["pos"] = _v(part.pos)
    inner = []
    if part.joint is not None:
        kind, axis = part.joint
        inner.append(_tag("joint", name=f"{tag}_{pname}_j", type="hinge", axis=_v(axis), damping="0"))
    for gi, geom in enumerate(part.geoms):
        mat = f"paint_{tg.paint}" if geom.material == "paint" else geom.material
        inner.append(
            _tag("geom", name=f"{tag}_{pname}_g{gi}", type="mesh", mesh=f"{tg.unit}_{pname}_{gi}", material=mat)
        )
    for child in part.children:
        inner.append(_unit_body(unit, child, tg, tag))
    return f"<body {_attr(**attrs)}>{''.join(inner)}</body>"


def compile_world(world: World) -> Compiled:
    from sim.render import import_mujoco

    mujoco = import_mujoco()

    xml, assets = world_xml(world)
    model = mujoco.MjModel.from_xml_string(xml, assets)
    # heights: MuJoCo scales hfield data in [0, 1] by size[2] above the geom's z
    H, hmin, hmax = world.terrain.grid()
    span = max(hmax - hmin, 1e-3)
    model.hfield_data[:] = ((H - hmin) / span).astype(np.float32).ravel()
    geom_instance = np.zeros(model.ngeom, np.int64)
    target_body, target_mocap, target_joints = {}, {}, {}
    for tg in world.targets:
        tag = f"t{tg.id}"
        bid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, f"{tag}_hull")
        target_body[tg.id] = bid
        target_mocap[tg.id] = int(model.body_mocapid[bid])
        joints = {}
        for pname in build_unit(tg.unit).parts:
            jid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, f"{tag}_{pname}_j")
            if jid >= 0:
                joints[pname] = int(model.jnt_qposadr[jid])
        target_joints[tg.id] = joints
    # every geom of a target's body tree carries the target's id
    root_of = {bid: tid for tid, bid in target_body.items()}
    for gid in range(model.ngeom):
        b = int(model.geom_bodyid[gid])
        while b != 0 and b not in root_of:
            b = int(model.body_parentid[b])
        geom_instance[gid] = root_of.get(b, 0)
    agent = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "agent")
    cams = (
        mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, "cam0"),
        mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, "cam1"),
    )
    return Compiled(
        model, geom_instance, target_body, target_mocap, target_joints, int(model.body_mocapid[agent]), cams
    )
