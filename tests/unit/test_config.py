"""Unit tests of sim/config.py: presets load, and invalid scenarios raise a ConfigError that names
the field, what was found and what is allowed."""

from __future__ import annotations

import copy
from pathlib import Path

import pytest
import yaml

from sim import config
from sim.config import ConfigError


def _error(data: dict) -> str:
    with pytest.raises(ConfigError) as e:
        config.resolve(data)
    return str(e.value)


# =========================================================================== presets
def test_load_default():
    s = config.load("default")
    assert isinstance(s, config.Scenario)
    assert s.name == "default"
    assert s.version == 1
    assert s.frames >= 2
    assert s.camera.width > 0 and s.camera.height > 0
    assert len(s.targets) > 0
    assert all(isinstance(t, config.TargetConfig) for t in s.targets)
    assert all(isinstance(t, config.TurnConfig) for t in s.agent.turns)
    assert s.duration_s == pytest.approx((s.frames - 1) / s.camera.hz)


def test_preset_names_include_default():
    names = config.preset_names()
    assert "default" in names
    assert names == sorted(names)


@pytest.mark.parametrize("name", config.preset_names())
def test_every_preset_loads(name: str):
    s = config.load(name)
    assert isinstance(s, config.Scenario)
    # a preset's 'name' field matches its file (keeps `bfm generate --scenario NAME` honest)
    assert s.name == name
    assert config.load(f"{name}-v{s.version}").to_dict() == s.to_dict()


def test_load_with_overrides():
    s = config.load("default", {"frames": 5, "camera": {"hz": 20}})
    base = config.load("default")
    assert s.frames == 5 and s.camera.hz == 20.0
    assert s.camera.width == base.camera.width  # the rest of camera is kept
    assert s.targets == base.targets


def test_overrides_are_validated():
    with pytest.raises(ConfigError, match="camera.hz"):
        config.load("default", {"camera": {"hz": 0.5}})


def test_empty_mapping_gives_defaults():
    s = config.resolve({})
    assert s == config.Scenario()


# =========================================================================== names
def test_unknown_scenario_lists_presets():
    with pytest.raises(ConfigError) as e:
        config.load("no_such_scenario")
    msg = str(e.value)
    assert "no_such_scenario" in msg
    for name in config.preset_names():
        assert name in msg


def test_near_miss_suggests_default():
    with pytest.raises(ConfigError, match=r"did you mean 'default'\?"):
        config.load("defualt")


def test_version_suffix_loads():
    assert config.load("default-v1").to_dict() == config.load("default").to_dict()


def test_wrong_version_suffix_raises():
    with pytest.raises(ConfigError, match="v9") as e:
        config.load("default-v9")
    assert "default-v1" in str(e.value)  # says which version this bfm has


def test_missing_yaml_path(tmp_path: Path):
    p = tmp_path / "nope.yaml"
    with pytest.raises(ConfigError, match="does not exist") as e:
        config.load(str(p))
    assert str(p) in str(e.value)


# =========================================================================== YAML files
def test_yaml_extends_default_overrides_only_what_it_sets(tmp_path: Path):
    p = tmp_path / "mine.yaml"
    p.write_text("extends: default\nframes: 7\ncamera: {width: 320}\nrender: {lighting: dusk}\n")
    s = config.load(str(p))
    base = config.load("default").to_dict()
    expected = copy.deepcopy(base)
    expected["frames"] = 7
    expected["camera"]["width"] = 320
    expected["render"]["lighting"] = "dusk"
    assert s.to_dict() == expected
    assert s.camera.height == base["camera"]["height"]  # sibling field of a merged mapping kept


def test_yaml_extends_lists_replace(tmp_path: Path):
    p = tmp_path / "one_target.yaml"
    p.write_text(yaml.safe_dump({"extends": "default", "targets": [{"unit": "jeep", "behaviour": "parked"}]}))
    s = config.load(str(p))
    assert len(s.targets) == 1
    assert s.targets[0].unit == "jeep" and s.targets[0].behaviour == "parked"
    assert s.targets[0].count == config.TargetConfig().count  # unset item fields take defaults


