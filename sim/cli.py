"""`bfm`: one CLI, one subcommand per verb. Heavy imports happen inside the commands."""

from __future__ import annotations

import argparse
import sys


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--size must be WIDTHxHEIGHT like 640x480, got {text!r}") from None
    return w, h


def cmd_generate(a: argparse.Namespace) -> int:
    from sim import config
    from sim.generate import generate

    overrides: dict = {}
    if a.frames is not None:
        overrides["frames"] = a.frames
    if a.size is not None:
        overrides["camera"] = {"width": a.size[0], "height": a.size[1]}
    cfg = config.load(a.scenario, overrides)
    s = generate(cfg, a.out, seed=a.seed, overwrite=a.overwrite, progress=not a.quiet)
    print(s.line())
    return 0


def cmd_scenarios(a: argparse.Namespace) -> int:
    from sim import config

    if a.fields:
        for name, typ, default, doc in config.describe_fields():
            print(f"{name:34s} {typ:6s} {default!s:22s} {doc}")
        return 0
    for name in config.preset_names():
        s = config.load(name)
        print(f"{s.name + '-v' + str(s.version):16s} {s.frames:5d} frames  {s.description}")
    return 0


def cmd_preview(a: argparse.Namespace) -> int:
    from sim.preview import preview

    sheet, video = preview(a.seq, fps=a.fps, video=not a.no_video)
    print(f"wrote {sheet}" + (f" and {video}" if video else ""))
    return 0


def cmd_eval(a: argparse.Namespace) -> int:
    from eval.evaluate import evaluate, format_report
    from sim.format import dumps_json

    if a.run is None and a.priors is None:
        raise ValueError(
            "nothing to score: give --run RUN (a SLAM run) and / or --priors NAME (priors of the sequence)"
        )
    r = evaluate(a.seq, a.run, a.priors)
    print(format_report(r))
    if a.json:
        from pathlib import Path

        Path(a.json).parent.mkdir(parents=True, exist_ok=True)
        Path(a.json).write_text(dumps_json(r))
        print(f"wrote {a.json}")
    return 0


def cmd_dataset(a: argparse.Namespace) -> int:
    from sim.dataset import build

    r = build(
        a.out,
        a.scenarios,
        a.sequences,
        a.frames,
        a.size,
        a.val,
        a.test,
        a.seed_base,
        a.modalities,
        progress=not a.quiet,
    )
    print(
        f"dataset {r['out']}: {r['sequences']} sequences ({r['counts']}), {r['made']} generated, "
        f"{r['kept']} already there, {r['seconds']:.0f} s"
    )
    return 0


def cmd_train_seg(a: argparse.Namespace) -> int:
    from eval.evaluate import score_segmenter
    from perception.segmentation.infer import SINGLE_PASS, Segmenter
    from perception.segmentation.train import TrainConfig, train
    from sim.dataset import sequences_of

    cfg = TrainConfig(
        preset=a.preset,
        data=str(a.data),
        steps=a.steps,
        batch=a.batch,
        lr=a.lr,
        seed=a.seed,
        threads=a.threads,
        init=a.init or "",
    )
    val = sequences_of(a.data, "val")

    def validate(model) -> dict:
        # the detector alone, one pass, as its earlier runs were scored
        seg = Segmenter(model=model, typer=None, refiner=None, **SINGLE_PASS)
        r = score_segmenter(seg, val, max_frames=a.val_frames)
        return {k: r[k] for k in ("map", "map50", "class_accuracy", "miou", "recall", "precision", "frames_scored")}

    r = train(
        cfg,
        sequences_of(a.data, "train"),
        a.out,
        resume=a.resume,
        validate=validate if a.val_frames else None,
        progress=not a.quiet,
    )
    print(f"trained {r['step']} steps in {r['seconds']:.0f} s, last loss {r['loss']:.3f}; weights {a.out}/model.pt")
    if r["val"]:
        print("validation: " + ", ".join(f"{k} {v:.3f}" for k, v in r["val"].items() if isinstance(v, float)))
    return 0


