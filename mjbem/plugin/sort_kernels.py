"""Integer sorting for the step kernels (:mod:`mjbem.plugin.kernels`,
:mod:`mjbem.plugin.solve_kernels`), hand-written so that they compile in a fraction of the time
numba's generic ``np.sort`` / ``np.unique`` / ``np.argsort(kind="mergesort")`` take (about 4 s
of a fresh install's first step, measured on the 2-core CI machine).

The keys are point and vertex indices: integers, so any correct sort gives the same array, and
the stable order of :func:`stable_order` is the one ``np.argsort(..., kind="stable")`` gives.
Their NumPy equivalents are the reference in ``tests/test_sort_kernels.py``.
"""

import numpy as np
from numba import njit


@njit(cache=True)
def _sift_down(a, root, n):
    """Restore the max-heap below ``root`` in ``a[:n]``."""
    while True:
        child = 2 * root + 1
        if child >= n:
            return
        if child + 1 < n and a[child] < a[child + 1]:
            child += 1
        if a[root] >= a[child]:
            return
        a[root], a[child] = a[child], a[root]
        root = child


@njit(cache=True)
def sort_prefix(a, n):
    """Sort ``a[:n]`` (integers) in place, ascending (heapsort: O(n log n), no allocation)."""
    for root in range(n // 2 - 1, -1, -1):
        _sift_down(a, root, n)
    for end in range(n - 1, 0, -1):
        a[0], a[end] = a[end], a[0]
        _sift_down(a, 0, end)


@njit(cache=True)
def sorted_copy(a):
    """``np.sort(a)`` of a 1-D integer array."""
    out = a.copy()
    sort_prefix(out, out.shape[0])
    return out


@njit(cache=True)
def unique(a):
    """``np.unique(a)`` of a 1-D integer array: its distinct values, ascending."""
    out = sorted_copy(a)
    m = 0
    for i in range(out.shape[0]):
        if m == 0 or out[i] != out[m - 1]:
            out[m] = out[i]
            m += 1
    return out[:m].copy()


@njit(cache=True)
def stable_order(keys):
    """``np.argsort(keys, kind="stable")`` of 1-D non-negative integer keys.

    Each key is sorted together with its position (``key * n + position``: equal keys keep
    their order), which fits int64 for ``max(keys) * n < 2**63``.
    """
    n = keys.shape[0]
    code = np.empty(n, np.int64)
    for i in range(n):
        code[i] = keys[i] * n + i
    sort_prefix(code, n)
    for i in range(n):
        code[i] = code[i] % n
    return code
