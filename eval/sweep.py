"""SLAM over several sequences with one configuration: ATE and target scores per sequence and
their medians, to compare SlamConfig settings on the same sequences.

    python -m eval.sweep --seqs runs/evalset/* --out runs/sweep/NAME [--priors gt] [--set KEY=VALUE ...]

``--set`` takes SlamConfig fields, each value of the field's type (``--set imu_prior_sigma_deg=0.03
gyro_bias=false backend=window``); a wrong type is refused.
Each sequence's run and its evaluation go to --out/<sequence name>/ (run output + eval.json); a
sequence already evaluated there is not run again. Prints each sequence's scores, the target
RMSE's median and mean per scenario and over all, and the targets' error budget (where the
squared position error of all sequences together lies: targets moving or parked in the ground
truth, a track's first rows or later, along the camera's ray or across it;
eval.metrics.targets); writes them to --out/sweep.json.

``--priors oracle:NAME`` (perception.priors.ORACLES: target-depth, parked-heading, or both
joined by +) runs the GT priors with the true depth inside the targets' masks, or the true
heading of the parked ones: the same sweep with and without shows how much of the target error
the targets' stereo, or their heading search, causes (an error budget, never a fair comparison).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

_TRUE, _FALSE = {"true", "1", "yes", "on"}, {"false", "0", "no", "off"}


def _setting(name: str, text: str, default):
    """text as a value of the SlamConfig field ``name``, of its default's type. A bool is
    true/false (1/0, yes/no, on/off, any case): ``klt_refine=False`` had been the string "False",
    which Python takes as true, so the setting ran the default and said otherwise."""
    bad = f"--set {name}={text}: {name} takes"
    if isinstance(default, bool):
        if text.lower() in _TRUE | _FALSE:
            return text.lower() in _TRUE
        raise ValueError(f"{bad} true or false")
    if isinstance(default, int):
        try:
            return int(text)
        except ValueError:
            raise ValueError(f"{bad} an integer") from None
    if isinstance(default, float):
        try:
            return float(text)
        except ValueError:
            raise ValueError(f"{bad} a number") from None
    if isinstance(default, str):
        return text[1:-1] if len(text) >= 2 and text[0] == text[-1] == '"' else text  # window or "window"
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        raise ValueError(f"{bad} a JSON value like {json.dumps(default)}") from None


def parse_settings(pairs: list[str]) -> dict:
    """--set KEY=VALUE pairs as {SlamConfig field: value of the field's type}; an unknown field
    or a value of the wrong type is refused, naming the field."""
    from dataclasses import MISSING, fields

    from perception.slam.system import SlamConfig

    defaults = {f.name: f.default for f in fields(SlamConfig)}
    out = {}
    for p in pairs:
        if "=" not in p:
            raise ValueError(f"--set {p!r}: write KEY=VALUE, e.g. imu_prior_sigma_deg=0.03")
        k, v = p.split("=", 1)
        if k not in defaults:
            raise ValueError(f"--set {k}: not a SlamConfig field (fields: {', '.join(sorted(defaults))})")
        out[k] = v if defaults[k] is MISSING else _setting(k, v, defaults[k])
    return out


def summarise(rows: list[dict]) -> dict:
    """The rows (one per sequence: scenario, ate_rmse_m, target_rmse_m, ...) with their medians
    and the target RMSE's median and mean per scenario (None where no sequence has a value)."""

    def stats(key, sel):
        v = [r[key] for r in sel if r[key] is not None]
        return (float(np.median(v)), float(np.mean(v))) if v else (None, None)

    scenarios = {}
    for name in dict.fromkeys(r["scenario"] for r in rows):
        sel = [r for r in rows if r["scenario"] == name]
        md, mn = stats("target_rmse_m", sel)
        scenarios[name] = {
            "sequences": len(sel),
            "median_target_rmse_m": md,
            "mean_target_rmse_m": mn,
            "error_budget": error_budget(sel),
        }
    md, mn = stats("target_rmse_m", rows)
    return {
        "sequences": rows,
        "scenarios": scenarios,
        "error_budget": error_budget(rows),
        "median_ate_rmse_m": stats("ate_rmse_m", rows)[0],
        "median_target_rmse_m": md,
        "mean_target_rmse_m": mn,
    }


def error_budget(rows: list[dict]) -> dict | None:
    """The rows' target error budgets summed (eval.metrics.targets ``error_budget``): per part
    (moving / parked, a track's start / later) its rows, RMSE, the RMSE along and across the
    ray, and its share of all the squared error; None where no row has a budget."""
    parts: dict[str, list[float]] = {}
    for r in rows:
        for k, b in (r.get("target_budget") or {}).items():
            acc = parts.setdefault(k, [0, 0.0, 0.0])
            acc[0] += b["rows"]
            acc[1] += b["sq_along_m2"]
            acc[2] += b["sq_across_m2"]
    if not parts:
        return None
    total = sum(a + c for _, a, c in parts.values())
    out = {}
    for k, (n, a, c) in parts.items():
        out[k] = {
            "rows": int(n),
            "rmse_m": float(np.sqrt((a + c) / n)) if n else None,
            "along_rmse_m": float(np.sqrt(a / n)) if n else None,
            "across_rmse_m": float(np.sqrt(c / n)) if n else None,
            "share": float((a + c) / total) if total > 0 else 0.0,
        }
    return out


def sweep(seqs: list[str | Path], out: str | Path, priors: str = "gt", settings: dict | None = None) -> dict:
    from eval.evaluate import evaluate
    from perception.slam.system import SlamConfig, run_slam
    from sim.format import dumps_json

    cfg = SlamConfig(**(settings or {})).resolved()
    out = Path(out)
    rows = []
    for s in seqs:
        o = out / Path(s).name
        if not (o / "eval.json").exists():
            run_slam(s, o, priors, cfg, progress=False, overwrite=True)
            (o / "eval.json").write_text(dumps_json(evaluate(s, str(o), None)))
        e = json.loads((o / "eval.json").read_text())
        if "error_budget" not in e["targets"]:  # evaluated before the budget: evaluated again (no SLAM)
            e = evaluate(s, str(o), None)
            (o / "eval.json").write_text(dumps_json(e))
        t = e["targets"]
        rows.append(
            {
                "sequence": str(s),
                "scenario": str(json.loads((Path(s) / "meta.json").read_text())["scenario"].get("name", "")),
                "ate_rmse_m": e["agent"]["ate_rmse_m"],
                "target_rmse_m": t["rmse_m"],
                "idf1": t["idf1"],
                "frames_lost": e["agent"]["frames_lost"],
                "target_budget": t["error_budget"],
            }
        )

    res = {"priors": priors, "settings": settings or {}, **summarise(rows)}
    out.mkdir(parents=True, exist_ok=True)
    (out / "sweep.json").write_text(json.dumps(res, indent=1) + "\n")
    return res


def print_budget(r: dict) -> None:
    """The error budget as a table: per scenario (and all), each part's share of the squared
    error and its RMSE along / across the ray."""
    if r["error_budget"] is None:
        return
    tables = [(name, sc["error_budget"]) for name, sc in r["scenarios"].items()] if len(r["scenarios"]) > 1 else []
    tables.append(("all", r["error_budget"]))
    print("target error budget: share of the squared error, RMSE along / across the ray (m), rows")
    for name, b in tables:
        if not b:
            continue
        cells = [
            f"{k} {v['share'] * 100:4.1f} % {v['along_rmse_m']:.2f} / {v['across_rmse_m']:.2f} ({v['rows']})"
            for k, v in b.items()
            if v["rows"]
        ]
        print(f"  {name:12s} " + ";  ".join(cells))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m eval.sweep", description=__doc__.split("\n\n")[0])
    p.add_argument("--seqs", nargs="+", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--priors", default="gt")
    p.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE")
    a = p.parse_args(argv)
    try:
        settings = parse_settings(a.set)
    except ValueError as e:
        print(f"eval.sweep: {e}", file=sys.stderr)
        return 2
    r = sweep(a.seqs, a.out, a.priors, settings)
    for row in r["sequences"]:
        t = row["target_rmse_m"]
        print(
            f"{Path(row['sequence']).name:18s} ATE {row['ate_rmse_m'] * 1000:7.1f} mm  target "
            + (f"{t:.3f} m" if t is not None else "-")
        )
    if len(r["scenarios"]) > 1:
        for name, sc in r["scenarios"].items():
            if sc["median_target_rmse_m"] is not None:
                print(
                    f"  {name:16s} {sc['sequences']:2d} sequences, target RMSE median "
                    f"{sc['median_target_rmse_m']:.3f} m, mean {sc['mean_target_rmse_m']:.3f} m"
                )
    print_budget(r)
    ate, md, mn = r["median_ate_rmse_m"], r["median_target_rmse_m"], r["mean_target_rmse_m"]
    print(
        "median ATE "
        + (f"{ate * 1000:.1f} mm" if ate is not None else "-")
        + ", median target RMSE "
        + (f"{md:.3f} m (mean {mn:.3f} m)" if md is not None else "-")
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
