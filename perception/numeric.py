"""numpy's float sums reproduced in compiled (numba) code, to the bit: a kernel that replaces a
numpy step keeps its numbers only if it adds in numpy's order. numpy adds a 1-D run (and each row
of a reduction along the last axis) pairwise, ``pairwise_sum``, whose runs of at most 128 values
take eight running sums, ``block_sum``; a reduction along a leading axis adds row by row.
tests/unit/test_zbuffer.py checks them against numpy.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, nogil=True, error_model="numpy")
def block_sum(a, lo, n):
    """numpy's sum of a block of at most 128 values: eight running sums when there are eight."""
    if n < 8:
        s = np.zeros(1, a.dtype)[0]  # float32 values are summed in float32, as numpy does
        for i in range(lo, lo + n):
            s += a[i]
        return s
    r = a[lo : lo + 8].copy()
    i = 8
    while i < n - n % 8:
        for j in range(8):
            r[j] += a[lo + i + j]
        i += 8
    s = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]))
    while i < n:
        s += a[lo + i]
        i += 1
    return s


@njit(cache=True, nogil=True, error_model="numpy")
def pairwise_sum(a, lo, n):
    """numpy's sum of a[lo:lo + n], the same float to the bit: its pairwise summation halves a run
    of more than 128 values (the first half a multiple of 8) and adds the halves' sums. Without
    recursion (numba's cache of a recursive function crashed on loading): the blocks are summed
    left to right, each with its depth in the tree of halves, and two sums of one depth on top of
    the stack are siblings, added into their parent."""
    if n <= 128:
        return block_sum(a, lo, n)
    todo = np.empty((64, 3), np.int64)  # runs still to sum (start, length, depth), the next on top
    vals, deps = np.empty(64, a.dtype), np.empty(64, np.int64)
    todo[0, 0], todo[0, 1], todo[0, 2] = lo, n, 0
    t, nv = 1, 0
    while t:
        t -= 1
        start, m, d = todo[t, 0], todo[t, 1], todo[t, 2]
        if m <= 128:
            v = block_sum(a, start, m)
            while nv and deps[nv - 1] == d:
                nv -= 1
                v = vals[nv] + v
                d -= 1
            vals[nv], deps[nv] = v, d
            nv += 1
        else:
            h = m // 2
            h -= h % 8
            todo[t, 0], todo[t, 1], todo[t, 2] = start + h, m - h, d + 1
            todo[t + 1, 0], todo[t + 1, 1], todo[t + 1, 2] = start, h, d + 1
            t += 2
    return vals[0]


@njit(cache=True, nogil=True, error_model="numpy")
def huber_weight(a, k):
    """The Huber weight of a residual of size a >= 0 (threshold k): 1 within k, k / a beyond."""
    return 1.0 if a <= k else k / max(a, 1e-12)
