"""The haptic level through the Python API: modes and materials, their checks, and what a hand
feels on the twin (thesis ch. 7). The chapter's numbers are in `dclay reproduce ch7`."""

import math

import numpy as np
import pytest

import digital_clay as dc
from digital_clay import haptics
from digital_clay.experiments import ch7


def displayed(rows=1, cols=1, height=ch7.REST_M, **kw):
    dev = dc.Device.simulated(rows=rows, cols=cols, seed=0, **kw)
    dev.display(np.full((rows, cols), height))
    dev.run(0.2)
    return dev


def test_the_catalog_lists_every_mode_and_material_with_units_and_ranges():
    assert set(haptics.MODES) == {"rigid", "admittance", "impedance", "shaping"}
    assert set(haptics.MATERIALS) == {"elastic", "viscous", "plastic", "clay", "creep", "buckling"}
    for kind in (*haptics.MODES.values(), *haptics.MATERIALS.values()):
        assert kind["doc"]
        for p in kind["params"]:
            assert p["unit"] and p["min"] <= p["default"] <= p["max"], p


@pytest.mark.parametrize("call, message", [
    (lambda d: d.set_mode("fluid"), "unknown mode 'fluid'; modes: rigid, admittance"),
    (lambda d: d.set_mode("impedance", stiffness=-5.0), "stiffness = -5 is not allowed; it must be finite and in [1, 3000]"),
    (lambda d: d.set_mode("impedance", stiffness=math.nan), "stiffness = nan is not allowed"),
    (lambda d: d.set_mode("shaping", rest=0.2), "rest = 0.2 is not allowed; it must be finite and in [0, 0.048]"),
    (lambda d: d.set_material("plastic", yield_force=50.0), "yield_force = 50 is not allowed"),
    (lambda d: d.set_material("elastic", region=(4, 0, 2, 1)), "region rows 0..1 x columns 4..6 is not on the 1x5"),
])
def test_bad_modes_and_materials_are_refused_and_the_mode_stays(call, message):
    dev = dc.Device.simulated(rows=1, cols=5)
    dev.set_mode("admittance", mass=0.1)
    with pytest.raises(ValueError) as err:
        call(dev)
    assert message in str(err.value)
    assert dev.mode == {"name": "admittance", "params": {"mass": 0.1, "thesis_scheme": False, "passivity": False}}
    with pytest.raises(TypeError, match="takes .*'stiffness'.*unexpected \\['stifness'\\]"):
        dev.set_mode("impedance", stifness=3.0)


def test_admittance_renders_its_spring_and_lets_go():
    """A hand pressing 0.6 N on a 60 N/m admittance sinks the pin 10 mm (within 15 %) and the
    pin comes back to its shape when the hand lifts."""
    dev = displayed()
    dev.set_material("elastic", stiffness=60.0)
    dev.set_mode("admittance")
    trace = ch7._press(dev, (0, 0), ch7.press_profile(0.6), 6.5)
    fit = ch7.stiffness_fit(trace)
    assert abs(fit["secant_n_per_m"] / 60.0 - 1) < 0.15, fit
    assert np.all(np.isfinite(trace["y"]))
    assert abs(dev.shape()[0, 0] - ch7.REST_M) <= 0.5e-3
    assert trace["hot"][-1] == 0, "the touch is released"


def test_impedance_renders_through_the_line_and_gives_the_line_back():
    dev = displayed()
    dev.set_mode("impedance", stiffness=30.0)
    trace = ch7._press(dev, (0, 0), ch7.press_profile(0.5, ramp_s=2.0), 7.2)
    fit = ch7.stiffness_fit(trace, offset_n=ch7.holding_force(dev.params))
    assert abs(fit["secant_n_per_m"] / 30.0 - 1) < 0.15, fit
    touched = trace["hot"] > 0.5
    # While touched the line is regulated between the holding pressure and 23 psi; after the
    # touch it goes back on its regulator.
    asked = trace["request"][touched]
    assert np.nanmin(asked) >= 82.7e3 - 1 and np.nanmax(asked) <= 158.6e3 + 1
    assert np.isnan(trace["request"][-1])


