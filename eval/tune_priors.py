"""Choose the DIS flow preset and the SGBM stereo parameters by measurement on generated data.

    python -m eval.tune_priors SEQ [SEQ ...] [--frames-step K] [--json OUT]

For every candidate: flow EPE / Fl-all against GT flow, or depth abs-rel / RMSE / within-5 % /
coverage against GT depth, and the median ms per frame. Prints one table per prior and the
candidate with the best accuracy within the CPU budget (flow <= 50 ms, stereo <= 60 ms at
640x480, the issue's targets); the defaults in perception/flow/dis.py and perception/stereo/sgm.py
are what this printed (numbers in the README).
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from eval.metrics.dense import DepthScore, FlowScore
from perception.flow.dis import DISFlow
from perception.stereo.sgm import SGMParams, SGMStereo
from sim import format as fmt

FLOW_BUDGET_MS = 50.0
STEREO_BUDGET_MS = 60.0

FLOW_CANDIDATES = {
    "ultrafast": {"preset": "ultrafast"},
    "fast": {"preset": "fast"},
    "medium": {"preset": "medium"},
    "medium+var10": {"preset": "medium", "variational_iterations": 10},
    "fast+var10": {"preset": "fast", "variational_iterations": 10},
}


def stereo_candidates() -> dict[str, SGMParams]:
    base = SGMParams()
    out = {}
    for mode in ("sgbm3way", "sgbm"):
        for bs in (3, 5, 7):
            out[f"{mode} block {bs}"] = replace(base, mode=mode, block_size=bs)
    out["sgbm3way block 3 uniq 5"] = replace(base, block_size=3, uniqueness=5)
    out["sgbm3way block 3 uniq 15"] = replace(base, block_size=3, uniqueness=15)
    out["sgbm3way block 3 disp 128"] = replace(base, block_size=3, num_disparities=128)
    return out


def tune(seqs: list[fmt.Sequence], step: int = 4) -> dict:
    flow_rows, stereo_rows = {}, {}
    for name, kw in FLOW_CANDIDATES.items():
        f, score, ms = DISFlow(**kw), FlowScore(), []
        for s in seqs:
            for i in range(0, s.n - 1, step):
                a, b = s.rgb(i), s.rgb(i + 1)
                t = time.perf_counter()
                fl = f(a, b)
                ms.append(1000 * (time.perf_counter() - t))
                score.add(fl, s.flow(i), s.flow_valid(i))
        flow_rows[name] = {**score.result(), "ms": float(np.median(ms)), "settings": kw}
    for name, p in stereo_candidates().items():
        score, ms = DepthScore(max_m=200.0), []
        for s in seqs:
            st = SGMStereo(s.meta.K[0, 0], s.meta.baseline_m, p, subpixel=None)  # raw SGM, like for like
            for i in range(0, s.n, step):
                left, right = s.rgb(i, 0), s.rgb(i, 1)
                t = time.perf_counter()
                d = st(left, right)
                ms.append(1000 * (time.perf_counter() - t))
                score.add(d, s.depth_m(i))
        stereo_rows[name] = {**score.result(), "ms": float(np.median(ms)), "settings": p.to_dict()}
    fl_ok = {k: v for k, v in flow_rows.items() if v["ms"] <= FLOW_BUDGET_MS} or flow_rows
    st_ok = {k: v for k, v in stereo_rows.items() if v["ms"] <= STEREO_BUDGET_MS} or stereo_rows
    return {
        "flow": flow_rows,
        "stereo": stereo_rows,
        "best_flow": min(fl_ok, key=lambda k: fl_ok[k]["epe_px"]),
        "best_stereo": min(st_ok, key=lambda k: st_ok[k]["abs_rel"]),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("seqs", nargs="+", type=Path)
    ap.add_argument("--frames-step", type=int, default=4)
    ap.add_argument("--json", type=Path)
    a = ap.parse_args(argv)
    r = tune([fmt.Sequence(s) for s in a.seqs], a.frames_step)
    print(f"{'flow (DIS)':22s} {'EPE px':>8s} {'Fl-all':>8s} {'ms':>7s}")
    for k, v in r["flow"].items():
        print(f"{k:22s} {v['epe_px']:8.3f} {v['fl_all']:8.3f} {v['ms']:7.1f}")
    print(f"\n{'stereo (SGBM)':26s} {'abs-rel':>8s} {'RMSE m':>8s} {'<5 %':>6s} {'cover':>6s} {'ms':>7s}")
    for k, v in r["stereo"].items():
        cells = f"{v['abs_rel']:8.4f} {v['rmse_m']:8.2f} {v['within_5pct']:6.3f} {v['coverage']:6.3f}"
        print(f"{k:26s} {cells} {v['ms']:7.1f}")
    print(f"\nbest within budget: flow '{r['best_flow']}', stereo '{r['best_stereo']}'")
    if a.json:
        a.json.write_text(json.dumps(r, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
