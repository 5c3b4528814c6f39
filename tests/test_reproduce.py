"""`dclay reproduce ch3`: the report, its numbers, and the estimator that beats the LAE."""

import json
import subprocess
import sys
from pathlib import Path

DCLAY = Path(sys.executable).with_name("dclay")


def test_reproduce_ch3(tmp_path):
    out = tmp_path / "ch3"
    subprocess.run([str(DCLAY), "reproduce", "ch3", "--out", str(out), "--quiet"], check=True, timeout=600)
    report = (out / "report.md").read_text()
    metrics = json.loads((out / "metrics.json").read_text())
    for figure in ("fig3_estimators.png", "fig3_8_3_9_displacement.png", "fig3_11_3_13_velocity.png"):
        assert (out / figure).is_file() and figure in report
    est = metrics["estimators"]
    assert set(est) == {"difference", "abg", "lae", "kalman"}
    # The new estimator beats the LAE: lower error overall and at low speed, with no more lag.
    assert est["kalman"]["rms_mm_s"] < est["lae"]["rms_mm_s"]
    assert est["kalman"]["rms_low_speed_mm_s"] < est["lae"]["rms_low_speed_mm_s"]
    assert est["kalman"]["lag_ms"] <= est["lae"]["lag_ms"]
    # The report either shows the thesis' order or explains the disagreement with the sweep.
    thesis = ["lae", "abg", "difference"]
    twin = [n for n in metrics["estimator_ranking"] if n in thesis]
    assert twin == thesis or "LAE ω_b / 2π" in report
    assert metrics["displacement"]["square"]["rise_time_s"] > 0
    assert len(metrics["velocity"]) == 5


def test_reproduce_ch4(tmp_path):
    out = tmp_path / "ch4"
    subprocess.run([str(DCLAY), "reproduce", "ch4", "--out", str(out), "--quiet"], check=True, timeout=600)
    metrics = json.loads((out / "metrics.json").read_text())
    assert 6 <= metrics["bandwidth_hz"]["twin"] <= 10
    ident = metrics["identification"]
    assert ident["cost_after"] < 0.05 * ident["cost_before"]
    for shape in ("sine", "square"):
        rows = metrics["model_comparison"][shape]
        assert rows["fitted"]["rms_mm_s"] <= rows["initial"]["rms_mm_s"]
    report = (out / "report.md").read_text()
    assert "fig4_2_bode.png" in report and (out / "fig4_2_bode.png").is_file()


def test_reproduce_ch5(tmp_path):
    out = tmp_path / "ch5"
    subprocess.run([str(DCLAY), "reproduce", "ch5", "--out", str(out), "--quiet"], check=True, timeout=600)
    metrics = json.loads((out / "metrics.json").read_text())
    overall = metrics["overall_rms_n"]
    # The estimator beyond the thesis beats both of the thesis' observers.
    assert overall["ekf"] < overall["pio"] and overall["ekf"] < overall["dob"]
    assert overall["ekf"] < 0.2
    assert set(metrics["errors"]) == {"spring sine", "interaction 1", "interaction 2", "interaction 3"}
    assert "fig5_26_dob_pio.png" in (out / "report.md").read_text()


def test_reproduce_ch7_surface(tmp_path):
    out = tmp_path / "ch7"
    # --quick: the 100×100 refresh (some 2 min) is the report's, not every test run's.
    subprocess.run([str(DCLAY), "reproduce", "ch7-surface", "--out", str(out), "--quiet", "--quick"], check=True,
                   timeout=600)
    results = json.loads((out / "metrics.json").read_text())["results"]
    for shape in ("random", "sphere cap", "saddle", "ramp", "checkerboard"):
        assert results[f"{shape}/grouped"]["seconds"] < results[f"{shape}/column"]["seconds"], shape
        assert results[f"{shape}/grouped"]["max_error_true_mm"] <= 0.5
    assert (out / "frames.png").is_file()
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["steady_state"]["false_contacts"] == 0 and metrics["steady_state"]["seconds"] >= 3600
    # An hour on: the shape kept within ±0.5 mm by maintenance passes, lost without them.
    assert metrics["steady_state"]["max_drift_mm"] < 0.5 and metrics["steady_state"]["maintenances"] > 0
    assert metrics["steady_state_without_maintenance"]["max_drift_mm"] > 1.0
    # Every schedule against the volume bound, which none beats; the scaling table; the
    # animations; the per-pin-valve alternative faster on every shape.
    for key, r in results.items():
        assert r["bound_ratio"] > 1.0 and r["pins_against_direction"] >= 0, key
    assert [r["n"] for r in metrics["scaling"]] == [5, 10, 20, 30]
    assert all(r["ratio"] > 1.0 for r in metrics["scaling"])
    assert [r["shape"] for r in metrics["shapes_at_scale"]] == ["random", "image"]
    assert all(r["ratio"] > 1.0 and r["max_error_mm"] < 1.0 for r in metrics["shapes_at_scale"])
    assert {r["content"] for r in metrics["moving_shapes"]} == {"travelling wave", "pulsing cap", "turning saddle"}
    for shape, r in metrics["per_pin"]["refresh"].items():
        assert r["seconds"] < results[f"{shape}/grouped"]["seconds"] and r["max_error_true_mm"] <= 0.5, shape
    report = (out / "report.md").read_text()
    for section in ("Against the physical limit", "A shape that keeps", "Moving shapes", "per-pin-valve"):
        assert section in report, section
    assert metrics["hot_area"]["latency_s"] is not None and metrics["hot_area"]["latency_s"] < 0.1
    assert metrics["hot_area"]["released"]


