"""Teleoperation's remote site and coupling (digital_clay.teleop): the scenes and their probes,
bad scenes, the energy monitor and the model rule's passivity, and the coupled co-simulation
of the clay and the soft block over a delayed link."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from digital_clay import Device
from digital_clay.net import force, wire
from digital_clay.teleop import bench, coupling, scene as scenes

EFFECTOR = scenes.Effector(5, 5, 0.010, 0.048)


@pytest.fixture(scope="module")
def soft_block_stiffness():
    """The soft block's stiffness under the middle pin, by the position probe."""
    return scenes.probe_stiffness(scenes.load("soft-block", EFFECTOR), (2, 2))


# --- the scenes ---------------------------------------------------------------------------------


@pytest.mark.parametrize("name", list(scenes.SCENES))
def test_every_shipped_scene_loads_with_its_pins_resting_on_the_surface(name):
    sc = scenes.load(name, EFFECTOR)
    h, f = sc.heights(), sc.forces()
    assert h.shape == f.shape == (5, 5) and np.isfinite(h).all() and np.isfinite(f).all()
    assert ((h >= 0.0) & (h <= EFFECTOR.stroke_m)).all()
    touching = f > 0.5 * scenes.REST_FORCE_N
    # Every pin over the object rests on it with its preload (the axial force, on slopes too).
    assert touching.sum() >= 21
    assert np.allclose(f[touching], scenes.REST_FORCE_N, rtol=0.05)
    kinds = {g["type"] for g in sc.geometry()}
    assert {"plane", "cylinder"} <= kinds


def test_the_soft_block_is_a_linear_spring_of_the_stated_stiffness(soft_block_stiffness):
    # A linear law over 0.5-4 mm (R² close to 1) near the ~210 N/m the scene file states.
    assert soft_block_stiffness["r2"] > 0.999
    assert 180.0 < soft_block_stiffness["stiffness_n_per_m"] < 240.0


def test_the_resting_probe_agrees_with_the_position_probe(soft_block_stiffness):
    # Two independent measurements: the force steps of a resting pin against the position steps
    # of a driven one, within 5 %.
    site = coupling.RemoteSite(scenes.load("soft-block", EFFECTOR))
    site.step(2 * 25 * coupling.PROBE_HALF_PERIOD_S + 0.5)
    probed = site.probed_n_per_m.reshape(5, 5)
    assert np.isfinite(probed).all()
    assert np.allclose(probed, soft_block_stiffness["stiffness_n_per_m"], rtol=0.05)


def test_the_rigid_block_is_stiffer_than_any_pin_renders_and_the_soft_ones_are_not():
    rigid = bench.object_stiffness("rigid-block", EFFECTOR)
    sphere = bench.object_stiffness("soft-sphere", EFFECTOR)
    assert rigid > 5 * coupling.STABLE_MAX_N_PER_M
    assert 60.0 < sphere < 150.0


def test_pressing_the_lid_closes_it():
    site = coupling.RemoteSite(scenes.load("hinged-lid", EFFECTOR))
    hinge = site.scene.data.joint("hinge")
    site.step(0.5)
    open_angle = float(hinge.qpos[0])
    assert open_angle < -0.2  # held open by its spring
    # Every pin of the front row driven 10 mm down.
    touches = [wire.Touch(x, 0, 0.010) for x in range(5)]
    for _ in range(20):
        site.take_touches(touches)
        site.step(0.05)
    assert float(hinge.qpos[0]) > open_angle + 0.05
    site.take_touches([])
    site.step(2.0)
    assert float(hinge.qpos[0]) == pytest.approx(open_angle, abs=0.05)  # and it opens again