def cmd_priors(a: argparse.Namespace) -> int:
    from pathlib import Path

    weights = None if a.seg_weights == "none" else (a.seg_weights or None)
    if weights is None and a.seg_weights != "none":
        from perception.priors import DEFAULT_SEG_WEIGHTS

        weights = DEFAULT_SEG_WEIGHTS
    if weights is not None and not Path(weights).exists():
        raise ValueError(
            f"segmentation weights {weights} do not exist; train them with `bfm train-seg`, "
            "or pass --seg-weights none for flow and stereo only"
        )
    from perception.stereo.sgm import SGMParams

    try:  # before the model loads and any priors of that name are replaced
        stereo = SGMParams(num_disparities=a.stereo_disparities, pad_left=a.stereo_pad_left)
    except ValueError as e:
        raise ValueError(f"--stereo-disparities: {e}") from None
    if a.serve:
        from perception.priors import PriorsComputer, sequence_frames
        from perception.protocol import parse_address, serve
        from sim.format import Sequence

        seq = Sequence(a.seq)
        parse_address(a.serve)
        computer = PriorsComputer(
            seq.meta.K, seq.meta.baseline_m, weights, a.flow, flow_weights=a.flow_weights, stereo_params=stereo
        )

        def frames(start: int):
            for fp in sequence_frames(seq, computer):
                if fp.frame >= start:
                    yield fp

        print(f"serving priors of {a.seq} on {a.serve} (Ctrl-C to stop)", flush=True)
        n = serve(frames, seq.n, (seq.meta.width, seq.meta.height), a.serve, max_clients=a.clients)
        print(f"served {n} client(s)")
        return 0
    from perception.priors import compute_priors

    r = compute_priors(
        a.seq,
        a.name,
        weights,
        a.flow,
        overwrite=a.overwrite,
        progress=not a.quiet,
        flow_weights=a.flow_weights,
        stereo_params=stereo,
    )
    ms = ", ".join(f"{k} {v:.1f}" for k, v in r["timing_ms_per_frame"].items())
    print(f"wrote {r['root']}: {r['frames']} frames; ms/frame: {ms}")
    return 0


def cmd_train_flow(a: argparse.Namespace) -> int:
    from perception.flow.raft import train_flow
    from sim.dataset import sequences_of

    r = train_flow(
        sequences_of(a.data, "train"),
        a.out,
        steps=a.steps,
        batch=a.batch,
        lr=a.lr,
        arch=a.arch,
        resume=a.resume,
        progress=not a.quiet,
    )
    print(f"\ntrained {r['step']} steps in {r['seconds']:.0f} s, last loss {r['loss']:.3f}; weights {a.out}/model.pt")
    return 0


def cmd_slam(a: argparse.Namespace) -> int:
    from eval.sweep import parse_settings
    from perception.slam.system import SlamConfig, run_slam

    kw = dict(
        mode=a.mode,
        imu=a.imu,
        use_flow=not a.no_flow,
        use_masks=not a.no_masks,
        backend=a.backend,
        object_motion=a.object_motion,
        object_stereo=not a.no_object_stereo,
        stereo_subpixel=not a.no_subpixel,
        klt_refine=not a.no_klt,
        klt_warp=not a.no_klt_warp,
        point_stereo=not a.no_point_stereo,
        inlier_sigmas=0.0 if a.no_robust_inliers else SlamConfig.inlier_sigmas,
        gyro_bias=not a.no_gyro_bias,
        **({"body_templates": ""} if a.no_body_fit else {}),
        # not given: SlamConfig's own default (one place says it)
        **{
            field: value
            for field, value in (
                ("far_depth_m", a.far_depth),
                ("max_target_range_m", a.max_target_range),
                ("min_detection_score", a.min_score),
                ("target_lag", a.target_lag),
                ("reid_frames", a.reid_frames),
                ("min_target_px", a.min_target_px),
                ("mask_margin_px", a.mask_margin),
            )
            if value is not None
        },
    )
    cfg = SlamConfig(**{**kw, **parse_settings(a.set)})  # --set has the last word
    r = run_slam(a.seq, a.out, a.priors, cfg, progress=not a.quiet, overwrite=a.overwrite, feed=a.feed)
    ms = r["timing"]["per_stage_ms"]
    print(
        f"wrote {a.out}: {r['frames']} frames, {r['frames_lost']} lost, {r['timing']['slam_fps']:.1f} frames/s "
        f"(ms/frame: " + ", ".join(f"{k} {v:.1f}" for k, v in ms.items()) + ")"
    )
    return 0


