"""The body fit's inner loop compiled (numba): points in the camera frame drawn into a small grid
of cells by z-buffer, one-cell holes closed (bodies._Scene.render_cam), the outline's mismatched
cells of such a drawing counted (bodies.shape_cost), and a fit step's cells and robust means
(bodies._fit_at: ``classify``, ``step_residuals``).

A fit renders its template a few hundred times a frame; in numpy most of a drawing's time went
to the dozen passes over a grid of ~8,000 cells. Here it is one pass over the points and two
over the cells, and the results are the same numbers: the same floating-point operations in the
same order (IEEE, no fast-math; numpy's sums as perception.numeric adds them), the same z-buffer
rule and OpenCV's morphology at the border (cells outside the grid neither dilate nor erode).
tests/unit/test_zbuffer.py checks them against the numpy and OpenCV formulation on random
drawings, borders included.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from perception.numeric import huber_weight, pairwise_sum


@njit(cache=True, nogil=True, error_model="numpy")
def _draw(Pc, shift, fx, fy, cx, cy, x0, y0, g, hc, wc, far_first):
    """The z-buffer of the points Pc + shift (camera frame, m) on the (hc, wc) grid whose cell
    (0, 0) starts at pixel (x0, y0) and is g px wide: the nearest depth per cell, inf where none,
    and the rows and columns it drew in (first, last + 1; empty: 0, 0). far_first: the points
    come in order of falling depth, and when the last (nearest) is in front of the camera all
    are drawn as they come, each cell keeping its last write; otherwise only the points more
    than 0.1 m in front are, each cell keeping its nearest."""
    n = Pc.shape[0]
    Z = np.full((hc, wc), np.inf)
    r0, r1, c0, c1 = hc, -1, wc, -1
    sx, sy, sz = shift[0], shift[1], shift[2]
    in_order = n > 0 and far_first and Pc[n - 1, 2] + sz > 0.1
    fx0, fy0, gf = float(x0), float(y0), float(g)
    for i in range(n):
        z = Pc[i, 2] + sz
        if in_order:
            u = fx * (Pc[i, 0] + sx) / z + cx
            v = fy * (Pc[i, 1] + sy) / z + cy
        else:
            if not z > 0.1:
                continue
            u = fx * (Pc[i, 0] + sx) / z + cx
            v = fy * (Pc[i, 1] + sy) / z + cy
            if not (math.isfinite(u) and math.isfinite(v)):
                continue
        c = math.floor((u - fx0 + 0.5) / gf)
        r = math.floor((v - fy0 + 0.5) / gf)
        if not (c >= 0.0 and c < wc and r >= 0.0 and r < hc):
            continue
        ri, ci = int(r), int(c)
        if far_first or z < Z[ri, ci]:
            Z[ri, ci] = z
        r0, r1, c0, c1 = min(r0, ri), max(r1, ri), min(c0, ci), max(c1, ci)
    if r1 < 0:
        return Z, 0, 0, 0, 0
    return Z, r0, r1 + 1, c0, c1 + 1


@njit(cache=True, nogil=True, error_model="numpy")
def _closed(C, r0, r1, c0, c1):
    """C closed by a 3x3 square (dilation, then erosion), cells outside the grid ignored; C is
    empty outside rows r0:r1, columns c0:c1."""
    hc, wc = C.shape
    out = np.zeros((hc, wc), np.bool_)
    if r1 <= r0:
        return out
    # the dilation reaches one cell beyond the drawn box (B). It is worked out on B grown by two
    # cells: there, cells outside the grid are True (the erosion ignores them), cells beyond B
    # inside it False (nothing dilated reaches them). The square is separable: rows, then columns.
    R0, C0 = r0 - 2, c0 - 2
    h, w = r1 - r0 + 4, c1 - c0 + 4
    A = np.zeros((h, w), np.bool_)
    for r in range(2, h - 2):
        for c in range(1, w - 1):
            gc, a = C0 + c, False
            for cc in range(max(gc - 1, 0), min(gc + 2, wc)):
                a = a or C[R0 + r, cc]
            A[r, c] = a
    D = np.zeros((h, w), np.bool_)
    for r in range(h):
        for c in range(w):
            gr, gc = R0 + r, C0 + c
            if gr < 0 or gr >= hc or gc < 0 or gc >= wc:
                D[r, c] = True
            elif 1 <= r < h - 1:
                D[r, c] = A[r - 1, c] or A[r, c] or A[r + 1, c]
    E = np.zeros((h, w), np.bool_)
    for r in range(h):
        for c in range(1, w - 1):
            E[r, c] = D[r, c - 1] and D[r, c] and D[r, c + 1]
    for r in range(max(r0 - 1, 0), min(r1 + 1, hc)):
        for c in range(max(c0 - 1, 0), min(c1 + 1, wc)):
            lr, lc = r - R0, c - C0
            out[r, c] = E[lr - 1, lc] and E[lr, lc] and E[lr + 1, lc]
    return out


@njit(cache=True, nogil=True, error_model="numpy")
def render(Pc, shift, fx, fy, cx, cy, x0, y0, g, hc, wc, far_first):
    """_draw's grid with its one-cell holes (closed, not drawn) given the nearest depth round them
    (as float32, OpenCV's erosion of the grid with 1e6 where nothing was drawn)."""
    Z, r0, r1, c0, c1 = _draw(Pc, shift, fx, fy, cx, cy, x0, y0, g, hc, wc, far_first)
    C = np.isfinite(Z)
    closed = _closed(C, r0, r1, c0, c1)
    # what closes lies within the drawn box grown by a cell
    for r in range(max(r0 - 1, 0), min(r1 + 1, hc)):
        for c in range(max(c0 - 1, 0), min(c1 + 1, wc)):
            if closed[r, c] and not C[r, c]:
                m = np.float32(1e6)
                for rr in range(max(r - 1, 0), min(r + 2, hc)):
                    for cc in range(max(c - 1, 0), min(c + 2, wc)):
                        if C[rr, cc]:
                            m = min(m, np.float32(Z[rr, cc]))
                Z[r, c] = m
    return Z


@njit(cache=True, nogil=True, error_model="numpy")
def covered(Pc, shift, fx, fy, cx, cy, x0, y0, g, hc, wc, far_first):
    """The cells _draw covers, its one-cell holes closed."""
    Z, r0, r1, c0, c1 = _draw(Pc, shift, fx, fy, cx, cy, x0, y0, g, hc, wc, far_first)
    return _closed(np.isfinite(Z), r0, r1, c0, c1)


@njit(cache=True, nogil=True, error_model="numpy")
def mismatched(Z, M, carvable, Db, margin):
    """The outline's mismatched cells of a drawing Z: target cells (M) it leaves uncovered, and
    covered cells where the camera sees more than ``margin`` m past it (carvable, Db)."""
    bad = 0
    hc, wc = Z.shape
    for r in range(hc):
        for c in range(wc):
            if math.isfinite(Z[r, c]):
                if carvable[r, c] and Db[r, c] > Z[r, c] + margin:
                    bad += 1
            elif M[r, c]:
                bad += 1
    return bad


@njit(cache=True, nogil=True, error_model="numpy")
def classify(Z, swept, M, Mz, carvable, Db, margin):
    """The cells of one fit step on a drawing Z (bodies._fit_at), each kind's flat indices in
    row-major order (as numpy's boolean indexing gives them): the envelope E (Z finite, or the
    ``swept`` grid; an empty swept array: none) as OpenCV's distance-transform input (0 on E,
    255 elsewhere) and its cells; target cells (M) E leaves uncovered; drawn cells where the
    camera sees more than ``margin`` m past the body (carvable, Db: free space); drawn target
    cells with a depth (Mz); whether any target cell is drawn; and the box (rows r0:r1, columns
    c0:c1) of the envelope's and the uncovered cells, where their nearest envelope cells lie."""
    hc, wc = Z.shape
    n = hc * wc
    has_swept = swept.size == n
    src = np.full((hc, wc), np.uint8(255))
    on = np.empty(n, np.int64)
    unc = np.empty(n, np.int64)
    free = np.empty(n, np.int64)
    both = np.empty(n, np.int64)
    n_on = n_unc = n_free = n_both = 0
    touched = False
    r0, r1, c0, c1 = hc, 0, wc, 0
    for r in range(hc):
        for c in range(wc):
            k = r * wc + c
            drawn = math.isfinite(Z[r, c])
            e = drawn or (has_swept and swept[r, c])
            if e:
                src[r, c] = 0
                on[n_on] = k
                n_on += 1
            elif M[r, c]:
                unc[n_unc] = k
                n_unc += 1
            if e or M[r, c]:
                r0, r1, c0, c1 = min(r0, r), max(r1, r + 1), min(c0, c), max(c1, c + 1)
            if drawn:
                touched = touched or M[r, c]
                if carvable[r, c] and Db[r, c] > Z[r, c] + margin:
                    free[n_free] = k
                    n_free += 1
                if Mz[r, c]:
                    both[n_both] = k
                    n_both += 1
    return src, on[:n_on], unc[:n_unc], free[:n_free], both[:n_both], touched, (r0, r1, c0, c1)


@njit(cache=True, nogil=True, error_model="numpy")
def step_residuals(unc, ny, nx, free, toM_y, toM_x, both, Dm, Z, wc, m_per_cell, huber_m, outlier_m):
    """A fit step's robust means (bodies._fit_at), the numbers numpy gave: the silhouette's
    (dx, dy) (m, camera x right, y down) from each uncovered target cell's offset to its nearest
    envelope cell (ny, nx) and each free-space cell's offset away from the mask (toM_y, toM_x),
    Huber-weighted (``huber_m``) and with no say beyond ``outlier_m``; how many such cells; the
    depth's Huber mean of the target cells drawn (``both``: Dm - Z) and the mean of its squares."""
    n_unc, n = len(nx), len(nx) + len(free)
    ox, oy, w = np.empty(n), np.empty(n), np.empty(n)
    for i in range(n):
        if i < n_unc:
            k = unc[i]
            ix, iy = k % wc - nx[i], k // wc - ny[i]
        else:
            k = free[i - n_unc]
            ix, iy = -toM_x[k], -toM_y[k]
        ox[i], oy[i] = float(ix) * m_per_cell, float(iy) * m_per_cell
        rn = math.sqrt(ox[i] * ox[i] + oy[i] * oy[i])
        w[i] = huber_weight(rn, huber_m) * (1.0 if rn < outlier_m else 0.0)
    dx = dy = 0.0
    if n:
        for i in range(n):  # numpy sums along the rows one by one
            dx += w[i] * ox[i]
            dy += w[i] * oy[i]
        ws = max(pairwise_sum(w, 0, n), 1e-9)
        dx, dy = dx / ws, dy / ws
    m = len(both)
    dz = ms = 0.0
    if m:
        rd = np.empty(m)
        for i in range(m):
            rd[i] = Dm[both[i]] - Z[both[i]]
        p = np.sort(rd)  # the median, as numpy's partition gives it
        med = p[m // 2] if m % 2 else (p[m // 2 - 1] + p[m // 2]) / 2
        wd, wr, sq = np.empty(m), np.empty(m), np.empty(m)
        for i in range(m):
            wd[i] = huber_weight(abs(rd[i] - med), 0.5)
            wr[i] = wd[i] * rd[i]
            sq[i] = rd[i] * rd[i]
        dz = pairwise_sum(wr, 0, m) / pairwise_sum(wd, 0, m)
        ms = pairwise_sum(sq, 0, m) / m
    return dx, dy, n, dz, ms
