"""Closed-loop policies on hand-made poses: they steer from estimates to the right place."""

from __future__ import annotations

import numpy as np
import pytest

from sim.geometry import make_T, rpy_to_rot
from sim.policies import Patrol, Track, Waypoints, heading, parse_waypoints

LIMITS = np.array([20.0, 2.5])


def pose(x, y, yaw):
    return make_T(rpy_to_rot(0.0, 0.0, yaw), np.array([x, y, 0.0]))


def drive(policy, T, targets_of=lambda T: [], steps=200, dt=0.1):
    """Integrate the unicycle the environment integrates; returns the visited poses."""
    out = []
    x, y, yaw = T[0, 3], T[1, 3], heading(T)
    for _ in range(steps):
        T = pose(x, y, yaw)
        a = policy.act(T, targets_of(T)) * np.r_[LIMITS]
        x, y, yaw = x + a[0] * np.cos(yaw) * dt, y + a[0] * np.sin(yaw) * dt, yaw + a[1] * dt
        out.append((x, y, yaw))
    return np.array(out)


def test_heading_of_a_pose():
    assert heading(pose(0, 0, 0.7)) == pytest.approx(0.7)


def test_patrol_follows_a_route_it_starts_beside():
    route = np.column_stack([np.linspace(0, 100, 101), np.zeros(101)])
    path = drive(Patrol(LIMITS, 8.0, route), pose(0, 6, 0.8), steps=120)
    assert np.abs(path[60:, 1]).max() < 1.0  # joined the route
    assert path[-1, 0] > 85 and np.all(np.diff(path[:, 0]) >= -1e-9)


def test_waypoints_are_visited_in_order_then_it_stops():
    wp = parse_waypoints("20,0;20,20; 0,20")
    pol = Waypoints(LIMITS, 8.0, wp)
    path = drive(pol, pose(0, 0, 0), steps=300)
    d = [np.min(np.linalg.norm(path[:, :2] - p, axis=1)) for p in wp]
    assert max(d) < 4.0 and pol.i == 3
    assert np.linalg.norm(path[-1, :2] - path[-20, :2]) < 1e-9  # stopped


def test_track_turns_to_the_target_and_holds_the_standoff():
    tgt = np.array([60.0, 40.0, 0.0])

    def seen(T):
        return [{"id": 3, "class_id": 1, "position": list(tgt), "velocity": [0, 0, 0], "moving": False}]

    path = drive(Track(LIMITS, 10.0, None, standoff_m=30.0), pose(0, 0, np.pi), seen, steps=300)
    d = np.linalg.norm(path[-1, :2] - tgt[:2])
    bearing = np.arctan2(tgt[1] - path[-1, 1], tgt[0] - path[-1, 0])
    assert abs(d - 30.0) < 2.0 and abs((bearing - path[-1, 2] + np.pi) % (2 * np.pi) - np.pi) < 0.05


def test_track_searches_the_route_without_targets():
    route = np.column_stack([np.linspace(0, 100, 101), np.zeros(101)])
    path = drive(Track(LIMITS, 8.0, route), pose(0, 0, 0), steps=50)
    assert path[-1, 0] > 25


@pytest.mark.parametrize("text", ["", "1,2,3", "a,b", "1;2"])
def test_bad_waypoints_say_how_to_write_them(text):
    with pytest.raises(ValueError, match="X,Y;X,Y"):
        parse_waypoints(text)