def cmd_bench(a: argparse.Namespace) -> int:
    from eval.bench import DEFAULT_VOCABULARY, run_bench, summary_json

    r = run_bench(
        a.scenarios,
        a.out,
        a.frames,
        a.seg_weights,
        a.cache,
        progress=not a.quiet,
        vocabulary=a.vocabulary or DEFAULT_VOCABULARY,
        variants=a.variants,
        seeds=a.seeds,
        orbslam3_runs=a.orbslam3_runs,
    )
    for name, s in summary_json(r).items():
        print(f"{name}: " + ", ".join(f"{k} {v:.3f}" if isinstance(v, float) else f"{k} {v}" for k, v in s.items()))
    print(f"report: {a.out}/report.md ({r['seconds']:.0f} s)")
    return 0


def cmd_baseline(a: argparse.Namespace) -> int:
    from eval.baselines import orbslam3

    r = orbslam3.run(a.seq, a.out, a.vocabulary)
    print(
        f"wrote {a.out}: {r['frames']} frames, {r['frames_lost']} without a valid pose, "
        f"{r['timing']['slam_fps']:.1f} frames/s"
    )
    return 0


def cmd_run(a: argparse.Namespace) -> int:
    from eval.closedloop import run_closed_loop
    from perception.slam.system import SlamConfig
    from sim.policies import parse_waypoints

    wp = parse_waypoints(a.waypoints) if a.waypoints else None
    seg = None if a.seg_weights in (None, "") else a.seg_weights
    r = run_closed_loop(
        a.scenario,
        a.policy,
        a.out,
        a.steps,
        a.seed,
        a.priors,
        SlamConfig(mode=a.mode, imu=a.imu),
        a.size,
        wp,
        seg,
        a.feed,
        a.overwrite,
        progress=not a.quiet,
    )
    ep = r["closed_loop"]
    end = "terminated" if ep["terminated"] else "time limit"
    print(
        f"wrote {a.out} (+ {a.out}/sequence): {ep['steps']} steps ({end}), reward {ep['reward']:.1f}, "
        f"{len(ep['targets_localised'])} targets localised ({len(ep['targets_seen'])} seen), "
        f"{r['frames_lost']} frames lost, "
        f"{ep['loop_steps_per_s']:.2f} steps/s; score it: bfm eval --seq {a.out}/sequence --run {a.out}"
    )
    return 0


