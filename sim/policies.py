"""Driving policies for the closed loop (`bfm run`): they steer ``bfm/Recon-v0`` from what the
agent *estimates*, never from ground truth.

Every policy maps (T_map_body, targets) to the environment's normalised action [speed, yaw rate
(, climb rate)] (fractions of ``env.action_limits``). T_map_body is the agent's estimated pose in
the scenario's map frame (the runner anchors SLAM's trajectory at the launch pose, the one fix an
operator has); targets are SLAM's tracks in the same frame ({"id", "class_id", "position",
"velocity", "moving"}). Policies are plain Python: a new one subclasses :class:`Policy` and is
added to ``POLICIES``.

- ``patrol``: follows the scenario's planned route (the path its scripted agent drives) by pure
  pursuit at the scenario's speed.
- ``waypoints``: visits the given map points (x, y) in order by pure pursuit, then stops.
- ``track``: keeps the nearest target it has detected in view at a stand-off distance (turns
  towards it, closes in or backs off); with no target in sight it patrols the route to search.
"""

from __future__ import annotations

import numpy as np


def heading(T_map_body: np.ndarray) -> float:
    """Yaw of the body's forward (x) axis in the map's ground plane (rad)."""
    return float(np.arctan2(T_map_body[1, 0], T_map_body[0, 0]))


def wrap(a: float) -> float:
    return float((a + np.pi) % (2 * np.pi) - np.pi)


class Policy:
    name = "policy"

    def __init__(self, limits: np.ndarray, cruise_mps: float, route_xy: np.ndarray | None = None):
        self.limits = np.asarray(limits, float)  # max speed (m/s), max yaw rate (rad/s)(, max climb)
        self.cruise = float(min(cruise_mps, self.limits[0]))
        self.route = None if route_xy is None else np.asarray(route_xy, float).reshape(-1, 2)

    def act(self, T_map_body: np.ndarray, targets: list[dict]) -> np.ndarray:  # pragma: no cover
        raise NotImplementedError

    def command(self, speed_mps: float, yaw_rate: float) -> np.ndarray:
        """Normalised action from physical commands (clipped to the limits)."""
        a = [np.clip(speed_mps / self.limits[0], 0.0, 1.0), np.clip(yaw_rate / self.limits[1], -1.0, 1.0)]
        if len(self.limits) > 2:
            a.append(0.0)  # hold altitude
        return np.array(a, np.float32)

    def steer_to(self, T_map_body: np.ndarray, goal_xy, speed_mps: float, gain: float = 1.5) -> np.ndarray:
        """Turn towards a map point: yaw rate proportional to the bearing error; slow down in
        sharp turns (a ground vehicle cannot turn on the spot at speed)."""
        p = T_map_body[:2, 3]
        err = wrap(float(np.arctan2(goal_xy[1] - p[1], goal_xy[0] - p[0])) - heading(T_map_body))
        slow = max(0.25, float(np.cos(min(abs(err), np.pi / 2))))
        return self.command(speed_mps * slow, gain * err)


class Patrol(Policy):
    """Pure pursuit along the planned route with a look-ahead distance."""

    name = "patrol"

    def __init__(self, limits, cruise_mps, route_xy, lookahead_m: float = 12.0):
        super().__init__(limits, cruise_mps, route_xy)
        if self.route is None or len(self.route) < 2:
            raise ValueError("patrol needs the planned route (at least two points)")
        self.lookahead = lookahead_m
        self.i = 0  # route progress: never goes back

    def goal(self, p: np.ndarray) -> np.ndarray | None:
        r = self.route
        win = slice(self.i, min(len(r), self.i + 200))
        self.i += int(np.argmin(np.linalg.norm(r[win] - p, axis=1)))
        ahead = np.nonzero(np.linalg.norm(r[self.i :] - p, axis=1) >= self.lookahead)[0]
        return r[self.i + ahead[0]] if len(ahead) else None

    def act(self, T_map_body, targets):
        g = self.goal(T_map_body[:2, 3])
        if g is None:  # the end of the route
            return self.command(0.0, 0.0)
        return self.steer_to(T_map_body, g, self.cruise)


class Waypoints(Policy):
    """Visits map points in order; a point counts as reached within ``reach_m``."""

    name = "waypoints"

    def __init__(self, limits, cruise_mps, waypoints, reach_m: float = 4.0):
        super().__init__(limits, cruise_mps)
        self.points = np.asarray(waypoints, float).reshape(-1, 2)
        if len(self.points) == 0:
            raise ValueError("waypoints needs at least one point: --waypoints X,Y[;X,Y...] in map metres")
        self.reach = reach_m
        self.i = 0

    def act(self, T_map_body, targets):
        p = T_map_body[:2, 3]
        while self.i < len(self.points) and np.linalg.norm(self.points[self.i] - p) < self.reach:
            self.i += 1
        if self.i >= len(self.points):
            return self.command(0.0, 0.0)
        d = float(np.linalg.norm(self.points[self.i] - p))
        return self.steer_to(T_map_body, self.points[self.i], min(self.cruise, 0.5 * d + 1.0))


class Track(Policy):
    """Keeps the nearest detected target in view at ``standoff_m``; searches along the route."""

    name = "track"

    def __init__(self, limits, cruise_mps, route_xy, standoff_m: float = 30.0, memory_frames: int = 10):
        super().__init__(limits, cruise_mps, route_xy)
        self.standoff = standoff_m
        self.search = Patrol(limits, cruise_mps, route_xy) if self.route is not None and len(self.route) > 1 else None
        self.memory = memory_frames
        self.target: int | None = None
        self.unseen = 0
        self.last: dict | None = None

    def act(self, T_map_body, targets):
        p = T_map_body[:3, 3]
        seen = {t["id"]: t for t in targets}
        if self.target in seen:
            self.last, self.unseen = seen[self.target], 0
        elif targets:  # the nearest detected target
            t = min(targets, key=lambda t: float(np.linalg.norm(np.subtract(t["position"], p))))
            self.target, self.last, self.unseen = t["id"], t, 0
        else:
            self.unseen += 1
        if self.last is None or self.unseen > self.memory:
            self.target = self.last = None
            return self.search.act(T_map_body, targets) if self.search else self.command(0.0, 0.5)
        q = np.asarray(self.last["position"], float)
        d = float(np.linalg.norm(q[:2] - p[:2]))
        speed = float(np.clip(0.5 * (d - self.standoff), 0.0, self.cruise))
        return self.steer_to(T_map_body, q[:2], speed, gain=2.0)


POLICIES = {p.name: p for p in (Patrol, Waypoints, Track)}


def parse_waypoints(text: str) -> np.ndarray:
    """ "x,y;x,y;..." (map metres) -> (N, 2)."""
    try:
        pts = [[float(v) for v in item.split(",")] for item in text.replace(" ", "").split(";") if item]
    except ValueError:
        pts = None
    if not pts or any(len(p) != 2 for p in pts):
        raise ValueError(f"--waypoints {text!r}: write map points as X,Y;X,Y;... in metres, e.g. 0,0;40,10")
    return np.array(pts, float)
