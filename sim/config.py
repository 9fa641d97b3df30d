"""Scenario configuration: typed schema, YAML presets, validation with errors that name the field.

A scenario is a YAML file (presets in ``assets/scenarios/``). ``extends: NAME`` starts from
another preset and overrides what the file sets (mappings merge, lists replace). The resolved
config is plain JSON and is saved in every sequence's ``meta.json``.

Every field, its type, unit and allowed values are declared once, in the dataclasses below;
:func:`resolve` turns a mapping into a validated :class:`Scenario` or raises
:class:`ConfigError` naming the field, what was found and what is allowed.
"""

from __future__ import annotations

import difflib
import typing
from dataclasses import MISSING, asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import yaml

ASSETS_DIR = Path(__file__).resolve().parents[1] / "assets"
SCENARIO_DIR = ASSETS_DIR / "scenarios"

#: the combat units of paper Table 1: name -> (class name, camouflaged by default)
UNITS: dict[str, tuple[str, bool]] = {
    "apc": ("transport vehicle", False),
    "apc_camo": ("transport vehicle", True),
    "tank": ("tank", False),
    "tank_camo": ("tank", True),
    "ml": ("missile launcher", True),
    "hel": ("helicopter", False),
    "uav": ("uav", False),
    "jeep": ("jeep", True),
    "mrapv": ("mrap vehicle", True),
    "truck": ("truck", True),
}
LIGHTING = ("noon", "low_sun", "dusk", "overcast")
GROUNDS = ("woodland", "desert", "urban")
BEHAVIOURS = ("drive", "parked", "hover", "fly")
AGENT_KINDS = ("ground", "uav")
AGENT_PATHS = ("drive", "orbit")
CAMOUFLAGE = ("auto", "none", "woodland", "desert", "urban")
MAX_IMAGE_SIDE = 4096  # offscreen framebuffer limit we allocate (llvmpipe allows 8192; be safe)


class ConfigError(ValueError):
    """An invalid scenario: the message names the field and the allowed values."""


def _f(default: Any, *, lo: float | None = None, hi: float | None = None, choices: tuple = (), doc: str = ""):
    meta = {"lo": lo, "hi": hi, "choices": choices, "doc": doc}
    if isinstance(default, (list, dict)):
        return field(default_factory=lambda d=default: type(d)(d), metadata=meta)
    return field(default=default, metadata=meta)


@dataclass
class CameraConfig:
    width: int = _f(640, lo=16, hi=MAX_IMAGE_SIDE, doc="image width, px")
    height: int = _f(480, lo=16, hi=MAX_IMAGE_SIDE, doc="image height, px")
    hfov_deg: float = _f(80.0, lo=20.0, hi=150.0, doc="horizontal field of view, degrees")
    baseline_m: float = _f(0.4, lo=0.01, hi=5.0, doc="stereo baseline, m (cam1 at +x of cam0)")
    hz: float = _f(10.0, lo=1.0, hi=60.0, doc="frame rate, Hz")
    max_range_m: float = _f(300.0, lo=1.0, hi=600.0, doc="depth beyond this is written as 0, m")
    mount_xyz_m: list = _f([1.2, 0.0, 1.6], doc="cam0 position in the body frame (x fwd, y left, z up), m")
    tilt_deg: float = _f(4.0, lo=-60.0, hi=89.0, doc="downward tilt of the rig, degrees")


@dataclass
class ImuConfig:
    hz: float = _f(200.0, lo=50.0, hi=2000.0, doc="IMU rate, Hz")
    gyro_noise_density: float = _f(1.7e-4, lo=0.0, hi=1.0, doc="gyro white noise, rad/s/sqrt(Hz)")
    gyro_bias_random_walk: float = _f(1.9e-5, lo=0.0, hi=1.0, doc="gyro bias walk, rad/s^2/sqrt(Hz)")
    accel_noise_density: float = _f(2.0e-3, lo=0.0, hi=10.0, doc="accel white noise, m/s^2/sqrt(Hz)")
    accel_bias_random_walk: float = _f(3.0e-3, lo=0.0, hi=10.0, doc="accel bias walk, m/s^3/sqrt(Hz)")
    gyro_bias_init: float = _f(2.0e-3, lo=0.0, hi=1.0, doc="std of the initial gyro bias, rad/s")
    accel_bias_init: float = _f(0.03, lo=0.0, hi=5.0, doc="std of the initial accel bias, m/s^2")


