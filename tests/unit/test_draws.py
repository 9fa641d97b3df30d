"""eval.draws: one sweep per draw of a setting, and their figures over the draws."""

from __future__ import annotations

import json

import pytest

from eval import draws as dr


def _sweep(rmse: list[float], ate: list[float], idf1: list[float]) -> dict:
    from eval.sweep import summarise

    rows = [
        {
            "sequence": f"runs/evalset/{sc}-s{i}",
            "scenario": sc,
            "ate_rmse_m": a,
            "target_rmse_m": t,
            "idf1": f,
            "frames_lost": 0,
            "target_budget": None,
        }
        for i, (sc, t, a, f) in enumerate(zip(["default", "default", "urban"], rmse, ate, idf1, strict=True))
    ]
    return summarise(rows)


def test_figures_over_draws_have_known_means_and_ranges():
    a = _sweep([0.2, 0.4, 1.0], [0.001, 0.003, 0.002], [0.9, 0.8, 0.7])
    b = _sweep([0.3, 0.4, 2.0], [0.001, 0.003, 0.002], [0.9, 0.9, 0.7])
    r = dr.summarise_draws({"0": a, "15": b})
    assert r["draws"]["0"]["median_target_rmse_m"] == pytest.approx(0.4)
    assert r["draws"]["15"]["mean_target_rmse_m"] == pytest.approx(0.9)
    o = r["over_draws"]
    assert o["median_target_rmse_m"] == pytest.approx({"mean": 0.4, "min": 0.4, "max": 0.4})
    assert o["mean_target_rmse_m"] == pytest.approx({"mean": (1.6 / 3 + 0.9) / 2, "min": 1.6 / 3, "max": 0.9})
    assert o["median_idf1"] == pytest.approx({"mean": 0.85, "min": 0.8, "max": 0.9})
    assert o["median_ate_mm"]["mean"] == pytest.approx(2.0)
    assert r["scenarios"]["default"] == pytest.approx({"mean": 0.325, "min": 0.3, "max": 0.35})
    assert r["scenarios"]["urban"] == pytest.approx({"mean": 1.5, "min": 1.0, "max": 2.0})
    s = r["sequences"]
    assert s["urban-s2"] == pytest.approx({"median": 1.5, "min": 1.0, "max": 2.0, "draws": 2})
    assert s["default-s1"] == pytest.approx({"median": 0.4, "min": 0.4, "max": 0.4, "draws": 2})


def test_draw_values_are_checked_before_any_work():
    assert dr.parse_draw("heading_phase_deg=0,7.5, 15") == ("heading_phase_deg", ["0", "7.5", "15"])
    with pytest.raises(ValueError, match="KEY=V1,V2"):
        dr.parse_draw("heading_phase_deg")
    with pytest.raises(ValueError, match="at least two values"):
        dr.parse_draw("heading_phase_deg=0")
    with pytest.raises(ValueError, match="given twice"):
        dr.parse_draw("heading_phase_deg=0,0")
    with pytest.raises(ValueError, match="not a SlamConfig field"):
        dr.parse_draw("no_such_field=1,2")
    with pytest.raises(ValueError, match="takes a number"):
        dr.parse_draw("heading_phase_deg=0,east")


def test_run_draws_writes_one_sweep_folder_per_draw_and_a_summary(tmp_path, monkeypatch):
    calls = []

    def fake(seqs, out, priors, settings):
        calls.append((str(out), priors, settings))
        t = 0.3 + settings["heading_phase_deg"] / 100
        return _sweep([t, t, t], [0.001] * 3, [0.9] * 3)

    monkeypatch.setattr(dr, "sweep", fake)
    res = dr.run_draws(["a", "b"], tmp_path, "heading_phase_deg", ["0", "15"], "gt", {"body_yaws": 8})
    assert [c[0] for c in calls] == [str(tmp_path / "heading_phase_deg=0"), str(tmp_path / "heading_phase_deg=15")]
    assert calls[1][2] == {"body_yaws": 8, "heading_phase_deg": 15.0}
    on_disk = json.loads((tmp_path / "draws.json").read_text())
    assert on_disk["over_draws"]["median_target_rmse_m"] == pytest.approx({"mean": 0.375, "min": 0.3, "max": 0.45})
    assert on_disk["settings"] == {"body_yaws": 8} and res["values"] == ["0", "15"]
    with pytest.raises(ValueError, match="also in --set"):
        dr.run_draws(["a"], tmp_path, "body_yaws", ["8", "12"], "gt", {"body_yaws": 8})
    calls.clear()
    with pytest.raises(ValueError, match="heading_phase_deg must be a finite angle"):
        dr.run_draws(["a"], tmp_path, "heading_phase_deg", ["0", "nan"], "gt")
    assert calls == []  # refused before the first draw ran


def test_main_refuses_a_missing_sequence(tmp_path, capsys):
    assert (
        dr.main(["--seqs", str(tmp_path / "none"), "--out", str(tmp_path / "o"), "--draw", "heading_phase_deg=0,15"])
        == 2
    )
    assert "not a sequence folder" in capsys.readouterr().err