def test_the_carriage_moves_within_the_range_at_its_speed_and_refuses_beyond_it_with_the_range():
    sc = scenes.load("soft-block", EFFECTOR)
    start = np.array(sc.carriage_m)
    sc.move_carriage(0.01, -0.02, 0.07)
    sc.step(0.1)  # on its way, at 50 mm/s
    moved = float(np.linalg.norm(np.array(sc.carriage_m) - start))
    assert moved == pytest.approx(0.1 * scenes.CARRIAGE_SPEED_M_PER_S, rel=0.05)
    sc.step(1.0)
    assert sc.carriage_m == pytest.approx((0.01, -0.02, 0.07))
    with pytest.raises(scenes.SceneError, match=r"carriage x = 0.5 m is outside the scene's range \[-0.1, 0.1\] m"):
        sc.move_carriage(0.5, 0.0, 0.07)
    with pytest.raises(scenes.SceneError, match="carriage z = nan"):
        sc.move_carriage(0.0, 0.0, float("nan"))
    assert sc.carriage_m == pytest.approx((0.01, -0.02, 0.07))


# --- bad scenes ---------------------------------------------------------------------------------


def test_a_malformed_mjcf_is_refused_with_the_parser_s_message(tmp_path):
    path = tmp_path / "broken.xml"
    path.write_text("<mujoco><worldbody><geom type='box'</worldbody></mujoco>")
    with pytest.raises(scenes.SceneError, match="broken.xml: not well-formed XML"):
        scenes.load(path, EFFECTOR)


def test_an_mjcf_mujoco_refuses_is_refused_with_mujoco_s_message(tmp_path):
    path = tmp_path / "bad.xml"
    path.write_text("<mujoco><worldbody><geom type='box' size='0.1 0.1 0.1' colour='red'/></worldbody></mujoco>")
    with pytest.raises(scenes.SceneError, match=r"bad.xml: MuJoCo could not load it: .*colour"):
        scenes.load(path, EFFECTOR)


def test_a_scene_with_another_pin_count_is_refused_naming_both(tmp_path):
    # A user's own effector (the documented names): a 2×2 carriage, loaded for a 5×5 clay.
    import xml.etree.ElementTree as ET

    root = ET.parse(scenes.scene_path("soft-block")).getroot()
    scenes._add_effector(root, scenes.Effector(2, 2, 0.010, 0.048), (0.0, 0.0, 0.06))
    path = tmp_path / "small.xml"
    path.write_text(ET.tostring(root, encoding="unicode"))
    assert scenes.load(path, scenes.Effector(2, 2, 0.010, 0.048)).pins == 4  # its own size loads
    with pytest.raises(scenes.SceneError, match=r"has 4 avatar pins; this device has 25 \(5×5\)"):
        scenes.load(path, EFFECTOR)


def test_an_unknown_scene_name_lists_the_shipped_ones():
    with pytest.raises(scenes.SceneError, match="neither a shipped scene .*soft-block.* nor an MJCF file"):
        scenes.load("jelly", EFFECTOR)


def test_a_scene_asking_a_coarse_timestep_is_refused(tmp_path):
    path = tmp_path / "coarse.xml"
    path.write_text("<mujoco><option timestep='0.005'/><worldbody><geom type='plane' size='1 1 1'/></worldbody>"
                    "</mujoco>")
    with pytest.raises(scenes.SceneError, match="timestep 0.005 s; at most 0.001 s"):
        scenes.load(path, EFFECTOR)


# --- passivity: the energy monitor and the model rule ------------------------------------------


