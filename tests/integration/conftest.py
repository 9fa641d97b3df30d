"""One generated sequence shared by the integration tests (offscreen OpenGL)."""

from __future__ import annotations

import pytest

from sim import config
from sim import format as fmt

N_FRAMES = 14


@pytest.fixture(scope="session")
def seq_dir(tmp_path_factory):
    from sim.generate import generate

    out = tmp_path_factory.mktemp("gen") / "default"
    cfg = config.load("default", {"frames": N_FRAMES})
    generate(cfg, out, progress=False)
    return out


@pytest.fixture(scope="session")
def seq(seq_dir):
    return fmt.Sequence(seq_dir)
