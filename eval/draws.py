"""The same sweep (eval.sweep) under several draws of a setting that should not matter, to judge
a change by more than one draw.

    python -m eval.draws --seqs runs/evalset/* --out runs/draws/NAME --draw heading_phase_deg=0,7.5,15,22.5
        [--priors gt] [--set KEY=VALUE ...] [--jobs 2]

A parked target's heading is one discrete choice of a search over a circle of headings, and
which way it falls moves that target's whole track by metres: the same code gave the GT 24's
median target RMSE anywhere in 0.36-0.64 m under changes that should not matter, among them the
phase of that circle (README, sessions 30-31). ``--draw KEY=V1,V2,...`` runs the sweep once per
value of one SlamConfig field (with the ``--set`` settings) into --out/KEY=V/ (a sweep folder;
a sequence already evaluated there is not run again), and prints and writes to --out/draws.json
each draw's figures, their mean and range over the draws, and per sequence the median and range
of its target RMSE (the chaotic ones stand out). ``heading_phase_deg`` (where the circle of
headings starts) is the natural draw; the stereo range (``stereo_disparities=96,80,64``) is
another. ``--jobs 2`` runs two draws at once.
"""

from __future__ import annotations

import argparse
import json
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from eval.sweep import parse_settings, sweep


def parse_draw(text: str) -> tuple[str, list[str]]:
    """KEY=V1,V2,... as (KEY, [V1, V2, ...]); each value is checked as a --set value of KEY."""
    if "=" not in text:
        raise ValueError(f"--draw {text!r}: write KEY=V1,V2,..., e.g. heading_phase_deg=0,7.5,15,22.5")
    key, values = text.split("=", 1)
    vals = [v.strip() for v in values.split(",") if v.strip()]
    if len(vals) < 2:
        raise ValueError(f"--draw {text!r}: give at least two values, separated by commas")
    if len(set(vals)) < len(vals):
        raise ValueError(f"--draw {text!r}: a value is given twice")
    for v in vals:
        parse_settings([f"{key}={v}"])  # an unknown field or a wrong type is refused here
    return key, vals


def figures(res: dict) -> dict:
    """One sweep's headline figures (eval.sweep's result)."""
    rows = res["sequences"]
    idf1 = [r["idf1"] for r in rows if r["idf1"] is not None]
    ate = res["median_ate_rmse_m"]
    return {
        "median_target_rmse_m": res["median_target_rmse_m"],
        "mean_target_rmse_m": res["mean_target_rmse_m"],
        "median_idf1": float(np.median(idf1)) if idf1 else None,
        "median_ate_mm": ate * 1000.0 if ate is not None else None,
        "mean_ate_mm": float(np.mean([r["ate_rmse_m"] for r in rows])) * 1000.0 if rows else None,
        "scenarios": {k: sc["median_target_rmse_m"] for k, sc in res["scenarios"].items()},
    }


def _span(vals: list[float]) -> dict | None:
    return {"mean": float(np.mean(vals)), "min": float(min(vals)), "max": float(max(vals))} if vals else None


def summarise_draws(draws: dict[str, dict]) -> dict:
    """Per figure its mean and range over the draws ({value: sweep result}); per sequence the
    median and range of its target RMSE."""
    figs = {v: figures(r) for v, r in draws.items()}
    keys = [k for k in next(iter(figs.values())) if k != "scenarios"]
    over = {k: _span([f[k] for f in figs.values() if f[k] is not None]) for k in keys}
    scen = {}
    for name in next(iter(figs.values()))["scenarios"]:
        span = _span([x for f in figs.values() if (x := f["scenarios"].get(name)) is not None])
        if span is not None:
            scen[name] = span
    per_seq: dict[str, list[float]] = {}
    for r in draws.values():
        for row in r["sequences"]:
            if row["target_rmse_m"] is not None:
                per_seq.setdefault(Path(row["sequence"]).name, []).append(row["target_rmse_m"])
    seqs = {
        s: {"median": float(np.median(v)), "min": float(min(v)), "max": float(max(v)), "draws": len(v)}
        for s, v in per_seq.items()
    }
    return {"draws": figs, "over_draws": over, "scenarios": scen, "sequences": seqs}


