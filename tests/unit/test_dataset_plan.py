"""Dataset splits: disjoint seeds, scenarios in turn, bad settings refused."""

from __future__ import annotations

import pytest

from sim.dataset import plan, sequences_of
from sim.format import FormatError


def test_splits_are_disjoint_and_cover_the_count():
    p = plan(["train", "urban"], 20, 0.1, 0.1, 1000)
    assert {k: len(v) for k, v in p.items()} == {"train": 16, "val": 2, "test": 2}
    seeds = [s for v in p.values() for _, s in v]
    assert len(seeds) == len(set(seeds))
    assert [s for s, _ in p["train"][:4]] == ["train", "urban", "train", "urban"]


@pytest.mark.parametrize("n, val, test", [(2, 0.1, 0.1), (10, 0.6, 0.5), (10, -0.1, 0.1)])
def test_bad_settings(n, val, test):
    with pytest.raises(ValueError):
        plan(["train"], n, val, test, 0)


def test_not_a_dataset(tmp_path):
    with pytest.raises(FormatError, match="bfm dataset"):
        sequences_of(tmp_path, "train")
