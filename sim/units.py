"""Procedural meshes of the ten combat units of paper Table 1, at true scale, made with trimesh.

Each unit is a tree of rigid parts. A part is a body with one or more geoms (a mesh and a
material kind); moving parts (turret, gun, rotors, launcher rack, propeller) are child bodies
with a hinge joint. Unit frame: x forward, y left, z up, metres; the origin is the centre of the
unit's bounding box at rest (the "rigid-body centre" whose pose objects.csv records).

Everything here is deterministic: the same unit always gives the same vertices.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import trimesh

#: material kinds a geom may use; "paint" takes the unit's camouflage or plain paint
MATERIAL_KINDS = ("paint", "dark", "metal", "glass", "rotor")


@dataclass
class Geom:
    mesh: trimesh.Trimesh
    material: str = "paint"


@dataclass
class Part:
    """A body of the unit. ``joint`` is None (rigid to the parent) or (kind, axis, anchor):
    kind 'yaw' / 'pitch' / 'spin', axis in the parent frame, anchor = the body's origin in the
    parent frame (metres)."""

    name: str
    geoms: list[Geom]
    parent: str | None = None
    pos: tuple[float, float, float] = (0.0, 0.0, 0.0)
    joint: tuple[str, tuple[float, float, float]] | None = None
    children: list[str] = field(default_factory=list)


@dataclass
class UnitModel:
    name: str
    parts: dict[str, Part]
    extents: np.ndarray  # (3,) size of the bounding box, m
    ride_height: float  # distance from the origin down to the ground contact, m


# --------------------------------------------------------------------------- primitives
def box(size, center=(0, 0, 0)) -> trimesh.Trimesh:
    m = trimesh.creation.box(extents=size)
    m.apply_translation(center)
    return m


def cyl(radius, length, center=(0, 0, 0), axis="y", sections=16) -> trimesh.Trimesh:
    m = trimesh.creation.cylinder(radius=radius, height=length, sections=sections)
    if axis == "y":
        m.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
    elif axis == "x":
        m.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0]))
    m.apply_translation(center)
    return m


def hull(points) -> trimesh.Trimesh:
    return trimesh.convex.convex_hull(np.asarray(points, dtype=float))


def ellipsoid(radii, center=(0, 0, 0)) -> trimesh.Trimesh:
    m = trimesh.creation.icosphere(subdivisions=2)
    m.apply_scale(radii)
    m.apply_translation(center)
    return m


def prism(profile_xz, width, y0=0.0) -> trimesh.Trimesh:
    """Convex hull of an x-z side profile extruded across y (width), centred at y0."""
    p = np.asarray(profile_xz, dtype=float)
    pts = [[x, y0 + s * width / 2, z] for x, z in p for s in (-1, 1)]
    return hull(pts)


def merge(*meshes) -> trimesh.Trimesh:
    return trimesh.util.concatenate(list(meshes))


def wheels(xs, y_half, radius, width, z) -> trimesh.Trimesh:
    return merge(*[cyl(radius, width, (x, s * y_half, z), "y", 18) for x in xs for s in (-1, 1)])


# --------------------------------------------------------------------------- the units
def _apc():
    body = prism([(-3.5, 0.4), (3.0, 0.4), (3.5, 1.1), (2.6, 2.1), (-3.5, 2.1)], 2.9)
    top = box((1.2, 1.0, 0.35), (0.8, 0.0, 2.27))  # commander's cupola, no gun turret
    parts = {
        "hull": Part(
            "hull", [Geom(merge(body, top)), Geom(wheels([-2.6, -0.9, 0.9, 2.4], 1.25, 0.55, 0.4, 0.55), "dark")]
        )
    }
    return parts


def _tank():
    hull_m = prism([(-3.5, 0.45), (3.1, 0.45), (3.6, 1.0), (3.0, 1.45), (-3.5, 1.45)], 3.5)
    tracks = merge(
        *[
            prism([(-3.6, 0.05), (3.3, 0.05), (3.75, 0.6), (3.5, 0.95), (-3.7, 0.95), (-3.85, 0.5)], 0.65, s * 1.6)
            for s in (-1, 1)
        ]
    )
    turret = hull(
        [
            [x, y, z]
            for x, y, z in [
                (-1.7, -1.45, 0.0),
                (-1.7, 1.45, 0.0),
                (1.3, -1.35, 0.0),
                (1.3, 1.35, 0.0),
                (2.0, -0.7, 0.0),
                (2.0, 0.7, 0.0),
                (-1.6, -1.3, 0.85),
                (-1.6, 1.3, 0.85),
                (1.1, -1.1, 0.85),
                (1.1, 1.1, 0.85),
                (1.7, -0.5, 0.75),
                (1.7, 0.5, 0.75),
            ]
        ]
    )
    gun = merge(cyl(0.09, 5.2, (2.6, 0.0, 0.0), "x", 12), cyl(0.17, 0.8, (0.35, 0.0, 0.0), "x", 12))
    return {
        "hull": Part("hull", [Geom(hull_m), Geom(tracks, "dark")], children=["turret"]),
        "turret": Part(
            "turret", [Geom(turret)], parent="hull", pos=(-0.3, 0.0, 1.45), joint=("yaw", (0, 0, 1)), children=["gun"]
        ),
        "gun": Part("gun", [Geom(gun, "metal")], parent="turret", pos=(1.6, 0.0, 0.42), joint=("pitch", (0, -1, 0))),
    }


def _ml():
    chassis = box((9.5, 2.6, 0.5), (0.0, 0.0, 1.05))
    cab = prism([(3.2, 1.2), (4.75, 1.2), (4.75, 2.4), (4.2, 3.0), (3.2, 3.0)], 2.6)
    glass = prism([(4.72, 2.1), (4.78, 2.1), (4.3, 2.9), (4.25, 2.9)], 2.3)
    base = box((2.0, 2.2, 0.5), (-3.0, 0.0, 1.55))
    rack = merge(
        *[cyl(0.32, 6.0, (2.6, y, z), "x", 10) for y in (-0.75, 0.0, 0.75) for z in (0.35, 1.0)],
        box((6.0, 2.3, 0.12), (2.6, 0.0, 0.0)),
    )
    return {
        "hull": Part(
            "hull",
            [
                Geom(merge(chassis, cab, base)),
                Geom(glass, "glass"),
                Geom(wheels([-3.6, -2.2, 0.0, 3.6], 1.15, 0.6, 0.45, 0.6), "dark"),
            ],
            children=["rack"],
        ),
        "rack": Part("rack", [Geom(rack)], parent="hull", pos=(-4.0, 0.0, 1.85), joint=("pitch", (0, -1, 0))),
    }


def _hel():
    fus = merge(
        ellipsoid((3.2, 1.15, 1.25), (0.8, 0, 1.75)),
        hull(
            [
                [-2.0, -0.4, 1.3],
                [-2.0, 0.4, 1.3],
                [-2.0, -0.4, 2.4],
                [-2.0, 0.4, 2.4],
                [-8.8, -0.15, 2.2],
                [-8.8, 0.15, 2.2],
                [-8.8, -0.15, 2.6],
                [-8.8, 0.15, 2.6],
            ]
        ),
        box((1.2, 0.15, 1.6), (-8.6, 0, 3.1)),
        box((1.0, 3.0, 0.1), (-7.6, 0, 2.4)),
    )
    glass = ellipsoid((1.3, 0.9, 0.7), (3.0, 0, 1.85))
    skids = merge(
        cyl(0.07, 4.5, (0.8, -1.1, 0.07), "x", 8),
        cyl(0.07, 4.5, (0.8, 1.1, 0.07), "x", 8),
        *[box((0.08, 0.08, 0.75), (x, s * 1.05, 0.45)) for x in (-0.5, 2.0) for s in (-1, 1)],
    )
    mast = cyl(0.15, 0.6, (0.5, 0, 3.2), "z", 10)
    blades = merge(box((14.0, 0.45, 0.06)), box((0.45, 14.0, 0.06)))  # four blades, 14 m rotor
    tail_blades = merge(box((0.25, 0.05, 2.2)), box((2.2, 0.05, 0.25)))
    return {
        "hull": Part(
            "hull",
            [Geom(fus), Geom(glass, "glass"), Geom(merge(skids, mast), "dark")],
            children=["rotor", "tail_rotor"],
        ),
        "rotor": Part("rotor", [Geom(blades, "rotor")], parent="hull", pos=(0.5, 0.0, 3.55), joint=("spin", (0, 0, 1))),
        "tail_rotor": Part(
            "tail_rotor", [Geom(tail_blades, "rotor")], parent="hull", pos=(-8.7, 0.25, 2.8), joint=("spin", (0, 1, 0))
        ),
    }


def _uav():
    fus = merge(ellipsoid((1.8, 0.28, 0.3), (0.0, 0, 0.0)), box((0.08, 0.04, 0.7), (-1.55, 0, 0.35)))
    wing = hull(
        [
            [0.35, -2.6, 0.12],
            [0.35, 2.6, 0.12],
            [-0.2, -2.6, 0.12],
            [-0.2, 2.6, 0.12],
            [0.45, -0.3, 0.2],
            [0.45, 0.3, 0.2],
            [-0.3, 0.0, 0.16],
        ]
    )
    tail = hull([[-1.4, -0.9, 0.05], [-1.4, 0.9, 0.05], [-1.75, -0.9, 0.05], [-1.75, 0.9, 0.05], [-1.55, 0, 0.1]])
    prop = merge(box((0.04, 1.0, 0.1)), box((0.04, 0.1, 1.0)))
    return {
        "hull": Part("hull", [Geom(merge(fus, wing, tail))], children=["prop"]),
        "prop": Part("prop", [Geom(prop, "rotor")], parent="hull", pos=(-1.85, 0.0, 0.0), joint=("spin", (1, 0, 0))),
    }


def _jeep():
    body = prism([(-2.1, 0.45), (2.1, 0.45), (2.1, 1.05), (0.6, 1.15), (-2.1, 1.15)], 1.85)
    frame = merge(
        box((0.06, 1.7, 0.5), (0.55, 0, 1.4)),
        *[box((0.06, 0.06, 0.75), (-1.6, s * 0.85, 1.5)) for s in (-1, 1)],
        box((2.2, 1.75, 0.05), (-0.5, 0, 1.88)),
    )
    return {"hull": Part("hull", [Geom(merge(body, frame)), Geom(wheels([-1.35, 1.35], 0.8, 0.4, 0.3, 0.4), "dark")])}


def _mrapv():
    vhull = prism([(-3.2, 0.55), (3.2, 0.55), (3.2, 0.9), (-3.2, 0.9)], 1.2)
    body = prism([(-3.3, 0.9), (2.0, 0.9), (3.3, 1.3), (3.3, 1.8), (2.3, 2.9), (-3.3, 2.9)], 2.6)
    glass = prism([(2.45, 2.0), (2.95, 2.0), (2.3, 2.75), (2.05, 2.75)], 2.62)
    turret = cyl(0.45, 0.35, (-0.3, 0, 3.07), "z", 12)
    return {
        "hull": Part(
            "hull",
            [
                Geom(merge(vhull, body, turret)),
                Geom(glass, "glass"),
                Geom(wheels([-2.2, 2.2], 1.1, 0.62, 0.45, 0.62), "dark"),
            ],
        )
    }


def _truck():
    chassis = box((8.0, 2.4, 0.4), (0.0, 0.0, 1.0))
    cab = prism([(2.2, 1.2), (4.0, 1.2), (4.0, 2.3), (3.6, 2.9), (2.2, 2.9)], 2.4)
    glass = prism([(3.97, 2.25), (4.03, 2.25), (3.65, 2.8), (3.6, 2.8)], 2.2)
    cargo = merge(
        box((5.6, 2.5, 0.3), (-1.0, 0.0, 1.35)),
        hull(
            [[x, s * 1.25, z] for x in (-3.8, 1.8) for s in (-1, 1) for z in (1.5, 2.9)]
            + [[x, s * 0.9, 3.25] for x in (-3.8, 1.8) for s in (-1, 1)]
        ),
    )
    return {
        "hull": Part(
            "hull",
            [
                Geom(merge(chassis, cab, cargo)),
                Geom(glass, "glass"),
                Geom(wheels([-3.0, -1.7, 2.9], 1.05, 0.55, 0.4, 0.55), "dark"),
            ],
        )
    }


_BUILDERS = {
    "apc": _apc,
    "apc_camo": _apc,
    "tank": _tank,
    "tank_camo": _tank,
    "ml": _ml,
    "hel": _hel,
    "uav": _uav,
    "jeep": _jeep,
    "mrapv": _mrapv,
    "truck": _truck,
}


def _world_points(parts: dict[str, Part]) -> np.ndarray:
    """All vertices of the unit at rest, in the root frame."""
    pts = []

    def offset(p: Part) -> np.ndarray:
        o = np.asarray(p.pos, float)
        while p.parent is not None:
            p = parts[p.parent]
            o = o + np.asarray(p.pos, float)
        return o

    for p in parts.values():
        pts += [g.mesh.vertices + offset(p) for g in p.geoms]
    return np.concatenate(pts)


_CACHE: dict[str, UnitModel] = {}


def build_unit(name: str) -> UnitModel:
    """The unit's parts with the origin moved to the centre of its bounding box at rest."""
    if name in _CACHE:
        return _CACHE[name]
    if name not in _BUILDERS:
        raise KeyError(f"unknown unit '{name}'; units: {', '.join(_BUILDERS)}")
    parts = _BUILDERS[name]()
    pts = _world_points(parts)
    lo, hi = pts.min(0), pts.max(0)
    centre = (lo + hi) / 2
    for g in parts["hull"].geoms:  # the root's geoms move; children are placed relative to it
        g.mesh.apply_translation(-centre)
    for p in parts.values():
        if p.parent == "hull":
            p.pos = tuple(np.asarray(p.pos, float) - centre)
    model = UnitModel(name, parts, hi - lo, ride_height=float(centre[2] - lo[2]))
    _CACHE[name] = model
    return model


