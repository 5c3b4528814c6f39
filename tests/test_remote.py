"""Driving a served device from Python over the network (digital_clay.remote)."""

from __future__ import annotations

import time

import numpy as np
import pytest
import trimesh

from digital_clay import shapes
from digital_clay.remote import RemoteDevice, RemoteError
from digital_clay.server.process import ServerProcess


@pytest.fixture(scope="module")
def remote():
    with ServerProcess("--token", "t0ken", "--record-limit", "5") as server:
        yield RemoteDevice(server.url.split("?")[0], token="t0ken")


def test_a_remote_device_displays_a_shape_and_streams_it_back_in_si_units(remote):
    assert (remote.rows, remote.cols) == (5, 5) and remote.stroke_m == pytest.approx(0.048)
    target = remote.display(shapes.saddle(5, 5))
    assert target.shape == (5, 5) and np.allclose(target, shapes.saddle(5, 5), atol=1e-6)
    last = None
    for frame in remote.stream(rate_hz=30, seconds=15.0):
        last = frame
        if not frame["busy"] and np.max(np.abs(frame["heights_m"] - target)) < 0.75e-3:
            break
    assert np.max(np.abs(last["heights_m"] - target)) < 0.75e-3
    assert last["supply_pa"] > 1e5 and last["true_force_n"].shape == (5, 5)


def test_a_remote_press_reads_the_force_and_a_recording_comes_back(remote, tmp_path):
    remote.display(np.full((5, 5), 0.02), wait_s=30)
    assert not remote.telemetry()["busy"]
    with pytest.raises(ValueError, match="wait_s must be a finite number"):
        remote.display(np.full((5, 5), 0.02), wait_s=float("nan"))
    with pytest.raises(ValueError, match="wait_s must be a finite number"):
        remote.display(np.full((5, 5), 0.02), wait_s=True)
    remote.press((1, 3), depth_m=0.002)
    time.sleep(1.0)
    frame = remote.telemetry(pin=(1, 3))
    assert frame["contact"][3, 1] and frame["true_force_n"][3, 1] > 0.5
    assert abs(frame["force_n"][3, 1] - frame["true_force_n"][3, 1]) < 0.25
    remote.release()
    recording = remote.record(0.3)
    assert len(recording) > 100
    mesh = trimesh.load(remote.save_stl(tmp_path / "plane.stl"))
    assert mesh.is_watertight


def test_remote_refusals_carry_the_servers_message(remote):
    with pytest.raises(ValueError, match=r"shape \(5, 5\)"):
        remote.display(np.zeros((4, 4)))
    with pytest.raises(RemoteError) as refused:
        remote.display(np.full((5, 5), 0.1))
    assert refused.value.status == 400 and "[0, 48] mm" in refused.value.message
    with pytest.raises(RemoteError) as refused:
        remote.set_mode("levitate")
    assert "display, off" in refused.value.message
    with pytest.raises(RemoteError) as refused:
        RemoteDevice(remote.url, token="wrong")
    assert refused.value.status == 401


def test_a_remote_supply_setpoint_in_pascals(remote):
    from digital_clay.units import PSI

    remote.set_supply_pressure(16.0 * PSI, controller="thesis")
    deadline = time.monotonic() + 15
    while True:
        frame = remote.telemetry()
        if (frame["supply_target_pa"] == pytest.approx(16.0 * PSI, abs=10)
                and abs(frame["supply_pa"] - 16.0 * PSI) < PSI) or time.monotonic() > deadline:
            break
        time.sleep(0.1)
    assert frame["supply_target_pa"] == pytest.approx(16.0 * PSI, abs=10) and frame["supply_controller"] == "thesis"
    assert abs(frame["supply_pa"] - 16.0 * PSI) < PSI and frame["supply_lost"] is False
    with pytest.raises(RemoteError) as refused:
        remote.set_supply_pressure(50.0 * PSI)
    assert refused.value.status == 400 and "[12.00, 25.00] psi" in refused.value.message
    # A profile: held at 17 psi after a 0.2 s ramp.
    remote.set_supply_pressure(([0.0, 0.2], [16.0 * PSI, 17.0 * PSI]))
    deadline = time.monotonic() + 15
    while remote.telemetry()["supply_target_pa"] != pytest.approx(17.0 * PSI, abs=10) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert remote.telemetry()["supply_target_pa"] == pytest.approx(17.0 * PSI, abs=10)
    with pytest.raises(RemoteError) as refused:
        remote.set_supply_pressure(([0.0, 0.2], [16.0 * PSI, 30.0 * PSI]))
    assert refused.value.status == 400 and "profile_psi[1]" in refused.value.message
    remote.release_supply()
    deadline = time.monotonic() + 5
    while not np.isnan(remote.telemetry()["supply_target_pa"]) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert np.isnan(remote.telemetry()["supply_target_pa"])


def test_a_remote_haptic_mode_material_and_force_press(remote):
    mode = remote.set_haptic_mode("admittance", mass=0.03, passivity=True)
    assert mode["mode"] == "admittance" and mode["params"]["mass"] == 0.03 and mode["params"]["passivity"] is True
    material = remote.set_material("clay", region=(1, 1, 2, 2), yield_force=0.4)
    assert material["region"] == {"x": 1, "y": 1, "width": 2, "height": 2}
    assert remote.haptic()["regions"][-1]["params"]["yield_force"] == 0.4
    with pytest.raises(RemoteError) as refused:
        remote.set_haptic_mode("shaping", hold_s=-1)
    assert refused.value.status == 400 and "hold_s" in str(refused.value)
    assert remote.haptic()["mode"] == "admittance"  # the mode stays
    remote.set_haptic_mode("rigid")
    remote.press((2, 2), force_n=0.3)
    time.sleep(0.5)
    frame = remote.telemetry(pin=(2, 2))
    assert frame["finger"]["force_n"] == 0.3 and frame["true_force_n"][2, 2] == pytest.approx(0.3, abs=0.05)
    remote.release()
    with pytest.raises(RemoteError):
        remote.press((2, 2))
