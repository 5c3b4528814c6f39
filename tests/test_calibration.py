"""The calibration table (docs/calibration.md): every behaviour a single pin can show, measured on
the twin with the thesis' protocol, printed beside the thesis value, within tolerance."""

from digital_clay.experiments import calibration


def test_calibration_table(tmp_path, capsys):
    metrics = calibration.run(tmp_path, seed=0, show_progress=False)
    with capsys.disabled():
        print("\n" + calibration.table(metrics))
    failed = [r["behaviour"] for r in metrics["rows"] if not r["ok"]]
    assert not failed, f"outside tolerance: {failed}"
    assert (tmp_path / "calibration.md").is_file() and (tmp_path / "bandwidth.png").is_file()


def test_calibration_holds_for_other_noise_seeds(tmp_path):
    """The calibration is a property of the device, not of one noise realisation."""
    metrics = calibration.run(tmp_path, seed=5, show_progress=False)
    assert metrics["all_ok"], [r for r in metrics["rows"] if not r["ok"]]
