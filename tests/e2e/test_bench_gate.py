"""CI regression gate: a small benchmark against eval/thresholds.json (kept in the repo)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

pytestmark = pytest.mark.gl

THRESHOLDS = Path(__file__).resolve().parents[2] / "eval" / "thresholds.json"


def test_small_benchmark_within_thresholds(tmp_path):
    from eval.bench import run_bench, summary_json

    variants = ["full (GT priors)", "full (learned priors)", "static baseline"]
    r = run_bench(["default"], tmp_path / "report", frames=30, cache=tmp_path / "cache", progress=False,
                  variants=variants, orbslam3=False)  # fmt: skip
    got = summary_json(r)
    limits = json.loads(THRESHOLDS.read_text())
    failures = []
    for scen, metrics in limits.items():
        if scen.startswith("_"):
            continue
        for name, bound in metrics.items():
            v = got[scen].get(name)
            if v is None:
                failures.append(f"{scen}.{name}: missing (are assets/models/seg-cpu-small.pt there?)")
            elif "max" in bound and v > bound["max"]:
                failures.append(f"{scen}.{name} = {v:.4f} > {bound['max']}")
            elif "min" in bound and v < bound["min"]:
                failures.append(f"{scen}.{name} = {v:.4f} < {bound['min']}")
    assert not failures, "regression beyond eval/thresholds.json: " + "; ".join(failures)
    assert (tmp_path / "report" / "report.md").read_text().startswith("# bfm benchmark report")