@dataclass
class RenderConfig:
    shadows: bool = _f(False, doc="shadow mapping (about 3x slower on the CPU renderer)")
    lighting: str = _f("noon", choices=LIGHTING, doc="lighting preset")
    haze: float = _f(0.3, lo=0.0, hi=1.0, doc="distance fog, 0 = clear, 1 = thick")
    antialias: bool = _f(True, doc="multisample anti-aliasing of the RGB images")
    supersample: int = _f(
        1,
        lo=1,
        hi=4,
        doc="RGB rendered at this many times the image size and averaged down: edges placed finer than the "
        "multisampling alone (which locks a small target's stereo toward whole pixels); its square times the "
        "pixels (bfm generate about 2x slower at 2)",
    )


@dataclass
class WorldConfig:
    size_m: float = _f(500.0, lo=50.0, hi=5000.0, doc="side of the square terrain, m")
    relief_m: float = _f(6.0, lo=0.0, hi=100.0, doc="height of the hills, m")
    ground: str = _f("woodland", choices=GROUNDS + ("random",), doc="terrain texture and default camouflage")
    rocks: int = _f(60, lo=0, hi=2000, doc="number of rocks")
    trees: int = _f(80, lo=0, hi=2000, doc="number of trees")
    bushes: int = _f(80, lo=0, hi=2000, doc="number of bushes")
    ruins: int = _f(0, lo=0, hi=500, doc="number of ruined walls / buildings")
    clear_radius_m: float = _f(6.0, lo=0.0, hi=100.0, doc="clutter keeps this far from agent and target paths, m")


@dataclass
class TurnConfig:
    t_s: float = _f(1.0, lo=0.0, doc="start of the turn, s")
    yaw_rate_dps: float = _f(120.0, lo=-720.0, hi=720.0, doc="peak yaw rate, deg/s (+ = left)")
    duration_s: float = _f(0.8, lo=0.05, hi=60.0, doc="duration of the turn, s")


@dataclass
class AgentConfig:
    kind: str = _f("ground", choices=AGENT_KINDS, doc="ground vehicle or UAV")
    path: str = _f("drive", choices=AGENT_PATHS, doc="drive forward with turns, or orbit the targets")
    speed_mps: float = _f(8.0, lo=0.0, hi=60.0, doc="cruise speed, m/s")
    speed_variation: float = _f(0.3, lo=0.0, hi=1.0, doc="relative speed changes over the run")
    altitude_m: float = _f(25.0, lo=2.0, hi=500.0, doc="UAV height above ground, m")
    turns: list = _f([], doc="list of {t_s, yaw_rate_dps, duration_s}")
    random_turns: int = _f(0, lo=0, hi=100, doc="extra turns at random times")
    vibration_deg: float = _f(0.8, lo=0.0, hi=10.0, doc="pitch/roll from rough ground, degrees")


@dataclass
class TargetConfig:
    unit: str = _f("tank", choices=tuple(UNITS), doc="combat unit of paper Table 1")
    behaviour: str = _f("drive", choices=BEHAVIOURS, doc="drive (ground), parked, hover (hel), fly (hel, uav)")
    count: int = _f(1, lo=1, hi=50, doc="how many of this unit")
    speed_mps: float = _f(8.0, lo=0.0, hi=80.0, doc="speed, m/s (ground units up to ~20)")
    distance_m: list = _f([25.0, 70.0], doc="[min, max] distance from the agent's path where it is seen, m")
    appear_s: float = _f(-1.0, lo=-1.0, doc="time at which it is in front of the agent (-1 = random)")
    camouflage: str = _f("auto", choices=CAMOUFLAGE, doc="auto = Table 1 (camouflaged units match the ground)")
    crossing: bool = _f(True, doc="moving units cross the agent's view (else drive along it)")
    altitude_m: float = _f(20.0, lo=0.0, hi=500.0, doc="height above ground of aircraft, m")


@dataclass
class SamplingConfig:
    """The paper's four sampling strategies for training data (section 3.1)."""

    multi_angle: bool = _f(False, doc="agent orbits the targets at varied heights and ranges")
    camouflage_occlusion: bool = _f(False, doc="camouflage every unit, put occluders around them")
    lighting_variation: bool = _f(False, doc="random lighting preset, sun direction and haze")
    maneuvers: bool = _f(False, doc="turrets slew, racks tilt, vehicles weave")


