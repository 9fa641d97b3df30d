"""Procedural, tileable textures: camouflage patterns, plain paints, ground and clutter.

All textures are uint8 RGB (H, W, 3) arrays made from a seeded generator; they tile without
seams (noise is filtered in the Fourier domain, which wraps). Same arguments, same pixels.
"""

from __future__ import annotations

import numpy as np

#: camouflage palettes (RGB 0-255), darkest last; chosen to resemble the matching ground
CAMO_PALETTES = {
    "woodland": [(86, 98, 58), (112, 104, 66), (58, 66, 40), (34, 32, 26)],
    "desert": [(196, 170, 122), (166, 136, 96), (140, 110, 76), (104, 84, 62)],
    "urban": [(150, 150, 146), (118, 118, 116), (84, 86, 86), (44, 46, 48)],
}
PLAIN_PAINTS = {
    "olive": (92, 96, 60),
    "sand": (178, 160, 118),
    "grey": (120, 124, 124),
    "dark_green": (54, 66, 46),
}
GROUND_PALETTES = {
    "woodland": [(88, 104, 56), (104, 96, 62), (70, 84, 44), (120, 112, 80)],
    "desert": [(200, 176, 134), (184, 158, 116), (170, 146, 106), (212, 192, 152)],
    "urban": [(128, 124, 116), (110, 106, 100), (140, 134, 124), (96, 92, 88)],
}


def smooth_noise(rng: np.random.Generator, size: int, scale_px: float) -> np.ndarray:
    """Tileable Gaussian-filtered white noise, zero mean, unit std, (size, size) float."""
    white = rng.standard_normal((size, size))
    f = np.fft.fftfreq(size)
    fx, fy = np.meshgrid(f, f)
    filt = np.exp(-2 * (np.pi * scale_px) ** 2 * (fx**2 + fy**2))
    out = np.real(np.fft.ifft2(np.fft.fft2(white) * filt))
    return (out - out.mean()) / (out.std() + 1e-12)


def camouflage(kind: str, seed: int, size: int = 256) -> np.ndarray:
    """Blotch camouflage of a palette in CAMO_PALETTES: layered thresholded noise."""
    if kind not in CAMO_PALETTES:
        raise KeyError(f"unknown camouflage '{kind}'; choose one of {', '.join(CAMO_PALETTES)}")
    rng = np.random.default_rng([seed, 7])
    pal = np.array(CAMO_PALETTES[kind], dtype=float)
    img = np.empty((size, size, 3))
    img[:] = pal[0]
    for i, thr in zip(range(1, len(pal)), (0.2, 0.5, 0.9), strict=True):
        blob = smooth_noise(rng, size, size / 28 if kind != "urban" else size / 40)
        if kind == "urban":  # angular 'digital' look: quantise the blobs to blocks
            b = size // 32
            blob = np.kron(blob[::b, ::b], np.ones((b, b)))[:size, :size]
        img[blob > thr] = pal[i]
    grain = smooth_noise(rng, size, 1.0)[..., None] * 6
    return np.clip(img + grain, 0, 255).astype(np.uint8)


def plain(paint: str, seed: int, size: int = 64) -> np.ndarray:
    """A plain paint with slight grime, so surfaces are not perfectly flat in the image."""
    rng = np.random.default_rng([seed, 11])
    base = np.array(PLAIN_PAINTS[paint], dtype=float)
    shade = smooth_noise(rng, size, size / 8)[..., None] * 8 + smooth_noise(rng, size, 1.0)[..., None] * 4
    return np.clip(base + shade, 0, 255).astype(np.uint8)


def ground(kind: str, seed: int, size: int = 512) -> np.ndarray:
    """Tileable ground texture with structure at several scales (grass / sand / rubble)."""
    rng = np.random.default_rng([seed, 13])
    pal = np.array(GROUND_PALETTES[kind], dtype=float)
    a = smooth_noise(rng, size, size / 10)
    b = smooth_noise(rng, size, size / 40)
    w0 = 1 / (1 + np.exp(-2.5 * a))
    w1 = 1 / (1 + np.exp(-3.0 * b))
    img = (pal[0] * (1 - w0)[..., None] + pal[1] * w0[..., None]) * (1 - 0.35 * w1[..., None]) + pal[2] * (
        0.35 * w1[..., None]
    )
    speck = smooth_noise(rng, size, 0.7)
    img[speck > 1.6] = pal[3]
    img += (smooth_noise(rng, size, 1.2) * 14)[..., None] + (smooth_noise(rng, size, 3.0) * 10)[..., None]
    return np.clip(img, 0, 255).astype(np.uint8)


def speckle(base_rgb, seed: int, size: int = 128, amount: float = 22.0) -> np.ndarray:
    """Base colour with multi-scale noise: rock, bark, foliage, concrete."""
    rng = np.random.default_rng([seed, 17])
    n = smooth_noise(rng, size, size / 16) * 0.6 + smooth_noise(rng, size, 1.5) * 0.4
    return np.clip(np.asarray(base_rgb, float) + (n * amount)[..., None], 0, 255).astype(np.uint8)


def png_bytes(img: np.ndarray) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".png", np.ascontiguousarray(img[..., ::-1]))
    if not ok:
        raise OSError("could not encode texture")
    return buf.tobytes()