def test_reproduce_ch6(tmp_path):
    out = tmp_path / "ch6"
    subprocess.run([str(DCLAY), "reproduce", "ch6", "--out", str(out), "--quiet"], check=True, timeout=600)
    metrics = json.loads((out / "metrics.json").read_text())
    report = (out / "report.md").read_text()
    for figure in ("fig6_6_flow_duty.png", "fig6_15_6_18_ripple.png", "fig6_20_6_21_steps.png",
                   "fig6_22_6_24_sines.png", "fig6_refresh_disturbance.png"):
        assert (out / figure).is_file() and figure in report
    # Both controllers side by side on every step and sine, and the sweep as a table.
    for controller in ("thesis", "default"):
        assert set(metrics["steps"][controller]) == {"15", "18", "21", "23"}
        assert set(metrics["sines"][controller]) == {"1", "4"}
    assert len(metrics["robustness"]) == 10 and "Robustness" in report
    assert metrics["ripple"]["with damper"]["true_ripple_psi"] < metrics["ripple"]["without damper"]["true_ripple_psi"]
    assert metrics["pump_loss"]["reported"]


def test_reproduce_ch7_haptics(tmp_path):
    out = tmp_path / "ch7h"
    subprocess.run([str(DCLAY), "reproduce", "ch7", "--out", str(out), "--quiet"], check=True, timeout=600)
    report = (out / "report.md").read_text()
    metrics = json.loads((out / "metrics.json").read_text())
    for figure in ("fig7_1_7_3_admittance.png", "fig7_4_7_7_impedance.png", "fig7_materials.png",
                   "fig7_z_width.png", "fig7_moulding.png"):
        assert (out / figure).is_file() and figure in report
    assert (out / "moulded.stl").stat().st_size > 84
    # Admittance renders its spring within 15 % where it is held, and ours is the smooth one.
    for k in ("15_n_per_m", "60_n_per_m"):
        assert abs(metrics["admittance"][k]["ours"]["secant_n_per_m"] / float(k.split("_")[0]) - 1) < 0.15
    assert all(r <= 0.25 for r in metrics["admittance_ripple_ratio_ours_to_thesis"].values())
    # Impedance at 30 N/m (ours, slow) within 15 %; 300 N/m held within 15 % too.
    assert abs(metrics["impedance_30_n_per_m"]["slow"]["default"]["secant_n_per_m"] / 30 - 1) < 0.15
    assert abs(metrics["impedance_300_n_per_m"]["secant_n_per_m"] / 300 - 1) < 0.15
    # Every material and every Z-width case ran; the stiffest stable rendering is at least 300 N/m.
    assert set(metrics["materials"]) == {"elastic", "viscous", "plastic", "clay", "creep", "buckling"}
    assert metrics["materials"]["plastic"]["permanent_set_m"] > 1e-3
    assert metrics["materials"]["elastic"]["permanent_set_m"] < 0.5e-3
    assert metrics["materials"]["clay"]["neighbours_change_m"] > 1e-3
    assert metrics["z_width_summary"]["impedance"]["stiffest_stable_n_per_m"] >= 300
    assert metrics["z_width_summary"]["admittance"]["stiffest_stable_n_per_m"] >= 300
    # The moulded cross: every touched pin kept a dent, the rest stayed.
    assert all(d > 2e-3 for d in metrics["moulding"]["dent_depth_m"].values())
    assert metrics["moulding"]["untouched_max_change_m"] < 1e-3
    assert len(metrics["model_error"]) == 9
    # Rigid: where every pin gives way against the push the mode states, and back after.
    rigid = metrics["rigid"]["own twin"]
    assert "## Rigid" in report and rigid["gives_way_over_stated"]["median"] >= 1.3
    assert rigid["off_shape_after_m"]["max"] <= 0.5e-3