@dataclass
class Scenario:
    name: str = _f("custom", doc="preset name")
    version: int = _f(1, lo=1, doc="preset version")
    description: str = _f("", doc="one line shown by `bfm scenarios`")
    frames: int = _f(60, lo=2, hi=100_000, doc="number of frames")
    seed: int = _f(0, lo=0, doc="default seed (the CLI's --seed overrides)")
    camera: CameraConfig = field(default_factory=CameraConfig)
    imu: ImuConfig = field(default_factory=ImuConfig)
    render: RenderConfig = field(default_factory=RenderConfig)
    world: WorldConfig = field(default_factory=WorldConfig)
    agent: AgentConfig = field(default_factory=AgentConfig)
    targets: list = _f([], doc="list of target groups")
    random_targets: int = _f(0, lo=0, hi=100, doc="extra units of Table 1 drawn at random per seed")
    sampling: SamplingConfig = field(default_factory=SamplingConfig)

    @property
    def duration_s(self) -> float:
        return (self.frames - 1) / self.camera.hz

    def to_dict(self) -> dict:
        return asdict(self)


_LIST_ITEMS = {("AgentConfig", "turns"): TurnConfig, ("Scenario", "targets"): TargetConfig}


def _type_name(t: Any) -> str:
    return getattr(t, "__name__", str(t))


def _convert(value: Any, typ: Any, where: str) -> Any:
    if typ is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true or false, got {value!r}")
        return value
    if typ is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if typ is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if typ is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    if typ is list:
        if not isinstance(value, list):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        return list(value)
    raise ConfigError(f"{where}: unsupported type {_type_name(typ)}")


def _build(cls: type, data: Any, where: str) -> Any:
    if not isinstance(data, dict):
        raise ConfigError(f"{where or 'scenario'}: expected a mapping of fields, got {data!r}")
    hints = typing.get_type_hints(cls)
    known = {f.name: f for f in fields(cls)}
    unknown = [k for k in data if k not in known]
    if unknown:
        k = unknown[0]
        close = difflib.get_close_matches(str(k), list(known), n=1)
        hint = f" (did you mean '{close[0]}'?)" if close else ""
        prefix = f"{where}.{k}: " if where else ""
        raise ConfigError(f"{prefix}unknown field '{k}'{hint}; allowed: {', '.join(known)}")
    kwargs = {}
    for name, f in known.items():
        sub = f"{where}.{name}" if where else name
        typ = hints[name]
        if name not in data:
            continue
        value = data[name]
        if isinstance(typ, type) and hasattr(typ, "__dataclass_fields__"):
            kwargs[name] = _build(typ, value, sub)
            continue
        v = _convert(value, typ, sub)
        meta = f.metadata
        if meta.get("choices") and v not in meta["choices"]:
            raise ConfigError(f"{sub}: {v!r} is not allowed; choose one of {', '.join(meta['choices'])}")
        if meta.get("lo") is not None and v < meta["lo"]:
            raise ConfigError(f"{sub}: {v!r} is below the minimum {meta['lo']}")
        if meta.get("hi") is not None and v > meta["hi"]:
            raise ConfigError(f"{sub}: {v!r} is above the maximum {meta['hi']}")
        item_cls = _LIST_ITEMS.get((cls.__name__, name))
        if item_cls is not None:
            v = [_build(item_cls, it, f"{sub}[{i}]") for i, it in enumerate(v)]
        kwargs[name] = v
    obj = cls(**kwargs)
    _check(obj, where)
    return obj


