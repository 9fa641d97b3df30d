"""perception/numeric.py: numpy's float sums reproduced in compiled code, to the bit."""

import numpy as np
import pytest

from perception.numeric import pairwise_sum


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_the_compiled_sum_is_numpys_to_the_bit(dtype):
    rng = np.random.default_rng(5)
    for n in [*range(0, 300), 511, 512, 513, 1000, 1024, 2049, 4999]:
        a = (rng.normal(0, 1, n) * 10.0 ** rng.uniform(-4, 4, n)).astype(dtype)
        assert pairwise_sum(a, 0, n) == a.sum(), n
    a = rng.normal(0, 1, 700).astype(dtype)
    assert pairwise_sum(a, 100, 450) == a[100:550].sum()
    rows = rng.normal(0, 1, (9, 81)).astype(dtype)  # a reduction along the last axis sums each row so
    assert [pairwise_sum(r, 0, 81) for r in rows] == rows.sum(1).tolist()
