"""The benchmark report's summaries (eval/bench.py) on hand-made results."""

import numpy as np
import pytest

from eval.bench import PAPER, VARIANTS, markdown, run_bench, seed_summary


def _entry(name, ate, tgt, lost=0):
    run = {"agent": {"ate_rmse_m": ate, "frames_lost": lost}, "targets": {"rmse_m": tgt}}
    return {"scenario": name, "runs": {"full (GT priors)": run, "no IMU": run}}


def test_seed_summary_gives_median_and_range_per_scenario():
    res = {
        "scenarios": {
            "urban-s1": _entry("urban", 0.010, 0.5),
            "urban-s2": _entry("urban", 0.030, 2.0, lost=2),
            "urban-s3": _entry("urban", 0.020, 0.7),
            "convoy-s1": _entry("convoy", 0.005, None),
            "convoy-s2": _entry("convoy", 0.007, 0.4),
        }
    }
    lines = seed_summary(res)
    urban = next(line for line in lines if line.startswith("| urban |"))
    assert urban == "| urban | 3 | full (GT priors) | 0.020 (0.010-0.030) | 0.700 (0.500-2.000) | 2 |"
    convoy = next(line for line in lines if line.startswith("| convoy |"))
    assert "0.006 (0.005-0.007)" in convoy and "0.400 (0.400-0.400)" in convoy
    no_imu = [line for line in lines if "| no IMU |" in line]
    assert len(no_imu) == 2 and lines.index(no_imu[0]) > lines.index(urban)  # every row, in the report's order


def test_the_report_gives_each_rows_target_rmse_and_names_the_error_budget():
    def run(ate, tgt):
        return {
            "agent": {"ate_rmse_m": ate, "frames_lost": 0, "rpe_trans_m_per_m": 0.002},
            "targets": {"rmse_m": tgt, "moving_accuracy": 1.0, "idf1": 0.9},
            "timing": {"slam_fps": 11.0},
        }

    budget = "oracle target depth (error budget)"
    assert VARIANTS[budget][0] == "oracle:target-depth"  # the GT priors with the targets' true depth
    entry = {"scenario": "air-threat", "sequence": "runs/cache/air-threat-s2-x", "frames": 60, "reused": True}
    entry["runs"] = {"full (GT priors)": run(0.013, 0.999), budget: run(0.013, 0.317)}
    text = markdown({"scenarios": {"air-threat": entry}, "paper": PAPER, "seconds": 1.0})
    assert "| target RMSE (m) | SLAM frames/s |" in text
    assert "| full (GT priors) | 0.013 | 0.0020 | 0 | 0.999 | 11.0 |" in text
    assert f"| {budget} | 0.013 | 0.0020 | 0 | 0.317 | 11.0 |" in text
    assert "no fair run" in text


def test_seed_summary_is_empty_for_single_runs():
    assert seed_summary({"scenarios": {"default": _entry("default", 0.01, 0.3)}}) == []


def test_unknown_variants_are_named(tmp_path):
    with pytest.raises(ValueError, match="unknown variants.*choose from"):
        run_bench(["default"], tmp_path / "r", variants=["full"], cache=tmp_path / "c", progress=False)


def test_sweep_settings_are_slam_config_fields_with_json_values():
    from eval.sweep import parse_settings

    assert parse_settings(["imu_prior_sigma_deg=0.03", "gyro_bias=true", "backend=window"]) == {
        "imu_prior_sigma_deg": 0.03,
        "gyro_bias": True,
        "backend": "window",
    }
    with pytest.raises(ValueError, match="not a SlamConfig field"):
        parse_settings(["imu_sigma=1"])
    with pytest.raises(ValueError, match="KEY=VALUE"):
        parse_settings(["gyro_bias"])


def test_sweep_settings_take_the_fields_types_and_refuse_others():
    from eval.sweep import parse_settings

    # "False" had been the string "False", which is true: the run kept klt_refine on
    got = parse_settings(["klt_refine=False", "gyro_bias=on", "window=10", "max_depth_m=150", 'backend="window"'])
    assert got == {"klt_refine": False, "gyro_bias": True, "window": 10, "max_depth_m": 150.0, "backend": "window"}
    assert type(got["window"]) is int and type(got["max_depth_m"]) is float
    with pytest.raises(ValueError, match="klt_refine=maybe: klt_refine takes true or false"):
        parse_settings(["klt_refine=maybe"])
    with pytest.raises(ValueError, match="window=1.5: window takes an integer"):
        parse_settings(["window=1.5"])
    with pytest.raises(ValueError, match="max_depth_m=far: max_depth_m takes a number"):
        parse_settings(["max_depth_m=far"])