def _is_number(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def _check(obj: Any, where: str) -> None:
    """Cross-field rules the per-field ranges cannot express."""
    p = f"{where}." if where else ""
    if isinstance(obj, CameraConfig):
        if len(obj.mount_xyz_m) != 3 or not all(_is_number(x) for x in obj.mount_xyz_m):
            raise ConfigError(f"{p}mount_xyz_m: expected [x, y, z] in metres, got {obj.mount_xyz_m!r}")
    if isinstance(obj, TargetConfig):
        d = obj.distance_m
        if len(d) != 2 or not all(_is_number(x) for x in d) or not 0 < d[0] <= d[1]:
            raise ConfigError(f"{p}distance_m: expected [min, max] with 0 < min <= max, got {d!r}")
        air = obj.unit in ("hel", "uav")
        if obj.behaviour == "drive" and air:
            raise ConfigError(f"{p}behaviour: '{obj.unit}' flies; use hover, fly or parked")
        if obj.behaviour in ("hover", "fly") and not air:
            raise ConfigError(f"{p}behaviour: '{obj.unit}' is a ground unit; use drive or parked")
        if obj.behaviour == "hover" and obj.unit == "uav":
            pass  # quad-rotor UAVs may hover
    if isinstance(obj, Scenario):
        big = max(obj.camera.width, obj.camera.height) * obj.render.supersample
        if big > MAX_IMAGE_SIDE:
            raise ConfigError(
                f"{p}render.supersample: {obj.render.supersample} renders {big} px, above the "
                f"{MAX_IMAGE_SIDE} px buffer limit; lower it or the image size"
            )
        if obj.camera.hz > obj.imu.hz:
            raise ConfigError(f"{p}imu.hz: {obj.imu.hz} must be at least camera.hz ({obj.camera.hz})")
        ratio = obj.imu.hz / obj.camera.hz
        if abs(ratio - round(ratio)) > 1e-9:
            raise ConfigError(f"{p}imu.hz: must be a whole multiple of camera.hz ({obj.camera.hz}), got {obj.imu.hz}")


def _deep_merge(base: dict, over: dict) -> dict:
    out = dict(base)
    for k, v in over.items():
        out[k] = _deep_merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def preset_names() -> list[str]:
    return sorted(p.stem for p in SCENARIO_DIR.glob("*.yaml"))


def _load_yaml(path: Path) -> dict:
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as e:
        raise ConfigError(f"{path}: not valid YAML: {e}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: a scenario file must be a mapping of fields")
    return data


def _raw(name_or_path: str, seen: tuple = ()) -> dict:
    p = Path(name_or_path)
    if p.suffix in (".yaml", ".yml") or p.exists():
        if not p.exists():
            raise ConfigError(f"scenario file {p} does not exist")
        path = p
    else:
        name = name_or_path
        base, _, ver = name.rpartition("-v")
        if base and ver.isdigit():
            name = base
        path = SCENARIO_DIR / f"{name}.yaml"
        if not path.exists():
            allowed = preset_names()
            close = difflib.get_close_matches(name, allowed, n=1)
            hint = f" (did you mean '{close[0]}'?)" if close else ""
            raise ConfigError(
                f"unknown scenario '{name_or_path}'{hint}; presets: {', '.join(allowed)}, "
                "or give the path of a .yaml file"
            )
        if base and ver.isdigit():
            have = _load_yaml(path).get("version", 1)
            if int(ver) != have:
                raise ConfigError(f"scenario '{name_or_path}': this bfm has {name}-v{have}, not v{ver}")
    if path.resolve() in seen:
        raise ConfigError(f"{path}: 'extends' forms a cycle")
    data = _load_yaml(path)
    parent = data.pop("extends", None)
    if parent is not None:
        if not isinstance(parent, str):
            raise ConfigError(f"{path}: extends: expected a preset name, got {parent!r}")
        data = _deep_merge(_raw(parent, seen + (path.resolve(),)), data)
    return data


def resolve(data: dict) -> Scenario:
    """Validated scenario from a plain mapping (e.g. a saved meta.json 'scenario')."""
    return _build(Scenario, data, "")


def load(name_or_path: str, overrides: dict | None = None) -> Scenario:
    """Load a preset by name ('default', 'convoy-v1') or a YAML path, apply overrides, validate."""
    data = _raw(name_or_path)
    if overrides:
        data = _deep_merge(data, overrides)
    return resolve(data)


def describe_fields(cls: type = Scenario, prefix: str = "") -> list[tuple[str, str, Any, str]]:
    """(field, type, default, doc) of every field, for documentation and `bfm scenarios --fields`."""
    out = []
    hints = typing.get_type_hints(cls)
    for f in fields(cls):
        typ = hints[f.name]
        name = f"{prefix}{f.name}"
        if isinstance(typ, type) and hasattr(typ, "__dataclass_fields__"):
            out += describe_fields(typ, name + ".")
            continue
        default = f.default if f.default is not MISSING else f.default_factory()
        out.append((name, _type_name(typ), default, f.metadata.get("doc", "")))
        item = _LIST_ITEMS.get((cls.__name__, f.name))
        if item is not None:
            out += describe_fields(item, name + "[].")
    return out