def test_shaping_keeps_a_pin_where_the_hand_held_it_and_the_stl_shows_it(tmp_path):
    dev = displayed(height=0.020)
    dev.set_mode("shaping")
    ch7._press(dev, (0, 0), ch7.mould_profile(0.25), 5.5)
    kept = dev.shape()[0, 0]
    assert 0.006 < kept < 0.016, kept
    dev.run(2.0)
    assert abs(dev.shape()[0, 0] - kept) <= 0.5e-3, "a moulded pin stays"
    path = dc.shapes.to_stl(dev.shape(), dev.params["device"]["pin_pitch_m"], tmp_path / "mould.stl")
    assert path.stat().st_size > 84


def test_a_plastic_pin_keeps_a_set_and_clay_gives_its_volume_to_the_neighbours():
    plastic = ch7.material("plastic")
    clay = ch7.material("clay")
    assert plastic["permanent_set_m"] > 2e-3
    assert abs(plastic["neighbours_change_m"]) < 0.5e-3
    assert clay["neighbours_change_m"] > 1e-3, "what is pressed down rises around it"


def test_with_the_twin_off_the_model_the_force_estimate_stays_within_a_tenth_of_a_newton():
    """Model error, both ways: the twin's friction, membrane and orifices off by 30 % while
    the estimator keeps the device file's values."""
    for key, scale in (("pin.coulomb_friction_n", 1.3), ("pin.membrane_bulk_modulus_pa", 0.7),
                       ("valve.supply_discharge_coeff", 1.3)):
        section, name = key.split(".")
        value = dc.Device.simulated().params[section][name] * scale
        err = ch7.force_estimate_error({key: value})
        assert err["sealed"] < 0.1 and err["moving"] < 0.15, (key, err)


def test_switching_mode_during_a_touch_ends_it_safely():
    dev = displayed(rows=2, cols=2)
    dev.set_material("elastic", stiffness=60.0)
    dev.set_mode("admittance")
    dev.set_environment((0, 0), "hand", force=0.5)
    dev.run(1.0)
    dev.set_mode("impedance", stiffness=100.0)
    dev.run(1.0)
    dev.set_mode("rigid")
    dev.set_environment((0, 0), "hand", force=-0.5)
    dev.run(1.5)
    heights = dev.shape()
    assert np.all(np.isfinite(heights))
    assert np.max(np.abs(heights - ch7.REST_M)) <= 0.75e-3


def test_new_parameters_of_a_pressed_pins_material_keep_the_touch_and_take_effect():
    """A hand holds 0.4 N on a 60 N/m admittance pin; the stiffness is raised to 80 N/m in
    four steps during the press: the pin rises smoothly to the stiffer spring's depth (no
    restart of the rendering: no jump), and a change of material ends the touch's rendering
    as before."""
    dev = displayed()
    dev.set_material("elastic", stiffness=60.0)
    dev.set_mode("admittance")
    dev.set_environment((0, 0), "hand", force=0.4)
    dev.run(2.0)
    soft = ch7.REST_M - dev.truth().height_m[0, 0]
    start = len(dev.recording())
    for k in (65.0, 70.0, 75.0, 80.0):
        dev.set_material("elastic", stiffness=k)
        dev.run(0.25)
    dev.run(2.0)
    stiff = ch7.REST_M - dev.truth().height_m[0, 0]
    y = dev.recording()["true_height_m"][start:].reshape(-1)
    assert abs(soft * 60.0 / 0.4 - 1) < 0.2 and abs(stiff * 80.0 / 0.4 - 1) < 0.2, (soft, stiff)
    # 1 ms ticks: the largest step of the true height over 10 ms, against the 1.7 mm it rises.
    assert np.max(np.abs(y[10:] - y[:-10])) < 0.5e-3, "no jump where the stiffness changed"
    assert np.max(y) < ch7.REST_M - 0.5 * stiff, "the touch was kept: the pin never sprang back to the shape"


