"""Device files from Python: loading, and clear errors for bad files."""

import pytest

import digital_clay
from digital_clay._devices import device_path

TEXT = device_path("gt-5x5").read_text()


def write(tmp_path, text):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    return path


def test_parameters_are_visible_from_python():
    params = digital_clay.load_device("gt-5x5")
    assert params["pin"]["mass_kg"] == 0.01445
    assert params["supply"]["supply_pressure_pa"] == pytest.approx(172.4e3)
    dev = digital_clay.Device.simulated()
    assert dev.params == params
    assert len(dev.pin_models) == 1 and dev.pin_models[0]["k_supply"] > 0


@pytest.mark.parametrize("old, new, words", [
    ("mass_kg = 0.01445", "mass_kg = 0.01445\nmass_g = 14.45", ["mass_g"]),
    ("mass_kg = 0.01445", "", ["mass_kg"]),
    ("mass_kg = 0.01445", "mass_kg = 50.0", ["pin.mass_kg", "50", "<= value <= 10"]),
    ("\nclosing_delay_s = 0.5e-3", "\nclosing_delay_s = -1e-3", ["valve.closing_delay_s", "-0.001"]),
    ("adc_bits = 12", "adc_bits = \"twelve\"", ["adc_bits"]),
])
def test_bad_files_name_the_key(tmp_path, old, new, words):
    assert old in TEXT
    path = write(tmp_path, TEXT.replace(old, new, 1))
    with pytest.raises(ValueError) as err:
        digital_clay.load_device(path)
    for word in words:
        assert word in str(err.value), str(err.value)
    with pytest.raises(ValueError):
        digital_clay.Device.simulated(device=str(path))


def test_missing_and_unknown_devices():
    with pytest.raises(FileNotFoundError):
        digital_clay.load_device("/nonexistent/device.toml")
    with pytest.raises(ValueError, match="known devices: .*gt-5x5"):
        digital_clay.load_device("no-such-device")
