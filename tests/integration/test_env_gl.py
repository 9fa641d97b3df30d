"""The Gymnasium environment: conformance, seeding, episode ends (offscreen GL)."""

from __future__ import annotations

import warnings

import gymnasium
import numpy as np
import pytest

import sim  # noqa: F401 - registers bfm/Recon-v0

pytestmark = pytest.mark.gl


def make(**kw):
    return gymnasium.make("bfm/Recon-v0", scenario="default", size=(160, 120), **kw)


def test_check_env_without_warnings():
    from gymnasium.utils.env_checker import check_env

    env = make(render_mode="rgb_array")
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        check_env(env.unwrapped)
    env.close()
    assert not [str(x.message) for x in w]


def test_same_seed_same_observations():
    a, b = make(), make()
    oa, _ = a.reset(seed=7)
    ob, _ = b.reset(seed=7)
    for _ in range(4):
        act = np.array([0.4, 0.1], np.float32)
        for k in ("left", "right", "imu"):
            np.testing.assert_array_equal(oa[k], ob[k])
        oa, ra, *_ = a.step(act)
        ob, rb, *_ = b.step(act)
        assert ra == rb
    c = make()
    oc, _ = c.reset(seed=8)
    assert not np.array_equal(oc["left"], a.reset(seed=7)[0]["left"])
    for e in (a, b, c):
        e.close()


def test_imu_and_info_follow_the_motion():
    env = make(max_steps=6)
    obs, info = env.reset(seed=1)
    p0 = np.array(info["agent_position"])
    truncated = False
    steps = 0
    while not truncated:
        obs, r, terminated, truncated, info = env.step(np.array([0.5, 0.0], np.float32))  # 10 m/s straight
        steps += 1
        assert not terminated
        imu = obs["imu"]
        assert imu.shape == (20, 7) and np.all(np.diff(imu[:, 0]) > 0)
        assert abs(np.median(imu[:, 6]) - 9.81) < 1.0  # specific force carries gravity
    assert steps == 6
    travelled = np.linalg.norm(np.array(info["agent_position"])[:2] - p0[:2])
    assert abs(travelled - 10.0 * 0.6) < 0.3
    assert set(info["targets"]) == {1, 2, 3, 4, 5, 6}
    env.close()


def test_recording_is_a_sequence_with_the_imu_the_agent_received(tmp_path):
    from sim import format as fmt

    env = make(max_steps=5, record=str(tmp_path / "ep"))
    obs, info = env.reset(seed=2)
    assert obs["imu"][-1, 0] == 0.0 and np.all(obs["imu"][:, 0] <= 0.0)  # the period before t = 0
    assert info["gt_flow_prev"] is None and info["instance"].dtype == np.uint16
    lefts, imus = [obs["left"]], []
    done = False
    while not done:
        obs, _, term, trunc, info = env.step(np.array([0.6, 0.2], np.float32))
        lefts.append(obs["left"])
        imus.append(obs["imu"])
        assert info["gt_flow_prev"].shape == (120, 160, 2)
        done = term or trunc
    with pytest.raises(RuntimeError, match="one episode"):
        env.reset(seed=3)
    env.close()
    seq = fmt.Sequence(tmp_path / "ep")
    assert seq.n == 6 and list(seq.t_ns) == [k * 100_000_000 for k in range(6)]
    for k in (0, 5):
        np.testing.assert_array_equal(seq.rgb(k), lefts[k])
    imu = seq.imu()
    assert imu["t_ns"][0] == 0 and np.all(np.diff(imu["t_ns"]) == 5_000_000) and len(imu["t_ns"]) == 101
    got = np.column_stack([imu["wx"], imu["wy"], imu["wz"], imu["ax"], imu["ay"], imu["az"]])[1:]
    np.testing.assert_allclose(got, np.concatenate(imus)[:, 1:], rtol=1e-6, atol=1e-7)
    np.testing.assert_array_equal(seq.flow(4), info["gt_flow_prev"])  # the GT flow info gave online, 4 -> 5
    np.testing.assert_array_equal(seq.instance(5), info["instance"])
