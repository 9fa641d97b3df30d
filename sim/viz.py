"""Pictures of sequence data for people: flow colour wheel, depth colours, instance overlays."""

from __future__ import annotations

import cv2
import numpy as np


def _colorwheel() -> np.ndarray:
    """The Middlebury colour wheel (Baker et al.): 55 hues from red through yellow, green, cyan,
    blue and magenta back to red, as float RGB 0-255."""
    segs = [
        (15, (255, 0, 0), (255, 255, 0)),
        (6, (255, 255, 0), (0, 255, 0)),
        (4, (0, 255, 0), (0, 255, 255)),
        (11, (0, 255, 255), (0, 0, 255)),
        (13, (0, 0, 255), (255, 0, 255)),
        (6, (255, 0, 255), (255, 0, 0)),
    ]
    rows = []
    for n, a, b in segs:
        f = np.arange(n)[:, None] / n
        rows.append(np.asarray(a, float) * (1 - f) + np.asarray(b, float) * f)
    return np.concatenate(rows)


WHEEL = _colorwheel()


def flow_to_rgb(flow_uv: np.ndarray, max_mag: float | None = None, valid: np.ndarray | None = None) -> np.ndarray:
    """uint8 RGB (H, W, 3) of a flow field: hue = direction (red = right, yellow-green = down),
    saturation = speed relative to ``max_mag`` (default: the 99th percentile)."""
    u, v = flow_uv[..., 0].astype(float), flow_uv[..., 1].astype(float)
    mag = np.hypot(u, v)
    if max_mag is None:
        sel = mag[valid] if valid is not None and valid.any() else mag
        max_mag = float(np.percentile(sel, 99)) if sel.size else 1.0
    max_mag = max(max_mag, 1e-6)
    ang = np.arctan2(-v, -u) / np.pi  # -1..1
    k = (ang + 1) / 2 * (len(WHEEL) - 1)
    k0 = np.floor(k).astype(int)
    k1 = (k0 + 1) % len(WHEEL)
    f = (k - k0)[..., None]
    col = (1 - f) * WHEEL[k0] + f * WHEEL[k1]
    r = np.clip(mag / max_mag, 0, 1)[..., None]
    out = 255 - r * (255 - col)
    if valid is not None:
        out[~valid] = out[~valid] * 0.35
    return out.astype(np.uint8)


def depth_to_rgb(depth_m: np.ndarray, max_m: float = 150.0) -> np.ndarray:
    """Turbo-coloured inverse depth (near = red), black where depth is 0 (no surface)."""
    d = depth_m.astype(float)
    inv = np.where(d > 0, np.clip(2.0 / np.maximum(d, 1e-3), 0, 1), 0)
    inv = np.where(d > 0, np.clip(np.log1p(inv * 50) / np.log1p(50), 0.02, 1), 0)
    img = cv2.applyColorMap((inv * 255).astype(np.uint8), cv2.COLORMAP_TURBO)[..., ::-1].copy()
    img[d <= 0] = 0
    return img


def instance_colors(n: int = 256) -> np.ndarray:
    rng = np.random.default_rng(3)
    c = rng.integers(40, 256, (n, 3)).astype(np.uint8)
    c[0] = 0
    return c


def overlay_instances(rgb: np.ndarray, instance: np.ndarray, alpha: float = 0.55) -> np.ndarray:
    """The image with each instance tinted in its own colour and outlined."""
    cols = instance_colors(int(instance.max()) + 1 if instance.size else 1)
    tint = cols[instance]
    m = (instance > 0)[..., None]
    out = np.where(m, (1 - alpha) * rgb + alpha * tint, rgb).astype(np.uint8)
    edges = (
        cv2.morphologyEx(
            (instance > 0).astype(np.uint8) * 0 + instance.astype(np.uint16),
            cv2.MORPH_GRADIENT,
            np.ones((3, 3), np.uint8),
        )
        > 0
    )
    out[edges] = (255, 255, 255)
    return out


def label(img: np.ndarray, text: str) -> np.ndarray:
    out = img.copy()
    cv2.putText(out, text, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(out, text, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    return out
