"""The body fit's compiled drawing (perception/slam/zbuffer.py) gives the same numbers, to the bit,
as its numpy and OpenCV formulation written out here: the z-buffer, the one-cell holes closed by
OpenCV's morphology (the grid's border included), the cells of a fit step and the outline's
mismatched cells, on random drawings of random grids."""

import os
import subprocess
import sys

import cv2
import numpy as np
import pytest

from perception.slam import zbuffer

K3 = np.ones((3, 3), np.uint8)
FX, FY, CX, CY = 380.0, 381.5, 319.5, 239.5


def reference(Pc, x0, y0, g, hc, wc, far_first, covered):
    """The numpy / OpenCV drawing the compiled one replaced (bodies._Scene.render_cam, session 35)."""
    z = Pc[:, 2]
    if far_first and len(z) and z[-1] > 0.1:
        u = FX * Pc[:, 0] / z + CX
        v = FY * Pc[:, 1] / z + CY
    else:
        zs = np.where(z > 1e-6, z, np.nan)
        u = FX * Pc[:, 0] / zs + CX
        v = FY * Pc[:, 1] / zs + CY
        ok = np.isfinite(u) & (z > 0.1)
        u, v, z = u[ok], v[ok], z[ok]
    ci = np.floor((u - x0 + 0.5) / g).astype(np.int64)
    ri = np.floor((v - y0 + 0.5) / g).astype(np.int64)
    inside = (ci >= 0) & (ci < wc) & (ri >= 0) & (ri < hc)
    Z = np.full(hc * wc, np.inf)
    idx, zi = ri[inside] * wc + ci[inside], z[inside]
    if far_first:
        Z[idx] = zi
    else:
        o = np.argsort(zi)[::-1]
        Z[idx[o]] = zi[o]
    Z = Z.reshape(hc, wc)
    C = np.isfinite(Z)
    closed = cv2.morphologyEx(C.view(np.uint8), cv2.MORPH_CLOSE, K3).view(bool)
    if covered:
        return closed | C
    holes = closed & ~C
    if holes.any():
        filled = cv2.erode(np.where(C, Z, 1e6).astype(np.float32), K3)
        Z[holes] = filled[holes]
    return Z


def _drawing(rng, hc, wc, g, x0, y0, n):
    """Points whose pixels fall in and round the grid (some beyond it, some behind the camera or
    nearly at it), in clumps so that cells are shared and one-cell holes are left."""
    centres = rng.uniform([x0 - 2 * g, y0 - 2 * g], [x0 + (wc + 2) * g, y0 + (hc + 2) * g], (6, 2))
    uv = centres[rng.integers(0, 6, n)] + rng.normal(0, 4 * g, (n, 2))
    z = rng.uniform(5.0, 60.0, n)
    z[rng.random(n) < 0.05] = rng.choice([-3.0, 0.0, 0.05, 0.1])  # behind, at the camera, too near
    P = np.column_stack([(uv[:, 0] - CX) * z / FX, (uv[:, 1] - CY) * z / FY, z])
    return P[rng.random(n) < 0.8]  # gaps


@pytest.mark.parametrize("seed", range(40))
def test_the_compiled_drawing_is_the_numpy_and_opencv_one(seed):
    rng = np.random.default_rng(seed)
    hc, wc, g = int(rng.integers(1, 40)), int(rng.integers(1, 40)), int(rng.integers(1, 6))
    x0, y0 = int(rng.integers(-50, 500)), int(rng.integers(-50, 400))
    P = _drawing(rng, hc, wc, g, x0, y0, int(rng.integers(0, 3000)))
    shift = rng.normal(0, 0.3, 3)
    grid = (FX, FY, CX, CY, x0, y0, g, hc, wc)
    for far_first in (False, True):
        Pc = P[np.argsort(-P[:, 2], kind="stable")] if far_first else P
        Z = zbuffer.render(Pc, np.zeros(3), *grid, far_first)
        ref = reference(Pc, x0, y0, g, hc, wc, far_first, False)
        assert Z.dtype == ref.dtype
        np.testing.assert_array_equal(Z, ref)
        np.testing.assert_array_equal(
            zbuffer.covered(Pc, np.zeros(3), *grid, far_first), reference(Pc, x0, y0, g, hc, wc, far_first, True)
        )
        # a shift handed over is the same as adding it to the points first
        np.testing.assert_array_equal(
            zbuffer.render(Pc, shift, *grid, far_first), reference(Pc + shift, x0, y0, g, hc, wc, far_first, False)
        )


