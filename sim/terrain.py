"""Terrain: a smooth analytic height field h(x, y) with its gradient, sampled into MuJoCo's hfield.

Vehicles are posed on the analytic surface (so poses, velocities and the IMU are smooth); the
rendered hfield samples the same function on a grid of ``cell_m`` spacing, so a vehicle sits on
the drawn ground to within the grid's interpolation error (centimetres for these hills).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Terrain:
    """h(x, y) = sum of Gaussian hills and valleys plus long sinusoidal swells (metres)."""

    centre: np.ndarray  # (2,) world xy of the terrain centre
    size_m: float
    hills: np.ndarray  # (K, 4): cx, cy, sigma, amplitude
    swells: np.ndarray  # (S, 4): kx, ky, phase, amplitude
    cell_m: float = 4.0

    @staticmethod
    def random(rng: np.random.Generator, centre, size_m: float, relief_m: float, cell_m: float = 4.0) -> Terrain:
        k = max(4, int(size_m / 25))
        half = size_m / 2
        hills = np.column_stack(
            [
                rng.uniform(-half, half, k) + centre[0],
                rng.uniform(-half, half, k) + centre[1],
                rng.uniform(18.0, 70.0, k),
                rng.uniform(-0.5, 1.0, k) * relief_m,
            ]
        )
        s = 3
        ang = rng.uniform(0, np.pi, s)
        wl = rng.uniform(60.0, 180.0, s)
        swells = np.column_stack(
            [
                np.cos(ang) * 2 * np.pi / wl,
                np.sin(ang) * 2 * np.pi / wl,
                rng.uniform(0, 2 * np.pi, s),
                rng.uniform(0.05, 0.15, s) * relief_m,
            ]
        )
        return Terrain(np.asarray(centre, float), float(size_m), hills, swells, cell_m)

    def height(self, x, y) -> np.ndarray:
        return self.height_grad(x, y)[0]

    def height_grad(self, x, y) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(h, dh/dx, dh/dy) at points x, y (any matching shapes)."""
        x = np.asarray(x, float)
        y = np.asarray(y, float)
        h = np.zeros(np.broadcast(x, y).shape)
        hx = np.zeros_like(h)
        hy = np.zeros_like(h)
        for cx, cy, sg, a in self.hills:
            dx, dy = x - cx, y - cy
            e = a * np.exp(-(dx * dx + dy * dy) / (2 * sg * sg))
            h += e
            hx -= e * dx / (sg * sg)
            hy -= e * dy / (sg * sg)
        for kx, ky, ph, a in self.swells:
            arg = kx * x + ky * y + ph
            h += a * np.sin(arg)
            c = a * np.cos(arg)
            hx += c * kx
            hy += c * ky
        return h, hx, hy

    def normal(self, x, y) -> np.ndarray:
        _, hx, hy = self.height_grad(x, y)
        n = np.stack([-hx, -hy, np.ones_like(hx)], -1)
        return n / np.linalg.norm(n, axis=-1, keepdims=True)

    @property
    def grid_n(self) -> int:
        return int(np.ceil(self.size_m / self.cell_m)) + 1

    def grid(self) -> tuple[np.ndarray, float, float]:
        """(heights (n, n) with row index along y and column along x, h_min, h_max)."""
        n = self.grid_n
        half = self.size_m / 2
        xs = np.linspace(-half, half, n) + self.centre[0]
        ys = np.linspace(-half, half, n) + self.centre[1]
        X, Y = np.meshgrid(xs, ys)
        H = self.height(X, Y)
        return H, float(H.min()), float(H.max())

    def contains(self, x, y, margin: float = 0.0) -> np.ndarray:
        half = self.size_m / 2 - margin
        return (np.abs(np.asarray(x) - self.centre[0]) <= half) & (np.abs(np.asarray(y) - self.centre[1]) <= half)