def test_yaml_extends_chain(tmp_path: Path):
    (tmp_path / "a.yaml").write_text("extends: default\nframes: 9\nseed: 3\n")
    (tmp_path / "b.yaml").write_text(f"extends: {tmp_path / 'a.yaml'}\nseed: 4\n")
    s = config.load(str(tmp_path / "b.yaml"))
    assert (s.frames, s.seed) == (9, 4)
    assert s.camera == config.load("default").camera


def test_yaml_without_extends_uses_schema_defaults(tmp_path: Path):
    p = tmp_path / "plain.yml"
    p.write_text("name: plain\nframes: 3\n")
    s = config.load(str(p))
    assert s.name == "plain" and s.frames == 3
    assert s.camera == config.CameraConfig() and s.targets == []


def test_yaml_extends_cycle(tmp_path: Path):
    p = tmp_path / "loop.yaml"
    p.write_text(f"extends: {p}\n")
    with pytest.raises(ConfigError, match="cycle"):
        config.load(str(p))


def test_yaml_extends_not_a_string(tmp_path: Path):
    p = tmp_path / "x.yaml"
    p.write_text("extends: [default]\n")
    with pytest.raises(ConfigError, match="extends"):
        config.load(str(p))


@pytest.mark.parametrize("text", ["frames: [1, 2\n", "- 1\n- 2\n", "just a string\n"])
def test_yaml_malformed(tmp_path: Path, text: str):
    p = tmp_path / "bad.yaml"
    p.write_text(text)
    with pytest.raises(ConfigError) as e:
        config.load(str(p))
    assert str(p) in str(e.value)


def test_yaml_error_in_file_names_field(tmp_path: Path):
    p = tmp_path / "bad_field.yaml"
    p.write_text("extends: default\ncamera: {hz: -1}\n")
    with pytest.raises(ConfigError, match="camera.hz"):
        config.load(str(p))


# =========================================================================== unknown fields
def test_unknown_top_level_field():
    msg = _error({"framez": 3})
    assert "'framez'" in msg
    assert "did you mean 'frames'?" in msg
    assert "allowed:" in msg


def test_unknown_top_level_field_message_has_no_leading_colon():
    assert not _error({"framez": 3}).startswith(":")


def test_unknown_nested_field():
    msg = _error({"camera": {"widht": 3}})
    assert "camera" in msg and "'widht'" in msg
    assert "did you mean 'width'?" in msg


def test_unknown_nested_field_names_dotted_path():
    assert "camera.widht" in _error({"camera": {"widht": 3}})


def test_unknown_target_item_field():
    msg = _error({"targets": [{"unit": "tank", "speeed": 5}]})
    assert "targets[0]" in msg and "'speeed'" in msg
    assert "speed_mps" in msg


def test_unknown_target_item_field_names_dotted_path():
    assert "targets[0].speeed" in _error({"targets": [{"unit": "tank", "speeed": 5}]})


def test_unknown_field_in_second_target_names_index():
    msg = _error({"targets": [{"unit": "tank"}, {"unit": "tank", "colour": "red"}]})
    assert "targets[1]" in msg and "'colour'" in msg


def test_unknown_turn_field():
    msg = _error({"agent": {"turns": [{"t_s": 1.0, "rate": 3}]}})
    assert "agent.turns[0]" in msg and "'rate'" in msg