def test_a_grid_drawn_full_to_its_border_stays_closed_there():
    """OpenCV's closing leaves the cells outside the grid out: a drawing that fills the grid but
    for holes on its rim and corners closes them (they have no outside neighbour that is empty)."""
    hc, wc, g = 6, 7, 2
    rows, cols = np.mgrid[0:hc, 0:wc]
    keep = ~(((rows == 0) & (cols == 3)) | ((rows == 5) & (cols == 6)) | ((rows == 2) & (cols == 0)))
    u, v = cols * g + g / 2 - 0.5, rows * g + g / 2 - 0.5
    z = 10.0 + rows + 0.1 * cols
    P = np.stack([(u - CX) * z / FX, (v - CY) * z / FY, z], -1)[keep]
    Z = zbuffer.render(P, np.zeros(3), FX, FY, CX, CY, 0, 0, g, hc, wc, False)
    np.testing.assert_array_equal(Z, reference(P, 0, 0, g, hc, wc, False, False))
    assert np.isfinite(Z).all()
    assert Z[5, 6] == np.float32(min(z[4, 5], z[4, 6], z[5, 5]))  # the nearest neighbour, as float32


@pytest.mark.parametrize("seed", range(6))
def test_a_fit_steps_cells_and_the_outlines_mismatches_are_numpys(seed):
    rng = np.random.default_rng(100 + seed)
    hc, wc = int(rng.integers(2, 30)), int(rng.integers(2, 30))
    Z = np.where(rng.random((hc, wc)) < 0.4, rng.uniform(5, 40, (hc, wc)), np.inf)
    swept = rng.random((hc, wc)) < 0.2
    M = rng.random((hc, wc)) < 0.5
    Mz = M & (rng.random((hc, wc)) < 0.8)
    Db = np.where(rng.random((hc, wc)) < 0.3, -1.0, rng.uniform(3, 60, (hc, wc))).astype(np.float32)
    carvable = ~M & (Db >= 0)
    for env in (swept, np.zeros((0, 0), bool)):
        C = np.isfinite(Z)
        E = C | swept if env.size else C
        src, on, unc, free, both, touched, box = zbuffer.classify(Z, env, M, Mz, carvable, Db, 0.3)
        np.testing.assert_array_equal(src, np.where(E, 0, 255).astype(np.uint8))
        np.testing.assert_array_equal(on, np.flatnonzero(E))
        np.testing.assert_array_equal(unc, np.flatnonzero(M & ~E))
        np.testing.assert_array_equal(free, np.flatnonzero(C & carvable & (Db > Z + 0.3)))
        np.testing.assert_array_equal(both, np.flatnonzero(Mz & C))
        assert touched == bool((M & C).any())
        rows, cols = np.nonzero(E | M)
        assert box == (rows.min(), rows.max() + 1, cols.min(), cols.max() + 1)
    C = np.isfinite(Z)
    bad = int((M & ~C).sum() + (C & carvable & (Db > Z + 0.3)).sum())
    assert zbuffer.mismatched(Z, M, carvable, Db, 0.3) == bad