def triplanar_uv(mesh: trimesh.Trimesh, scale_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unshared vertices, faces and texture coordinates by planar projection on each face's
    dominant axis (no UV seams to author; the pattern is continuous across flat faces)."""
    tri = mesh.vertices[mesh.faces]  # (F, 3, 3)
    n = np.abs(mesh.face_normals)
    ax = np.argmax(n, axis=1)
    keep = np.array([[1, 2], [0, 2], [0, 1]])[ax]  # drop the dominant axis
    uv = np.take_along_axis(tri, keep[:, None, :].repeat(3, 1), axis=2) / scale_m
    verts = tri.reshape(-1, 3)
    faces = np.arange(len(verts)).reshape(-1, 3)
    return verts, faces, uv.reshape(-1, 2)


def obj_bytes(mesh: trimesh.Trimesh, uv_scale_m: float = 3.0) -> bytes:
    """Wavefront OBJ text with texture coordinates, for MuJoCo's mesh loader."""
    v, f, uv = triplanar_uv(mesh, uv_scale_m)
    lines = [f"v {a:.5f} {b:.5f} {c:.5f}" for a, b, c in v]
    lines += [f"vt {a:.5f} {b:.5f}" for a, b in uv]
    lines += [f"f {a + 1}/{a + 1} {b + 1}/{b + 1} {c + 1}/{c + 1}" for a, b, c in f]
    return ("\n".join(lines) + "\n").encode()
