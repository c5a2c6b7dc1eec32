"""The step kernels' integer sorts (mjbem.plugin.sort_kernels) against NumPy's: on integers any
correct sort gives the same array, and the stable order is unique, so the comparison is exact."""

import numpy as np
import pytest

from mjbem.plugin.sort_kernels import sort_prefix, sorted_copy, stable_order, unique


def _cases():
    rng = np.random.default_rng(7)
    yield np.array([], np.int64)
    yield np.array([5], np.int64)
    yield np.arange(40, dtype=np.int64)                  # sorted already
    yield np.arange(40, dtype=np.int64)[::-1].copy()     # reversed
    yield np.full(17, 3, np.int64)                       # all equal
    for n in (2, 3, 10, 101, 1000):
        yield rng.integers(0, max(2, n // 3), n).astype(np.int64)   # many ties


@pytest.mark.parametrize("a", list(_cases()), ids=lambda a: f"n{a.size}")
def test_sorts_equal_numpy(a):
    np.testing.assert_array_equal(sorted_copy(a), np.sort(a))
    np.testing.assert_array_equal(unique(a), np.unique(a))
    np.testing.assert_array_equal(stable_order(a), np.argsort(a, kind="stable"))


def test_sort_prefix_leaves_the_rest():
    rng = np.random.default_rng(3)
    a = rng.integers(0, 50, 60).astype(np.int64)
    b = a.copy()
    sort_prefix(b, 25)
    np.testing.assert_array_equal(b[:25], np.sort(a[:25]))
    np.testing.assert_array_equal(b[25:], a[25:])