def test_a_spring_pressed_and_released_returns_what_it_took_and_creates_nothing():
    # Closed form: a spring's port takes ½·k·x² on the way in and gives it back on the way out.
    k = 200.0
    mon = coupling.EnergyMonitor((1, 1))
    depth = np.concatenate([np.linspace(0, 3e-3, 500), np.linspace(3e-3, 0, 500)])
    for i, d in enumerate(depth):
        mon.add(np.array([[k * d]]), np.array([[0.02 - d]]))
        if i == 499:
            assert mon.taken_j[0, 0] == pytest.approx(0.5 * k * 3e-3 ** 2, rel=1e-3)
    assert abs(mon.taken_j[0, 0]) < 1e-9
    assert mon.created()[0, 0] <= 1e-9


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(0.0, 5e-3), min_size=2, max_size=60), st.floats(1.0, 1000.0))
def test_a_spring_creates_no_energy_on_any_path_and_a_stiffening_one_does(depths, k):
    # A spring driven along any path: the trapezoidal sum is ½·k·(d_end² − d_0²), never below 0.
    passive, active = coupling.EnergyMonitor((1, 1)), coupling.EnergyMonitor((1, 1))
    for d in [0.0, *depths]:
        passive.add(np.array([[k * d]]), np.array([[-d]]))
    assert passive.created()[0, 0] <= 1e-12
    assert passive.taken_j[0, 0] == pytest.approx(0.5 * k * depths[-1] ** 2, rel=1e-9, abs=1e-15)
    # A spring whose stiffness doubles under the finger gives back more than it took: ½·k·d².
    for i, d in enumerate(np.concatenate([np.linspace(0, 3e-3, 50), np.linspace(3e-3, 0, 50)])):
        active.add(np.array([[(k if i < 50 else 2 * k) * d]]), np.array([[-d]]))
    assert active.created()[0, 0] == pytest.approx(0.5 * k * 3e-3 ** 2, rel=0.1)


@settings(max_examples=80, deadline=None)
@given(st.lists(st.tuples(st.booleans(), st.floats(1.0, 3000.0)), min_size=1, max_size=40))
def test_a_model_reaches_a_pin_only_while_nothing_is_pressed_and_never_above_the_ceiling(steps):
    ceiling = coupling.ceilings(Device.simulated(1, 1))
    r = force.ModelRenderer(100.0, ceiling)
    for pressed, k in steps:
        before = dict(r.rendered)
        r.take([wire.EnvironmentModel(0, 0, k, 0.0, 0.0, 2)])
        changes = r.step(pressed)
        if pressed:
            assert changes == {} and r.rendered == before
        assert all(v <= ceiling[p] for p, v in r.rendered.items())


def test_the_delay_line_delays_and_drops_as_asked():
    line = coupling.DelayLine(0.05, 0.2, seed=1)
    for i in range(1000):
        line.put(i * 1e-3, i)
    assert line.take(0.049) == []
    got = line.take(10.0)
    assert 750 < len(got) < 850 and got == sorted(got)
    with pytest.raises(ValueError, match=r"loss 1.0 must be a fraction in \[0, 1\)"):
        coupling.DelayLine(0.0, 1.0)


# --- the coupling -----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def coupled():
    """One column of the soft block pressed over loopback, over +100 ms, and on the clay alone."""
    return {link: bench.press_every_pin("soft-block", *bench.LINKS[link], columns=(2,), couple=link != "clay alone")
            for link in ("clay alone", "loopback", "+100 ms")}


def test_the_clay_renders_the_soft_block_as_it_renders_the_model_alone_at_every_delay(coupled, soft_block_stiffness):
    # The remote's model is the object's to 5 %; the clay's admittance renders a spring 10–25 %
    # soft (as it does with no link, the baseline, to within its run-to-run spread), whatever the delay.
    k = soft_block_stiffness["stiffness_n_per_m"]
    alone = coupled["clay alone"]["pins"]
    for link in ("loopback", "+100 ms"):
        pins = {pin: p for pin, p in coupled[link]["pins"].items() if p["taken"]}
        assert len(pins) >= 4, link
        for pin, p in pins.items():
            assert p["asked_n_per_m"] == pytest.approx(k, rel=0.05)
            assert 0.7 <= p["rendered_n_per_m"] / k <= 1.15, (link, pin, p["rendered_n_per_m"])
            assert p["rendered_n_per_m"] == pytest.approx(alone[pin]["rendered_n_per_m"], rel=0.15), (link, pin)