@pytest.mark.parametrize("unit", ["own twin", "off-model"])
def test_rigid_seals_a_pin_under_a_push_the_line_cannot_hold_and_each_comes_back(unit):
    """Every pin of a 5×5 under a slowly growing push to 1.5 N, on the own twin and on an
    off-model unit: the hold keeps the shape up to the line's push (0.84 N) and seals the pin
    beyond it, so the median pin is not 2 mm down before 1.3× that push (with the open hold
    alone it gave way at 1.05× on the own twin, 0.53× on the off-model unit, sinking to the
    bottom stop); every pin back at the shape after the lift."""
    r = ch7.rigid_every_pin(seed=0, twin_overrides=None if unit == "own twin" else ch7.RIGID_OFF_MODEL)
    assert r["gives_way_over_stated"]["median"] >= 1.3, r
    assert r["off_shape_after_m"]["max"] <= 0.5e-3, r


def test_every_mode_states_the_largest_push_it_resists_on_the_device():
    dev = dc.Device.simulated(rows=1, cols=1)
    limits = dev.push_limits
    line = limits["max_pa"] * limits["bottom_area_m2"] - limits["top_load_n"] + limits["friction_n"]
    for mode in ("rigid", "admittance", "shaping"):
        r = haptics.resistance(mode, limits)
        assert r["max_force_n"] == pytest.approx(line) and "25 psi" in r["text"] and "N per pin" in r["text"], r
    impedance = haptics.resistance("impedance", limits, {"max_pressure": 120e3})
    assert impedance["max_force_n"] == pytest.approx(120e3 * limits["bottom_area_m2"] - limits["top_load_n"]
                                                     + limits["friction_n"])
    assert "16 psi" in haptics.resistance("impedance", limits, {"max_pressure": 110.3e3})["text"]
    assert limits["sealed_stiffness_n_per_m"] > 100
    with pytest.raises(ValueError, match="modes: rigid"):
        haptics.resistance("stiff", limits)


@pytest.mark.parametrize("force_n, lift_n", [(0.4, None), (0.4, -0.3), (1.0, None)])
def test_shaping_keeps_a_dent_held_still_down_to_the_bottom_stop_when_the_hand_lifts(force_n, lift_n):
    """A hand pressing the middle pin steadily for 6 s (0.4 N: a dent; 1 N: to the bottom stop)
    and lifting at once (or pulling up, as the page's release does): the pin keeps the height it
    was held still at. The rebound of the lift used to be taken for a quick push, which freed
    the pin to spring back to the shaping height (20 mm)."""
    dev = dc.Device.simulated(rows=5, cols=5, seed=0)
    dev.display(np.full((5, 5), 0.030))
    dev.set_mode("shaping")
    dev.run(0.5)
    dev.set_environment((2, 2), "hand", force=force_n)
    dev.run(6.0)
    held = dev.shape()[2, 2]
    assert held < 0.030 - 5e-3, f"no dent was made ({held * 1e3:.2f} mm)"
    if force_n >= 1.0:
        assert held < 1e-3, f"a firm press takes the pin to the bottom stop ({held * 1e3:.2f} mm)"
    if lift_n is not None:
        dev.set_environment((2, 2), "hand", force=lift_n)
        dev.run(0.25)
    dev.set_environment((2, 2), "free")
    dev.run(3.0)
    kept, target = dev.shape()[2, 2], dev.snapshot()["signals"]["display_target_m"][2, 2]
    # Held still under the set pin's 300 N/m, the pin sits force/300 below the height it set at.
    assert abs(kept - held) <= force_n / 300.0 + 0.5e-3, (held, kept)
    assert abs(target - kept) <= 0.5e-3, (target, kept)


