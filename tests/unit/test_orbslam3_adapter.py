"""The ORB-SLAM3 adapter: settings it writes, and a clear message when the package is missing."""

from __future__ import annotations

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
