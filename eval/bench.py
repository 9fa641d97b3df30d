"""`bfm bench`: the main job. Sequences -> priors -> SLAM (full and baselines) -> scores -> report.

For each scenario: the sequence is generated, or reused from the cache when one with the same
content hash exists (hash of the resolved scenario, seed, schema and bfm version); learned priors
are computed when segmentation weights are there; SLAM runs in full mode on ground-truth priors
(and on learned priors), the static-world baseline, ORB-SLAM3 stereo when `pyorbslam3` is
installed, and the ablations (no IMU, no flow, no masks); every run is scored by `bfm eval`.
DIR receives report.md (first table: this system, the static baseline, ORB-SLAM3 and the
paper's figures side by side), report.json and the plots of eval.report.
"""

from __future__ import annotations

import hashlib
import time
from pathlib import Path

import numpy as np

from eval.evaluate import evaluate
from sim import config
from sim import format as fmt

PAPER = {
    "ate_rmse_m": 3.965,
    "orbslam2_ate_rmse_m": 7.104,
    "target_rmse_m": 1.0,
    "class_accuracy": 0.918,
    "miou": 0.808,
    "map": 0.606,
}
VARIANTS = {
    "full (GT priors)": ("gt", {}),
    "full (learned priors)": ("learned", {}),
    "static baseline": (None, {"mode": "static"}),
    "tight IMU (GT priors)": ("gt", {"imu": "tight"}),
    "no IMU": ("gt", {"imu": "off"}),
    "no gyro bias": ("gt", {"gyro_bias": False}),
    "no flow": ("gt", {"use_flow": False}),
    "no masks": ("gt", {"use_masks": False}),
    "no mask margin": ("gt", {"mask_margin_px": 0}),
    "no sub-pixel table": ("gt", {"stereo_subpixel": False}),
    "no robust inliers": ("gt", {"inlier_sigmas": 0.0}),
    "no warped LK": ("gt", {"klt_warp": False}),
    "no point stereo": ("gt", {"point_stereo": False}),
    "no LK refinement (learned priors)": ("learned", {"klt_refine": False}),
    # not a fair row: the GT priors and the true depth inside the targets' masks (priors.OraclePriors),
    # what the targets' stereo costs the target RMSE; the pose still comes from the stereo pair
    "oracle target depth (error budget)": ("oracle:target-depth", {}),
}


def content_hash(cfg, seed: int) -> str:
    from importlib.metadata import version

    try:
        v = version("bfm")
    except Exception:  # noqa: BLE001 - not installed as a package
        v = "dev"
    blob = fmt.dumps_json({"scenario": cfg.to_dict(), "seed": seed, "schema": fmt.SCHEMA_VERSION, "bfm": v})
    return hashlib.sha256(blob.encode()).hexdigest()[:12]


def sequence_for(
    name: str, frames: int | None, cache: Path, progress: bool, seed: int | None = None
) -> tuple[Path, bool]:
    from sim.generate import generate

    over = {**({"frames": frames} if frames else {}), **({"seed": seed} if seed is not None else {})}
    cfg = config.load(name, over or None)
    path = cache / f"{cfg.name}-s{cfg.seed}-{content_hash(cfg, cfg.seed)}"
    try:
        fmt.Sequence(path)
        return path, True
    except fmt.FormatError:
        generate(cfg, path, overwrite=path.exists(), progress=progress)
        return path, False


DEFAULT_VOCABULARY = Path(__file__).resolve().parents[2] / "shared" / "orb_vocabulary" / "synthvoc_k10L6.txt.gz"


