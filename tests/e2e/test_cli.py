"""The `bfm` CLI on bad input: a clear error, exit code 2, nothing the user had is lost."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from sim import render
from sim.cli import main


def run(*args, env=None):
    return subprocess.run([sys.executable, "-m", "sim.cli", *args], capture_output=True, text=True, env=env)


def test_scenarios_lists_presets(capsys):
    assert main(["scenarios"]) == 0
    out = capsys.readouterr().out
    for name in ("default-v1", "convoy-v1", "air-threat-v2", "urban-v1", "train-v1"):
        assert name in out
    assert main(["scenarios", "--fields"]) == 0
    assert "camera.baseline_m" in capsys.readouterr().out


def test_unknown_scenario(capsys, tmp_path):
    assert main(["generate", "--scenario", "defualt", "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert "unknown scenario 'defualt'" in err and "did you mean 'default'" in err and "convoy" in err
    assert not (tmp_path / "x").exists()


@pytest.mark.parametrize(
    "args, words",
    [
        (["--size", "5000x480"], ["camera.width", "maximum"]),
        (["--frames", "-3"], ["frames", "minimum"]),
        (["--frames", "1"], ["frames", "minimum 2"]),
    ],
)
def test_bad_values(capsys, tmp_path, args, words):
    assert main(["generate", "--scenario", "default", "--out", str(tmp_path / "x"), *args]) == 2
    err = capsys.readouterr().err
    for w in words:
        assert w in err


def test_bad_size_syntax():
    r = run("generate", "--scenario", "default", "--out", "x", "--size", "640by480")
    assert r.returncode == 2 and "WIDTHxHEIGHT" in r.stderr


def test_scenario_file_with_unknown_field(tmp_path, capsys):
    f = tmp_path / "mine.yaml"
    f.write_text("extends: default\ncamera: {hfov: 90}\n")
    assert main(["generate", "--scenario", str(f), "--out", str(tmp_path / "x")]) == 2
    assert "camera.hfov: unknown field 'hfov' (did you mean 'hfov_deg'?)" in capsys.readouterr().err


def test_folder_with_data_is_refused_and_kept(tmp_path, capsys):
    out = tmp_path / "seq"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    assert main(["generate", "--scenario", "default", "--out", str(out)]) == 2
    assert "--overwrite" in capsys.readouterr().err
    assert main(["generate", "--scenario", "default", "--out", str(out), "--overwrite"]) == 2
    assert "not part of a sequence" in capsys.readouterr().err
    assert (out / "notes.txt").read_text() == "mine"


def test_no_gl_backend_message(monkeypatch):
    monkeypatch.delenv("MUJOCO_GL", raising=False)
    monkeypatch.setattr(render.ctypes.util, "find_library", lambda name: None)
    with pytest.raises(render.RenderError, match="libegl1.*libosmesa6"):
        render.choose_gl_backend()


def test_invalid_gl_backend_named():
    env = dict(os.environ, MUJOCO_GL="bogus")
    r = run("generate", "--scenario", "default", "--out", "unused_out", "--frames", "2", env=env)
    assert r.returncode == 2 and "MUJOCO_GL='bogus'" in r.stderr and "egl" in r.stderr
    assert not os.path.exists("unused_out")


def test_reader_refuses_incomplete_sequence(tmp_path, capsys):
    assert main(["preview", str(tmp_path)]) == 2
    assert "meta.json is missing" in capsys.readouterr().err


@pytest.mark.gl
def test_generate_overwrite_and_incomplete(tmp_path, capsys):
    out = tmp_path / "seq"
    args = ["generate", "--scenario", "default", "--out", str(out), "--frames", "3", "--size", "160x120", "--quiet"]
    assert main(args) == 0
    assert "3 frames" in capsys.readouterr().out
    assert main(args) == 2  # data there: refused
    assert main([*args, "--overwrite"]) == 0
    (out / "cam0/flow/000001.flo").unlink()
    assert main(["preview", str(out)]) == 2
    assert "cam0/flow/000001.flo is missing" in capsys.readouterr().err