def cmd_view(a: argparse.Namespace) -> int:
    from perception.view import make_server

    srv = make_server(a.port, a.feed, a.host)
    print(f"bfm view: http://{a.host}:{srv.server_address[1]}/ (relaying {a.feed}; Ctrl-C to stop)", flush=True)
    try:
        srv.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        srv.server_close()
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="bfm", description="battlefield metaverse testbed")
    sub = p.add_subparsers(dest="verb", required=True)
    g = sub.add_parser("generate", help="simulate a scenario and write one labelled sequence")
    g.add_argument("--scenario", required=True, help="preset name (see `bfm scenarios`) or a YAML path")
    g.add_argument("--out", required=True, help="sequence folder to write")
    g.add_argument("--frames", type=int, help="number of frames (overrides the scenario)")
    g.add_argument("--seed", type=int, help="seed (default: the scenario's)")
    g.add_argument("--size", type=_size, help="image size WxH, e.g. 640x480")
    g.add_argument("--overwrite", action="store_true", help="replace a sequence already in --out")
    g.add_argument("--quiet", action="store_true", help="no progress bar")
    g.set_defaults(fn=cmd_generate)
    s = sub.add_parser("scenarios", help="list the scenario presets")
    s.add_argument("--fields", action="store_true", help="list every scenario field with its default")
    s.set_defaults(fn=cmd_scenarios)
    v = sub.add_parser("preview", help="contact sheet PNG and MP4 of a sequence")
    v.add_argument("seq", help="sequence folder")
    v.add_argument("--fps", type=float, default=None, help="video frame rate (default: the camera's)")
    v.add_argument("--no-video", action="store_true", help="only the contact sheet")
    v.set_defaults(fn=cmd_preview)
    d = sub.add_parser("dataset", help="train / val / test sequences from disjoint seeds (resumable)")
    d.add_argument("--scenarios", nargs="+", default=["train"], help="presets or YAML paths, used in turn")
    d.add_argument("--sequences", type=int, required=True, help="number of sequences over all splits")
    d.add_argument("--out", required=True, help="dataset folder")
    d.add_argument("--frames", type=int, help="frames per sequence (overrides the scenarios)")
    d.add_argument("--size", type=_size, help="image size WxH")
    d.add_argument("--val", type=float, default=0.1, help="share of sequences for validation")
    d.add_argument("--test", type=float, default=0.1, help="share of sequences for the test split")
    d.add_argument("--seed-base", type=int, default=1000, help="first seed of the training split")
    d.add_argument("--modalities", choices=["seg", "full"], default="seg", help="what each sequence holds")
    d.add_argument("--quiet", action="store_true")
    d.set_defaults(fn=cmd_dataset)
    t = sub.add_parser("train-seg", help="train Mask R-CNN from scratch on a dataset (checkpointed, resumable)")
    t.add_argument("--data", required=True, help="dataset folder of `bfm dataset`")
    t.add_argument("--preset", default="cpu-small", choices=["cpu-small", "resnet50", "resnet101"])
    t.add_argument("--out", required=True, help="training run folder")
    t.add_argument("--steps", type=int, default=2000, help="total optimiser steps (may grow on --resume)")
    t.add_argument("--batch", type=int, default=4)
    t.add_argument("--lr", type=float, default=1e-3)
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--threads", type=int, default=0, help="torch CPU threads (0 = default)")
    t.add_argument("--val-frames", type=int, default=40, help="validation frames per epoch (0 = none)")
    t.add_argument("--resume", action="store_true", help="continue the run in --out")
    t.add_argument("--init", help="start from these weights (e.g. the shipped assets/models/seg-cpu-small.pt)")
    t.add_argument("--quiet", action="store_true")
    t.set_defaults(fn=cmd_train_seg)
    pr = sub.add_parser("priors", help="instance segmentation, optical flow and stereo depth of a sequence")
    pr.add_argument("--seq", required=True, help="sequence folder")
    pr.add_argument("--name", default="default", help="write to SEQ/priors/NAME")
    pr.add_argument("--seg-weights", help="Mask R-CNN weights (default: the shipped CPU model; 'none' to skip)")
    pr.add_argument("--flow", choices=["dis", "raft"], default="dis")
    pr.add_argument("--flow-weights", help="RAFT weights (for --flow raft)")
    pr.add_argument("--serve", metavar="HOST:PORT", help="stream the priors over TCP instead of writing files")
    pr.add_argument("--clients", type=int, default=None, help="with --serve: stop after this many clients")
    pr.add_argument("--overwrite", action="store_true", help="replace priors of the same name")
    pr.add_argument("--stereo-disparities", type=int, default=96, help="SGM's disparity range, px (a multiple of 16)")
    pr.add_argument(
        "--stereo-pad-left",
        action="store_true",
        help="SGM depth up to the image's left edge (as `bfm slam --set stereo_pad_left=true`)",
    )
    pr.add_argument("--quiet", action="store_true")
    pr.set_defaults(fn=cmd_priors)
    tf = sub.add_parser("train-flow", help="train RAFT on the simulator's ground-truth flow (resumable)")
    tf.add_argument("--data", required=True, help="dataset of `bfm dataset --modalities full`")
    tf.add_argument("--out", required=True)
    tf.add_argument("--arch", choices=["raft_small", "raft_large"], default="raft_small")
    tf.add_argument("--steps", type=int, default=1000)
    tf.add_argument("--batch", type=int, default=2)
    tf.add_argument("--lr", type=float, default=4e-4)
    tf.add_argument("--resume", action="store_true")
    tf.add_argument("--quiet", action="store_true")
    tf.set_defaults(fn=cmd_train_flow)
    sl = sub.add_parser("slam", help="dynamic visual-inertial SLAM over a sequence")
    sl.add_argument("--seq", required=True)
    sl.add_argument("--out", required=True, help="run folder")
    sl.add_argument(
        "--priors",
        default="gt",
        help="gt (GT masks + flow), a priors name, socket:HOST:PORT, or an error-budget oracle, never a fair "
        "comparison: oracle:target-depth|parked-heading|target-depth+parked-heading (the GT priors and the true "
        "depth inside the targets' masks, or the true heading of the parked ones)",
    )
    sl.add_argument("--mode", choices=["full", "static"], default="full")
    sl.add_argument(
        "--imu", choices=["loose", "tight", "off"], default="loose", help="IMU coupling (tight: in the window)"
    )
    sl.add_argument(
        "--backend",
        choices=["none", "window"],
        default="none",
        help="GTSAM sliding window over 15 frames (opt-in, see perception/slam/backend.py)",
    )
    sl.add_argument(
        "--object-motion", action="store_true", help="fuse each moving target's SE(3) motion velocity (opt-in)"
    )
    sl.add_argument("--no-flow", action="store_true", help="ablation: descriptor matching instead of flow")
    sl.add_argument("--no-masks", action="store_true", help="ablation: no instance masks (no targets)")
    sl.add_argument(
        "--no-object-stereo", action="store_true", help="ablation: targets' depth from SGM, not a plane per mask"
    )
    sl.add_argument(
        "--no-body-fit", action="store_true", help="ablation: targets' centres from the visible points, no body model"
    )
    sl.add_argument("--target-lag", type=int, metavar="N", help="frames the map's target states are smoothed (0 = off)")
    sl.add_argument("--reid-frames", type=int, metavar="N", help="how long a lost target's track may be taken up again")
    sl.add_argument("--min-target-px", type=int, metavar="N", help="smallest mask that gives a target a position")
    sl.add_argument("--mask-margin", type=int, metavar="PX", help="keypoints this near a mask are not background")
    sl.add_argument(
        "--far-depth",
        type=float,
        metavar="M",
        help="where under 45 static points lie within 60 m, those this near join the pose (default 200; 60: never)",
    )
    sl.add_argument(
        "--max-target-range",
        type=float,
        metavar="M",
        help="farther targets are tracked, not reported (default 150: stereo depth errs by metres there; 0: no limit)",
    )
    sl.add_argument(
        "--min-score",
        type=float,
        metavar="S",
        help="detections of the priors below this score make no target and their pixels no static points "
        "(default: SlamConfig.min_detection_score; 0: every detection)",
    )
    sl.add_argument(
        "--set",
        nargs="+",
        default=[],
        metavar="KEY=VALUE",
        help="any SlamConfig field (perception/slam/system.py), JSON values, after the flags above: "
        "--set research_growth=2 gyro_bias_rot_scale=1",
    )
    sl.add_argument(
        "--no-subpixel", action="store_true", help="ablation: SGM's own disparities, not the learned sub-pixel table"
    )
    sl.add_argument(
        "--no-klt", action="store_true", help="ablation: flow-guided matches where the flow puts them, no LK refinement"
    )
    sl.add_argument(
        "--no-klt-warp", action="store_true", help="ablation: LK on square windows, not through the flow's warp"
    )
    sl.add_argument(
        "--no-point-stereo", action="store_true", help="ablation: keypoint depth from the depth map's pixel alone"
    )
    sl.add_argument(
        "--no-robust-inliers", action="store_true", help="ablation: the pose's inliers by the RANSAC threshold alone"
    )
    sl.add_argument(
        "--no-gyro-bias",
        action="store_true",
        help="ablation (loose IMU mode): no gyro bias estimated from the visual rotations",
    )
    sl.add_argument("--feed", metavar="HOST:PORT", help="publish a JSON line per frame to local subscribers")
    sl.add_argument("--overwrite", action="store_true")
    sl.add_argument("--quiet", action="store_true")
    sl.set_defaults(fn=cmd_slam)
    b = sub.add_parser("bench", help="the main job: sequences, priors, SLAM and baselines, scores, report")
    b.add_argument("--scenarios", nargs="+", default=["default"])
    b.add_argument("--out", default="runs/bench/report", help="report folder")
    b.add_argument("--frames", type=int, help="frames per scenario (overrides the presets)")
    b.add_argument("--seg-weights", help="segmentation weights (default: the shipped model, when present)")
    b.add_argument("--cache", default="runs/cache", help="where generated sequences are kept and reused")
    b.add_argument("--seeds", type=int, nargs="+", help="run each scenario once per seed (medians over them)")
    b.add_argument(
        "--variants", nargs="+", metavar="NAME", help="SLAM rows to run (default all; names as in the report)"
    )
    b.add_argument("--orbslam3-runs", type=int, default=3, metavar="N", help="ORB-SLAM3 repeats (0 = none)")
    b.add_argument("--vocabulary", help="ORB vocabulary for the ORB-SLAM3 row (default: ../shared/orb_vocabulary)")
    b.add_argument("--quiet", action="store_true")
    b.set_defaults(fn=cmd_bench)
    bl = sub.add_parser("baseline", help="external baselines (ORB-SLAM3 stereo through pyorbslam3)")
    bl.add_argument("name", choices=["orbslam3"])
    bl.add_argument("--seq", required=True)
    bl.add_argument("--out", required=True)
    bl.add_argument("--vocabulary", required=True, help="ORB vocabulary (.txt or .txt.gz)")
    bl.set_defaults(fn=cmd_baseline)
    rn = sub.add_parser("run", help="closed loop: a policy drives the agent on the online SLAM output")
    rn.add_argument("--scenario", required=True, help="preset name or YAML path")
    rn.add_argument("--policy", required=True, choices=["patrol", "waypoints", "track"])
    rn.add_argument("--out", required=True, help="run folder (the sequence lived through goes to OUT/sequence)")
    rn.add_argument("--steps", type=int, help="steps of the episode (default: the scenario's frames - 1)")
    rn.add_argument("--seed", type=int, default=0, help="episode seed (reset(seed=...))")
    rn.add_argument("--priors", choices=["learned", "gt"], default="learned", help="online priors")
    rn.add_argument("--seg-weights", help="segmentation weights for learned priors (default: the shipped model)")
    rn.add_argument("--waypoints", help="for --policy waypoints: X,Y;X,Y;... in map metres")
    rn.add_argument("--mode", choices=["full", "static"], default="full")
    rn.add_argument("--imu", choices=["loose", "tight", "off"], default="loose")
    rn.add_argument("--size", type=_size, help="image size WxH (default: the scenario's)")
    rn.add_argument("--feed", metavar="HOST:PORT", help="publish a JSON line per frame to local subscribers")
    rn.add_argument("--overwrite", action="store_true", help="replace a run already in --out")
    rn.add_argument("--quiet", action="store_true")
    rn.set_defaults(fn=cmd_run)
    vw = sub.add_parser("view", help="a local web page drawing the live feed of `bfm slam --feed`")
    vw.add_argument("--port", type=int, default=8765)
    vw.add_argument("--host", default="127.0.0.1")
    vw.add_argument("--feed", default="127.0.0.1:5600", help="the HOST:PORT given to `bfm slam --feed`")
    vw.set_defaults(fn=cmd_view)
    e = sub.add_parser("eval", help="score priors and / or a SLAM run against the sequence's ground truth")
    e.add_argument("--seq", required=True, help="sequence folder (the ground truth)")
    e.add_argument("--run", help="run folder of `bfm slam` (trajectory.tum, targets.csv, run.json)")
    e.add_argument("--priors", help="name of priors under SEQ/priors/ to score")
    e.add_argument("--json", help="also write the report as JSON here")
    e.set_defaults(fn=cmd_eval)
    return p


def main(argv: list[str] | None = None) -> int:
    from sim.config import ConfigError
    from sim.format import FormatError

    args = build_parser().parse_args(argv)
    try:
        return args.fn(args)
    except (ConfigError, FormatError, ValueError, RuntimeError, OSError) as e:
        print(f"bfm {args.verb}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