def test_the_avatar_follows_the_press_after_the_link_s_delay(coupled):
    for link, delay in (("loopback", 0.0), ("+100 ms", 0.1)):
        latency = [p["latency_s"] for p in coupled[link]["pins"].values() if p["latency_s"] is not None]
        assert latency, link
        # The delay, plus the command filter and the pin's way to 0.5 mm: within 40 ms of it.
        assert all(delay <= lat <= delay + 0.04 for lat in latency), (link, latency)
    assert all(p["latency_s"] is None for p in coupled["clay alone"]["pins"].values())


def test_the_link_creates_no_energy_beyond_the_clay_s_own_rendering(coupled):
    # Per pin: the most the port gave back beyond what the hand put in, coupled, is no more than
    # on the clay alone plus one resolution (held force × one sensor count).
    alone = coupled["clay alone"]["pins"]
    for link in ("loopback", "+100 ms"):
        for pin, p in coupled[link]["pins"].items():
            assert p["created_j"] <= alone[pin]["created_j"] + p["resolution_j"], (link, pin)


def test_the_held_press_is_stable_at_every_delay(coupled):
    for link in ("loopback", "+100 ms"):
        for pin, p in coupled[link]["pins"].items():
            if p["taken"]:
                assert p["bounded"] and p["local_pp_m"] < 1e-3 and p["remote_pp_m"] < 1e-3, (link, pin, p)


def test_a_lost_operator_lets_the_avatar_pins_rest_again():
    site = coupling.RemoteSite(scenes.load("soft-block", EFFECTOR))
    rest = site.surface()[2, 2]
    site.take_touches([wire.Touch(2, 2, 0.004)])
    site.step(0.5)
    assert site.scene.heights()[2, 2] < rest - 3e-3 and site.forces()[2, 2] > 0.5
    site.take_touches([])
    for _ in range(50):  # on its way back, the pin never gives the surface a pressed height
        site.step(0.01)
        assert site.surface()[2, 2] == pytest.approx(rest, abs=0.3e-3)
    assert site.scene.heights()[2, 2] == pytest.approx(rest, abs=0.3e-3)


def test_a_touch_off_the_array_or_without_a_depth_is_ignored():
    site = coupling.RemoteSite(scenes.load("soft-block", EFFECTOR))
    before = site.scene.heights()
    site.take_touches([wire.Touch(7, 0, 0.004), wire.Touch(0, 0, float("nan"))])
    site.step(0.2)
    assert np.allclose(site.scene.heights(), before, atol=0.6e-3)  # only the probe's own nudge


def test_the_operator_displays_the_remote_surface_and_renders_its_models():
    dev = Device.simulated(5, 5)
    dev.set_recording(False)
    site = coupling.RemoteSite(scenes.load("soft-sphere", scenes.Effector.of(dev.params)))
    co = coupling.Cosimulation(dev, site)
    co.run(11.0)
    shown = dev.snapshot()["signals"]["display_target_m"]
    surface = np.clip(site.surface(), 0.0, EFFECTOR.stroke_m)
    assert np.allclose(shown, surface, atol=1.2e-3)  # the dome, within the follower's threshold
    assert shown[2, 2] > shown[0, 2] + 5e-3
    rendered = co.operator.renderer.rendered
    limit = co.operator.stable_max
    assert rendered and all(v <= limit[y, x] for (x, y), v in rendered.items())
    # The flanks are softer than the top.
    assert rendered[(2, 0)] < rendered[(2, 2)]


def test_a_probe_over_nothing_says_so_and_one_on_the_rigid_block_reads_it_stiff():
    with pytest.raises(scenes.SceneError, match=r"pin \(0, 0\): nothing under it holds it"):
        scenes.probe_stiffness(scenes.load("soft-sphere", EFFECTOR), (0, 0))
    probe = scenes.probe_stiffness(scenes.load("rigid-block", EFFECTOR), (2, 2), depths_m=(1e-3, 2e-3, 3e-3))
    assert probe["stiffness_n_per_m"] == float("inf")  # it holds the pin's 2 N within 1 mm