# =========================================================================== types
@pytest.mark.parametrize(
    "data, where, expected",
    [
        ({"frames": "60"}, "frames", "integer"),  # string for int
        ({"camera": {"width": "640"}}, "camera.width", "integer"),
        ({"frames": True}, "frames", "integer"),  # bool for int
        ({"world": {"rocks": False}}, "world.rocks", "integer"),
        ({"frames": 60.0}, "frames", "integer"),  # float for int
        ({"render": {"shadows": 1}}, "render.shadows", "true or false"),  # number for bool
        ({"render": {"antialias": 0.0}}, "render.antialias", "true or false"),
        ({"sampling": {"maneuvers": "yes"}}, "sampling.maneuvers", "true or false"),
        ({"camera": {"hz": True}}, "camera.hz", "number"),  # bool for float
        ({"camera": {"hfov_deg": "80"}}, "camera.hfov_deg", "number"),
        ({"render": {"lighting": 3}}, "render.lighting", "string"),
        ({"agent": {"turns": {"t_s": 1}}}, "agent.turns", "list"),
        ({"targets": {"unit": "tank"}}, "targets", "list"),
    ],
)
def test_wrong_types(data: dict, where: str, expected: str):
    msg = _error(data)
    assert msg.startswith(f"{where}:"), msg
    assert expected in msg


@pytest.mark.parametrize("data, where", [({"camera": 3}, "camera"), ({"targets": ["tank"]}, "targets[0]")])
def test_section_not_a_mapping(data: dict, where: str):
    msg = _error(data)
    assert msg.startswith(f"{where}:") and "mapping" in msg


def test_int_accepted_for_float():
    s = config.resolve({"camera": {"hz": 20}, "imu": {"hz": 400}})
    assert isinstance(s.camera.hz, float) and s.camera.hz == 20.0


# =========================================================================== ranges, choices
@pytest.mark.parametrize(
    "data, where",
    [
        ({"camera": {"hz": -1}}, "camera.hz"),
        ({"camera": {"hz": 0}}, "camera.hz"),
        ({"imu": {"hz": 0}}, "imu.hz"),
        ({"imu": {"hz": -200}}, "imu.hz"),
        ({"frames": 1}, "frames"),
        ({"seed": -1}, "seed"),
        ({"world": {"rocks": -5}}, "world.rocks"),
        ({"targets": [{"count": 0}]}, "targets[0].count"),
    ],
)
def test_below_minimum(data: dict, where: str):
    msg = _error(data)
    assert msg.startswith(f"{where}:"), msg
    assert "below the minimum" in msg


@pytest.mark.parametrize(
    "data, where",
    [
        ({"camera": {"width": 100_000}}, "camera.width"),
        ({"camera": {"hz": 61}}, "camera.hz"),
        ({"render": {"haze": 1.5}}, "render.haze"),
    ],
)
def test_above_maximum(data: dict, where: str):
    msg = _error(data)
    assert msg.startswith(f"{where}:") and "above the maximum" in msg


def test_choices_violation_lists_allowed():
    msg = _error({"render": {"lighting": "midnight"}})
    assert msg.startswith("render.lighting:")
    assert "'midnight'" in msg
    for choice in config.LIGHTING:
        assert choice in msg


def test_choices_violation_in_target_unit():
    msg = _error({"targets": [{"unit": "battleship"}]})
    assert msg.startswith("targets[0].unit:") and "tank" in msg and "hel" in msg


# =========================================================================== cross-field rules
@pytest.mark.parametrize("unit", ["hel", "uav"])
def test_aircraft_cannot_drive(unit: str):
    msg = _error({"targets": [{"unit": unit, "behaviour": "drive"}]})
    assert msg.startswith("targets[0].behaviour:")
    assert unit in msg and "hover" in msg


@pytest.mark.parametrize("behaviour", ["hover", "fly"])
def test_ground_unit_cannot_fly(behaviour: str):
    msg = _error({"targets": [{"unit": "tank", "behaviour": behaviour}]})
    assert msg.startswith("targets[0].behaviour:") and "ground unit" in msg