def run_bench(
    scenarios: list[str],
    out: str | Path,
    frames: int | None = None,
    seg_weights: str | Path | None = None,
    cache: str | Path = "runs/cache",
    progress: bool = True,
    variants: list[str] | None = None,
    vocabulary: str | Path | None = None,
    orbslam3: bool = True,
    seeds: list[int] | None = None,
    orbslam3_runs: int = 3,
) -> dict:
    """The benchmark; ``vocabulary`` defaults to ../shared/orb_vocabulary (for the ORB-SLAM3 row).
    ``seeds``: each scenario once per seed (reported as NAME-sSEED, with medians over the seeds),
    instead of once with the scenario's own seed."""
    from eval import report
    from perception.priors import DEFAULT_SEG_WEIGHTS, compute_priors
    from perception.slam.system import SlamConfig, run_slam

    out, cache = Path(out), Path(cache)
    out.mkdir(parents=True, exist_ok=True)
    vocabulary = vocabulary or DEFAULT_VOCABULARY
    weights = Path(seg_weights) if seg_weights else (DEFAULT_SEG_WEIGHTS if DEFAULT_SEG_WEIGHTS.exists() else None)
    chosen = variants or list(VARIANTS)
    res: dict = {"scenarios": {}, "paper": PAPER, "seg_weights": str(weights) if weights else None}
    t_start = time.perf_counter()
    unknown = [v for v in chosen if v not in VARIANTS]
    if unknown:
        raise ValueError(f"unknown variants {unknown}; choose from {list(VARIANTS)}")
    for name, seed in [(n, sd) for n in scenarios for sd in (seeds or [None])]:
        seq_dir, reused = sequence_for(name, frames, cache, progress, seed)
        seq = fmt.Sequence(seq_dir)
        entry: dict = {"scenario": name, "sequence": str(seq_dir), "reused": reused, "frames": seq.n, "runs": {}}
        if weights is not None and any(VARIANTS[v][0] == "learned" for v in chosen):
            pr = compute_priors(seq_dir, "learned", weights, overwrite=True, progress=progress)
            entry["priors"] = evaluate(seq_dir, priors="learned")
            entry["priors"]["timing_ms_per_frame"] = pr["timing_ms_per_frame"]
            ious = entry["priors"]["segmentation"].pop("ious")
            report.iou_curve_png(
                ious, out / f"iou_curve_{seq_dir.name}.png", f"mask IoU, {len(ious)} matched instances"
            )
        runs_for_plot = {}
        for v in chosen:
            priors, kw = VARIANTS[v]
            if priors == "learned" and weights is None:
                entry["runs"][v] = {"skipped": "no segmentation weights (train them with `bfm train-seg`)"}
                continue
            rd = out / "runs" / seq_dir.name / v.replace(" ", "_").replace("(", "").replace(")", "")
            run_slam(seq_dir, rd, priors, SlamConfig(**kw), progress=False, overwrite=True)
            e = evaluate(seq_dir, rd)
            entry["runs"][v] = {
                "run": str(rd),
                "agent": _clean(e["agent"]),
                "targets": _clean(e["targets"]),
                "timing": e["timing"],
                "T_gt_est": e["T_gt_est"],
                "T_gt_est_targets": e["T_gt_est_targets"],
            }
            if v in ("full (GT priors)", "full (learned priors)", "static baseline"):
                runs_for_plot[v] = (fmt.Run(rd), np.array(e["T_gt_est"]), np.array(e["T_gt_est_targets"]))
        if orbslam3 and orbslam3_runs > 0:
            rd = out / "runs" / seq_dir.name / "orbslam3"
            entry["runs"]["ORB-SLAM3 stereo"] = _orbslam3(seq_dir, rd, vocabulary, orbslam3_runs)
        stem = seq_dir.name
        if runs_for_plot:
            report.trajectory_plot(seq, {k: v[:2] for k, v in runs_for_plot.items()}, out / f"trajectory_{stem}.png")
            best = "full (GT priors)" if "full (GT priors)" in runs_for_plot else next(iter(runs_for_plot))
            run, _, A = runs_for_plot[best]  # targets and map: the alignment that uses the orientations
            tracks = [t for t in entry["runs"][best]["targets"]["tracks"] if t.get("rmse_m") is not None]
            if tracks:
                longest = max(tracks, key=lambda t: (t.get("length_m") or 0, t["rows"]))
                report.target_plot(seq, run, A, longest, out / f"target_{stem}.png")
            report.map_plot(seq, run, A, out / f"map_{stem}.png")
        _overlay(seq, weights, out / f"overlay_{stem}.png")
        from sim.preview import preview

        sheet, video = preview(seq_dir)
        entry["preview"] = [str(sheet), str(video)]
        res["scenarios"][name if seed is None else f"{name}-s{seed}"] = entry
    res["seconds"] = time.perf_counter() - t_start
    (out / "report.json").write_text(fmt.dumps_json(res))
    (out / "report.md").write_text(markdown(res))
    return res


