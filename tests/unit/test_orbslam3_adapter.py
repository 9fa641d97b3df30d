"""The ORB-SLAM3 adapter: settings it writes, and a clear message when the package is missing."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from eval.baselines import orbslam3
from sim.format import Meta


def _meta():
    K = np.array([[381.0, 0, 319.5], [0, 381.0, 239.5], [0, 0, 1]])
    return Meta({}, 640, 480, K, 0.4, np.eye(4), np.eye(4), 10.0, 200.0, 0.01, [])


def test_settings_describe_the_rectified_pair():
    y = orbslam3.settings_yaml(_meta())
    assert y.startswith("%YAML:1.0")
    for want in ("Camera1.fx: 381.000000", "Camera2.cx: 319.500000", "Camera.fps: 10", "Camera.width: 640",
                 "data: [1.000000, 0.000000, 0.000000, 0.400000"):  # fmt: skip
        assert want in y


def test_missing_package_is_a_clear_error(monkeypatch, tmp_path):
    monkeypatch.setattr(orbslam3, "available", lambda: False)
    with pytest.raises(RuntimeError, match="pip install pyorbslam3"):
        orbslam3.run(tmp_path, tmp_path / "out", tmp_path / "voc.txt")


def test_missing_vocabulary_is_named(tmp_path):
    with pytest.raises(FileNotFoundError, match="orb_vocabulary"):
        orbslam3.vocabulary_file(tmp_path / "nope.txt", tmp_path)


def test_the_bench_row_is_the_median_of_repeated_runs(monkeypatch, tmp_path):
    """ORB-SLAM3 is not deterministic: the bench runs it several times and keeps the median run,
    with every run's ATE."""
    from eval import bench

    ates = iter([6.99, 0.02, 0.58])
    done = []
    monkeypatch.setattr(orbslam3, "available", lambda: True)
    monkeypatch.setattr(orbslam3, "run", lambda seq, out, voc: done.append(Path(out)))
    monkeypatch.setattr(
        bench,
        "evaluate",
        lambda seq, run: {"agent": {"ate_rmse_m": next(ates)}, "targets": {}, "timing": {}, "T_gt_est": None},
    )
    voc = tmp_path / "voc.txt"
    voc.write_text("x")
    r = bench._orbslam3(tmp_path / "seq", tmp_path / "orbslam3", voc, repeats=3)
    assert r["ate_runs_m"] == [6.99, 0.02, 0.58]
    assert r["agent"]["ate_rmse_m"] == 0.58 and r["run"] == str(done[2])
    assert len({str(d) for d in done}) == 3