@pytest.mark.parametrize("seed", range(4))
def test_the_nearest_envelope_cell_found_in_the_box_is_the_whole_grids(seed):
    """bodies._nearest_cells on the box of the envelope's and the uncovered cells gives the same
    cells as OpenCV's distance transform of the whole grid (whose chamfer paths keep in the box)."""
    from perception.slam.bodies import _nearest_cells

    rng = np.random.default_rng(200 + seed)
    checked = 0
    for _ in range(300):
        hc, wc = (int(x) for x in rng.integers(3, 50, 2))
        yy, xx = np.mgrid[0:hc, 0:wc]
        blobs = []
        for _ in range(2):
            g = np.zeros((hc, wc), bool)
            for _ in range(int(rng.integers(1, 4))):
                cy, cx = rng.uniform(0, hc), rng.uniform(0, wc)
                ry, rx = rng.uniform(1, hc / 2 + 1), rng.uniform(1, wc / 2 + 1)
                g |= ((yy - cy) / ry) ** 2 + ((xx - cx) / rx) ** 2 < 1
            blobs.append(g)
        E, M = blobs[0] & (rng.random((hc, wc)) < 0.9), blobs[1]
        Z = np.where(E, 10.0, np.inf)
        none = np.zeros((0, 0), bool)
        src, on, unc, _, _, _, box = zbuffer.classify(Z, none, M, M, ~M, np.zeros((hc, wc), np.float32), 0.3)
        if not len(on) or not len(unc):
            continue
        checked += 1
        for a, b in zip(_nearest_cells(src, on, unc, box), _nearest_cells(src, on, unc), strict=True):
            np.testing.assert_array_equal(a, b)
    assert checked > 200


def _step_reference(unc, ny, nx, free, toM_y, toM_x, both, Dm, Z, wc, m_per_cell, huber_m, outlier_m):
    """The numpy form of a fit step's means (bodies._fit_at, session 35)."""

    def huber(r, k):
        a = np.abs(r)
        return np.where(a <= k, 1.0, k / np.maximum(a, 1e-12))

    r = (
        np.column_stack(
            [np.concatenate([unc % wc - nx, -toM_x[free]]), np.concatenate([unc // wc - ny, -toM_y[free]])]
        ).astype(float)
        * m_per_cell
    )
    dxy = np.zeros(2)
    if len(r):
        rn = np.linalg.norm(r, axis=1)
        w = huber(rn, huber_m) * (rn < outlier_m)
        dxy = (w[:, None] * r).sum(0) / max(w.sum(), 1e-9)
    dz = ms = 0.0
    if len(both):
        rd = (Dm - Z)[both]
        w = huber(rd - np.median(rd), 0.5)
        dz = float((w * rd).sum() / w.sum())
        ms = float(np.mean(rd**2))
    return dxy[0], dxy[1], len(r), dz, ms


@pytest.mark.parametrize("seed", range(8))
def test_a_fit_steps_robust_means_are_numpys(seed):
    rng = np.random.default_rng(300 + seed)
    hc, wc = (int(x) for x in rng.integers(2, 60, 2))
    n = hc * wc
    cells = rng.permutation(n)
    unc = np.sort(cells[: int(rng.integers(0, n // 3 + 1))])
    free = np.sort(cells[n // 3 : n // 3 + int(rng.integers(0, n // 3 + 1))])
    ny, nx = rng.integers(0, hc, len(unc)), rng.integers(0, wc, len(unc))
    toM_y, toM_x = rng.integers(-9, 10, n), rng.integers(-9, 10, n)
    both = np.sort(rng.choice(n, int(rng.integers(0, n)), replace=False))
    Dm, Z = rng.uniform(5, 50, n), rng.uniform(5, 50, n)
    args = (unc, ny, nx, free, toM_y, toM_x, both, Dm, Z, wc, float(rng.uniform(0.05, 0.4)), 0.3, 1.5)
    assert zbuffer.step_residuals(*args) == _step_reference(*args)


def test_the_compiled_kernels_load_from_their_cache_in_a_new_process(tmp_path):
    """numba caches the compiled kernels on disk; a second process loads them (a cached recursive
    kernel once crashed there): both processes give the same numbers."""
    code = (
        "import numpy as np; from perception.slam import zbuffer; from perception.numeric import pairwise_sum;"
        "a = np.arange(1000.0);"
        "i = np.arange(500); print(pairwise_sum(a, 0, 1000), zbuffer.step_residuals("
        "i[:0], i[:0], i[:0], i[:0], i, i, i, a, a[::-1].copy(), 10, 0.1, 0.3, 1.5))"
    )
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path)}
    runs = [subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env) for _ in range(2)]
    for r in runs:
        assert r.returncode == 0, r.stderr
    assert runs[0].stdout == runs[1].stdout
    assert any(tmp_path.rglob("*.nbi"))  # the second process had a cache to load