def _orbslam3(seq_dir: Path, rd: Path, vocabulary: Path | None, repeats: int = 3) -> dict:
    """ORB-SLAM3 stereo ``repeats`` times (it is multi-threaded and not deterministic: on urban one
    run tracks to 0.02 m and the next loses the map at 7 m); the row is the run of median ATE,
    with every run's ATE beside it."""
    from eval.baselines import orbslam3

    if not orbslam3.available():
        return {"skipped": orbslam3.INSTALL_HINT}
    if vocabulary is None or not Path(vocabulary).exists():
        return {"skipped": f"no ORB vocabulary ({vocabulary}); pass --vocabulary"}
    runs = []
    for i in range(repeats):
        d = rd if i == 0 else rd.with_name(f"{rd.name}_{i + 1}")
        try:
            orbslam3.run(seq_dir, d, vocabulary)
        except (RuntimeError, OSError) as e:
            return {"skipped": f"ORB-SLAM3 failed: {e}"}
        runs.append((d, evaluate(seq_dir, d)))
    ates = [e["agent"]["ate_rmse_m"] for _, e in runs]
    d, e = runs[int(np.argsort(ates)[(len(ates) - 1) // 2])]
    return {
        "run": str(d),
        "agent": _clean(e["agent"]),
        "targets": _clean(e["targets"]),
        "timing": e["timing"],
        "T_gt_est": e["T_gt_est"],
        "ate_runs_m": ates,
    }


def _clean(d: dict) -> dict:
    return {k: v for k, v in d.items() if k not in ("ate_errors_m",)}


def _overlay(seq: fmt.Sequence, weights, path: Path) -> None:
    from eval import report

    i = seq.n // 2
    if weights is not None and (seq.root / "priors/learned/instance").is_dir():
        p = fmt.Priors(seq.root, "learned")
        labels, dets = p.instance(i), p.detections(i)
    else:
        from perception.priors import gt_priors_frame

        g = gt_priors_frame(seq, i)
        labels, dets = g.instance, g.detections
    flow = seq.flow(i) if i < seq.n - 1 else None
    report.overlay_png(seq, i, labels, dets, flow, path)


def _f(x, spec=".3f") -> str:
    return "-" if x is None else format(x, spec)


def markdown(res: dict) -> str:
    L = ["# bfm benchmark report", ""]
    for name, e in res["scenarios"].items():
        runs = e["runs"]
        L += [
            f"## {name} ({e['frames']} frames{', cached sequence' if e['reused'] else ''})",
            "",
            "| system | ATE RMSE (m) | frames lost | target RMSE (m) | moving acc. | IDF1 | type acc. | mIoU | mAP |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        seg = e.get("priors", {}).get("segmentation")
        for v in ("full (GT priors)", "full (learned priors)", "static baseline", "ORB-SLAM3 stereo"):
            r = runs.get(v)
            if r is None:
                continue
            if "skipped" in r:
                L.append(f"| {v} | {r['skipped']} | | | | | | | |")
                continue
            a, t = r["agent"], dict(r["targets"])
            if t["rmse_m"] is None:  # no targets estimated (the static baseline tracks none)
                t.update(moving_accuracy=None, idf1=None)
            s = seg if v == "full (learned priors)" and seg else None
            L.append(
                f"| {v} | {_f(a['ate_rmse_m'])} | {a['frames_lost']} | {_f(t['rmse_m'])} | "
                f"{_f(t['moving_accuracy'])} | {_f(t['idf1'])} | {_f(s and s['class_accuracy'])} | "
                f"{_f(s and s['miou'])} | {_f(s and s['map'])} |"
            )
        p = res["paper"]
        L.append(
            f"| paper (ORB-SLAM2 baseline {p['orbslam2_ate_rmse_m']}) | {p['ate_rmse_m']} | - | ~{p['target_rmse_m']} "
            f"| - | - | {p['class_accuracy']} | {p['miou']} | {p['map']} |"
        )
        full, static = runs.get("full (GT priors)", {}), runs.get("static baseline", {})
        orb = runs.get("ORB-SLAM3 stereo", {})
        if "agent" in full and "agent" in static and static["agent"]["ate_rmse_m"]:
            gain = 1 - full["agent"]["ate_rmse_m"] / static["agent"]["ate_rmse_m"]
            line = f"ATE of the full system is {100 * gain:.1f} % lower than the static baseline"
            if "agent" in orb and orb["agent"]["ate_rmse_m"]:
                g3 = 1 - full["agent"]["ate_rmse_m"] / orb["agent"]["ate_rmse_m"]
                each = ", ".join(f"{x:.3f}" for x in orb.get("ate_runs_m", []))
                line += f" and {100 * g3:.1f} % lower than ORB-SLAM3 (its median run; all runs: {each} m)"
            L += ["", line + " (paper: 44.2 % lower than ORB-SLAM2)."]
        L += [
            "",
            "Ablations (GT priors unless named; the error budget is no fair run: it has the targets' true depth):",
            "",
            "| variant | ATE RMSE (m) | RPE (m/m) | frames lost | target RMSE (m) | SLAM frames/s |",
            "|---|---|---|---|---|---|",
        ]
        for v, r in runs.items():
            if "agent" in r:
                a = r["agent"]
                L.append(
                    f"| {v} | {_f(a['ate_rmse_m'])} | {_f(a['rpe_trans_m_per_m'], '.4f')} | {a['frames_lost']} | "
                    f"{_f(r['targets'].get('rmse_m'))} | {_f(r['timing'].get('slam_fps'), '.1f')} |"
                )
        if e.get("priors"):
            pr = e["priors"]
            L += [
                "",
                f"Learned priors: flow EPE {_f(pr['flow']['epe_px'])} px, depth abs-rel "
                f"{_f(pr['depth']['abs_rel'], '.4f')}, ms/frame {pr.get('timing_ms_per_frame')}",
            ]
        stem = Path(e["sequence"]).name
        L += [
            "",
            f"![trajectory](trajectory_{stem}.png)",
            f"![target](target_{stem}.png)",
            f"![map](map_{stem}.png)",
            f"![overlay](overlay_{stem}.png)",
        ]
        if e.get("priors"):
            L.append(f"![IoU curve](iou_curve_{stem}.png)")
        L.append("")
    L += seed_summary(res)
    L.append(f"Total time {res['seconds']:.0f} s.")
    return "\n".join(L) + "\n"


def seed_summary(res: dict) -> list[str]:
    """Markdown lines: per scenario run with several seeds, the median (min-max) over them of the
    ATE and target RMSE of every row; nothing when every scenario ran once."""
    groups: dict[str, list[dict]] = {}
    for e in res["scenarios"].values():
        groups.setdefault(e.get("scenario", ""), []).append(e)
    if all(len(g) < 2 for g in groups.values()):
        return []
    L = [
        "## Over seeds",
        "",
        "Median (min-max) over the seeds of each scenario.",
        "",
        "| scenario | seeds | system | ATE RMSE (m) | target RMSE (m) | frames lost |",
        "|---|---|---|---|---|---|",
    ]

    def span(xs):
        xs = [x for x in xs if x is not None]
        return f"{np.median(xs):.3f} ({min(xs):.3f}-{max(xs):.3f})" if xs else "-"

    for name, es in groups.items():
        for v in [*VARIANTS, "ORB-SLAM3 stereo"]:
            rs = [e["runs"][v] for e in es if "agent" in e["runs"].get(v, {})]
            if not rs:
                continue
            ate = span([r["agent"]["ate_rmse_m"] for r in rs])
            tgt = span([r["targets"].get("rmse_m") for r in rs])
            lost = sum(r["agent"]["frames_lost"] or 0 for r in rs)
            L.append(f"| {name} | {len(rs)} | {v} | {ate} | {tgt} | {lost} |")
    return L + [""]


def summary_json(res: dict) -> dict:
    """The figures the CI gate compares (eval/thresholds.json), per scenario."""
    out = {}
    for name, e in res["scenarios"].items():
        full = e["runs"].get("full (GT priors)", {})
        static = e["runs"].get("static baseline", {})
        out[name] = {
            "ate_rmse_m": full.get("agent", {}).get("ate_rmse_m"),
            "frames_lost": full.get("agent", {}).get("frames_lost"),
            "static_ate_rmse_m": static.get("agent", {}).get("ate_rmse_m"),
            "target_rmse_m": full.get("targets", {}).get("rmse_m"),
            "moving_accuracy": full.get("targets", {}).get("moving_accuracy"),
        }
        seg = e.get("priors", {}).get("segmentation")
        if seg:
            out[name].update(miou=seg["miou"], map=seg["map"], class_accuracy=seg["class_accuracy"])
        learned = e["runs"].get("full (learned priors)", {})
        if "agent" in learned:
            out[name]["learned_ate_rmse_m"] = learned["agent"]["ate_rmse_m"]
    return out