def test_behaviour_error_names_right_index():
    ok = {"unit": "tank", "behaviour": "drive"}
    msg = _error({"targets": [ok, ok, {"unit": "hel", "behaviour": "drive"}]})
    assert msg.startswith("targets[2].behaviour:")


@pytest.mark.parametrize(
    "unit, behaviour",
    [("hel", "hover"), ("hel", "fly"), ("hel", "parked"), ("uav", "fly"), ("tank", "parked")],
)
def test_allowed_behaviours(unit: str, behaviour: str):
    s = config.resolve({"targets": [{"unit": unit, "behaviour": behaviour}]})
    assert s.targets[0].behaviour == behaviour


@pytest.mark.parametrize("cam_hz, imu_hz", [(7, 200), (30, 200), (60, 250), (10, 205)])
def test_imu_rate_not_whole_multiple(cam_hz: float, imu_hz: float):
    msg = _error({"camera": {"hz": cam_hz}, "imu": {"hz": imu_hz}})
    assert msg.startswith("imu.hz:") and "whole multiple" in msg and "camera.hz" in msg


@pytest.mark.parametrize("cam_hz, imu_hz", [(10, 200), (20, 200), (25, 200), (30, 300), (12.5, 100)])
def test_imu_rate_whole_multiple_ok(cam_hz: float, imu_hz: float):
    s = config.resolve({"camera": {"hz": cam_hz}, "imu": {"hz": imu_hz}})
    assert s.imu.hz / s.camera.hz == round(s.imu.hz / s.camera.hz)


def test_imu_rate_below_camera_rate():
    msg = _error({"camera": {"hz": 60}, "imu": {"hz": 50}})
    assert msg.startswith("imu.hz:") and "at least camera.hz" in msg


@pytest.mark.parametrize("dist", [[50, 30], [0, 10], [-5, 10], [10], [10, 20, 30], ["a", "b"]])
def test_target_distance_range(dist: list):
    msg = _error({"targets": [{"distance_m": dist}]})
    assert msg.startswith("targets[0].distance_m:")


@pytest.mark.parametrize("xyz", [[1.0, 2.0], [1, 2, 3, 4], ["a", 0, 0]])
def test_camera_mount(xyz: list):
    assert _error({"camera": {"mount_xyz_m": xyz}}).startswith("camera.mount_xyz_m:")


# =========================================================================== dict round trip, docs
def test_to_dict_round_trips_through_resolve():
    s = config.load("default")
    d = s.to_dict()
    assert isinstance(d["camera"], dict) and isinstance(d["targets"][0], dict)
    s2 = config.resolve(d)
    assert s2 == s
    assert s2.to_dict() == d


def test_to_dict_is_yaml_and_json_plain(tmp_path: Path):
    import json

    d = config.load("default").to_dict()
    assert json.loads(json.dumps(d)) == d
    p = tmp_path / "dumped.yaml"
    p.write_text(yaml.safe_dump(d))
    assert config.load(str(p)).to_dict() == d


def test_resolve_does_not_mutate_input():
    d = config.load("default").to_dict()
    before = copy.deepcopy(d)
    config.resolve(d)
    assert d == before


def test_defaults_are_not_shared_between_instances():
    a, b = config.Scenario(), config.Scenario()
    a.camera.mount_xyz_m.append(9.0)
    a.targets.append("x")
    assert len(b.camera.mount_xyz_m) == 3 and b.targets == []


def test_describe_fields():
    rows = config.describe_fields()
    names = [r[0] for r in rows]
    assert "camera.width" in names
    assert "imu.hz" in names and "render.lighting" in names
    assert "targets" in names and "targets[].unit" in names
    assert "agent.turns[].yaw_rate_dps" in names
    by_name = {r[0]: r for r in rows}
    name, typ, default, doc = by_name["camera.width"]
    assert typ == "int" and default == config.CameraConfig().width and "width" in doc
    assert all(len(r) == 4 for r in rows)
    assert len(names) == len(set(names))