def _one(args):
    seqs, out, priors, settings = args
    return sweep(seqs, out, priors, settings)


def run_draws(
    seqs: list[str], out: str | Path, key: str, values: list[str], priors: str = "gt", settings=None, jobs: int = 1
) -> dict:
    out = Path(out)
    settings = dict(settings or {})
    if key in settings:
        raise ValueError(f"--draw {key}: that field is also in --set; draw it or set it, not both")
    from perception.slam.system import SlamConfig

    tasks = [(seqs, out / f"{key}={v}", priors, {**settings, **parse_settings([f"{key}={v}"])}) for v in values]
    for t in tasks:  # every draw's config is checked before any runs
        SlamConfig(**t[3]).resolved()
    if jobs > 1:
        with ProcessPoolExecutor(max_workers=jobs) as pool:
            results = list(pool.map(_one, tasks))
    else:
        results = [_one(t) for t in tasks]
    res = {
        "priors": priors,
        "settings": settings,
        "draw": key,
        "values": values,
        "seqs": [str(s) for s in seqs],
        **summarise_draws(dict(zip(values, results, strict=True))),
    }
    out.mkdir(parents=True, exist_ok=True)
    (out / "draws.json").write_text(json.dumps(res, indent=1) + "\n")
    return res


def _fmt(x, spec=".3f"):
    return "-" if x is None else format(x, spec)


def print_draws(res: dict) -> None:
    key = res["draw"]
    print(f"{'draw':>24s}  target median / mean (m)  IDF1   ATE median / mean (mm)  per scenario (median target, m)")
    for v, f in res["draws"].items():
        sc = "  ".join(f"{k} {_fmt(x)}" for k, x in f["scenarios"].items())
        print(
            f"{key + '=' + v:>24s}  {_fmt(f['median_target_rmse_m'])} / {_fmt(f['mean_target_rmse_m'])}"
            f"            {_fmt(f['median_idf1'])}  {_fmt(f['median_ate_mm'], '.1f')} / {_fmt(f['mean_ate_mm'], '.1f')}"
            f"            {sc}"
        )
    o = res["over_draws"]

    def span(k, spec=".3f"):
        return "-" if o[k] is None else f"{o[k]['mean']:{spec}} [{o[k]['min']:{spec}}-{o[k]['max']:{spec}}]"

    print(
        f"{'over the draws':>24s}  target median {span('median_target_rmse_m')}, mean {span('mean_target_rmse_m')}; "
        f"IDF1 {span('median_idf1')}; ATE median {span('median_ate_mm', '.1f')} mm"
    )
    print(
        "  per scenario: "
        + "  ".join(f"{k} {v['mean']:.3f} [{v['min']:.3f}-{v['max']:.3f}]" for k, v in res["scenarios"].items())
    )
    chaotic = sorted(res["sequences"].items(), key=lambda kv: kv[1]["min"] - kv[1]["max"])[:5]
    print(
        "  widest per sequence (target RMSE min-max): "
        + ", ".join(f"{s} {v['min']:.2f}-{v['max']:.2f}" for s, v in chaotic)
    )


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m eval.draws", description=__doc__.split("\n\n")[0])
    p.add_argument("--seqs", nargs="+", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--draw", required=True, metavar="KEY=V1,V2,...")
    p.add_argument("--priors", default="gt")
    p.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE")
    p.add_argument("--jobs", type=int, default=1, help="draws run at once (2 on two cores)")
    a = p.parse_args(argv)
    try:
        settings = parse_settings(a.set)
        key, values = parse_draw(a.draw)
        if a.jobs < 1:
            raise ValueError(f"--jobs must be >= 1, got {a.jobs}")
        missing = [s for s in a.seqs if not (Path(s) / "meta.json").is_file()]
        if missing:
            raise ValueError(f"not a sequence folder: {', '.join(missing)} (make one with `bfm generate`)")
        res = run_draws(a.seqs, a.out, key, values, a.priors, settings, a.jobs)
    except ValueError as e:
        print(f"eval.draws: {e}", file=sys.stderr)
        return 2
    print_draws(res)
    return 0


if __name__ == "__main__":
    sys.exit(main())