@pytest.mark.parametrize("seed", range(16))
def test_a_hand_that_holds_on_after_its_pin_set_keeps_it_set_and_a_harder_push_frees_it(seed):
    """The served dent test's press: 0.4 N for 0.3 s frees the pin, 0.25 N held sets it, and the
    hand goes on holding. The set pin trembles under the held push; on 3 noise seeds in 12 that
    tremble reached the freeing speed and the pin was freed again, so where the dent ended hung
    on when the hand lifted. Only a push harder than the hold frees it."""
    dev = dc.Device.simulated(rows=5, cols=5, seed=seed)
    dev.display(np.full((5, 5), 0.020))
    dev.set_mode("shaping", hold_s=0.6, push_speed=0.006)
    dev.run(0.5)
    targets = []

    def hold(force_n, seconds):
        dev.set_environment((2, 2), "hand", force=force_n)
        for _ in range(round(seconds / 0.01)):
            dev.run(0.01)
            targets.append(dev.snapshot()["signals"]["display_target_m"][2, 2])

    hold(0.4, 0.3)
    hold(0.25, 2.5)
    held = np.array(targets)
    changes = np.flatnonzero(np.abs(np.diff(held)) > 1e-6)
    assert len(changes) == 1 and held[-1] < 0.015, f"the dent's target moved at {changes * 0.01} s: {held[changes + 1]}"
    hold(0.5, 0.3)  # 0.25 N harder: freed, back on its soft spring towards the shaping height
    assert targets[-1] == pytest.approx(0.020), targets[-1]
    hold(0.4, 2.5)
    assert targets[-1] < held[-1] - 3e-3, (held[-1], targets[-1])  # and set again, deeper


def test_a_finger_keeps_its_force_estimate_while_its_column_waits_for_the_focus():
    """Admittance renders one column at a time: a harder finger on the next column takes the
    focus and seals the first finger's column with its push on it. The force estimate must not
    fall to nothing there (a sealed push makes no sink to see; it fell to ≈0.03 N and the pin
    stopped sinking for good), and once the focus is back the pin sinks on under its finger."""
    dev = dc.Device.simulated(rows=5, cols=5, seed=0)
    dev.display(np.full((5, 5), 0.030))
    dev.set_mode("admittance")
    dev.set_material("viscous")
    dev.run(0.5)
    dev.clear_recording()
    dev.set_environment((2, 2), "hand", force=0.4)
    dev.run(1.0)
    dev.set_environment((3, 2), "hand", force=([0, 0.1], [0, 0.8]))  # takes the focus
    dev.run(2.0)
    waiting = dev.recording().pin("force_estimate_ekf_n", 2, 2)[-1500:]  # its column sealed
    assert np.all(np.abs(waiting - 0.4) < 0.15), (waiting.min(), waiting.max())
    before = dev.truth().height_m[2, 2]
    dev.set_environment((3, 2), "free")
    dev.run(1.0)
    assert dev.truth().height_m[2, 2] < before - 5e-3, "the viscous pin sinks on under its finger"


def test_untouched_pins_sealed_while_another_is_pressed_read_no_push():
    """A push is carried through a seal only on a pin in the hot area: a refresh that seals its
    columns while a finger holds another pin leaves the untouched pins' estimates near none."""
    dev = dc.Device.simulated(rows=5, cols=5, seed=0)
    dev.display(np.full((5, 5), 0.020))
    dev.set_environment((0, 0), "hand", force=0.5)
    dev.run(1.0)
    dev.display(dc.shapes.sphere_cap(5, 5))  # every other column refreshed and sealed meanwhile
    dev.run(1.0)
    force = dev.snapshot()["signals"]["force_estimate_ekf_n"]
    untouched = np.ones((5, 5), bool)
    untouched[0, 0] = False
    assert np.max(np.abs(force[untouched])) < 0.15, np.round(force, 3)