def test_a_sweep_summarises_the_target_rmse_per_scenario():
    from eval.sweep import summarise

    rows = [
        {"scenario": "default", "ate_rmse_m": 0.01, "target_rmse_m": 0.3},
        {"scenario": "air-threat", "ate_rmse_m": 0.03, "target_rmse_m": 1.0},
        {"scenario": "default", "ate_rmse_m": 0.02, "target_rmse_m": 0.5},
        {"scenario": "air-threat", "ate_rmse_m": 0.05, "target_rmse_m": 2.0},
        {"scenario": "air-threat", "ate_rmse_m": 0.04, "target_rmse_m": None},  # no target matched
        {"scenario": "static", "ate_rmse_m": 0.02, "target_rmse_m": None},
    ]
    s = summarise(rows)
    assert list(s["scenarios"]) == ["default", "air-threat", "static"]  # in the order first seen
    assert s["scenarios"]["default"] == {
        "sequences": 2,
        "median_target_rmse_m": 0.4,
        "mean_target_rmse_m": 0.4,
        "error_budget": None,  # no row has one
    }
    assert s["scenarios"]["air-threat"]["sequences"] == 3
    assert s["scenarios"]["air-threat"]["median_target_rmse_m"] == 1.5
    assert s["scenarios"]["static"]["median_target_rmse_m"] is None
    assert s["median_target_rmse_m"] == 0.75 and abs(s["mean_target_rmse_m"] - 0.95) < 1e-12
    assert s["median_ate_rmse_m"] == 0.025


def test_a_sweep_sums_the_error_budgets_of_its_sequences():
    from eval.sweep import summarise

    def part(rows, along, across):
        return {"rows": rows, "sq_along_m2": along, "sq_across_m2": across}

    rows = [
        {"scenario": "convoy", "ate_rmse_m": 0.01, "target_rmse_m": 0.5,
         "target_budget": {"moving_start": part(10, 30.0, 10.0), "parked_later": part(20, 0.0, 0.0)}},
        {"scenario": "convoy", "ate_rmse_m": 0.01, "target_rmse_m": 0.4,
         "target_budget": {"moving_start": part(6, 2.0, 6.0), "parked_later": part(20, 40.0, 8.0)}},
        {"scenario": "urban", "ate_rmse_m": 0.01, "target_rmse_m": None, "target_budget": None},
    ]  # fmt: skip
    s = summarise(rows)
    b = s["scenarios"]["convoy"]["error_budget"]
    assert b["moving_start"]["rows"] == 16
    assert b["moving_start"]["rmse_m"] == pytest.approx(np.sqrt(48.0 / 16))
    assert b["moving_start"]["along_rmse_m"] == pytest.approx(np.sqrt(32.0 / 16))
    assert b["moving_start"]["across_rmse_m"] == pytest.approx(np.sqrt(16.0 / 16))
    assert b["moving_start"]["share"] == pytest.approx(48.0 / 96.0)
    assert b["parked_later"]["share"] == pytest.approx(48.0 / 96.0)
    assert s["scenarios"]["urban"]["error_budget"] is None
    assert s["error_budget"] == b  # the only scenario with a budget


def test_slam_bench_refuses_a_wrong_setting_before_it_runs(tmp_path, capsys):
    from eval.slam_bench import main

    argv = ["--cache", str(tmp_path / "c"), "--out", str(tmp_path / "o"), "--quiet", "--set"]
    assert main([*argv, "stereo_disparity=64"]) == 2
    assert "stereo_disparity: not a SlamConfig field" in capsys.readouterr().err
    assert main([*argv, "imu=off"]) == 2
    assert "use --imu" in capsys.readouterr().err
    assert main([*argv, "stereo_disparities=40"]) == 2
    assert "multiple of 16" in capsys.readouterr().err
    assert not (tmp_path / "c").exists() and not (tmp_path / "o").exists()
