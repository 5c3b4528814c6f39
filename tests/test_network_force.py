"""The force half of a link (model-mediated teleoperation): the environment payload, the
estimator, the operator's update rule, and a node on loopback that counts and ignores bad
environment payloads (NaN, out of range, foreign version) before anything reaches its device."""

import time

import numpy as np
import pytest

from digital_clay.net import force, wire
from digital_clay.net.session import Keys, NetConfig


def test_environment_round_trip():
    models = [wire.EnvironmentModel(2, 3, 200.0, 0.001, 0.02, 120)]
    m = wire.decode(wire.encode_environment(1, 1, 0.5, models), wire.KIND_ENVIRONMENT)
    got = m.body[0]
    assert (got.x, got.y, got.samples) == (2, 3, 120)
    assert got.stiffness_n_per_m == pytest.approx(200.0) and got.contact_m == pytest.approx(0.001, rel=1e-6)


def _entry(k, contact=0.0, rms=0.01, x=1, y=1):
    return wire.ENVIRONMENT_ENTRY.pack(x, y, k, contact, rms, 10)


def _payload(*entries, version=wire.WIRE_VERSION):
    return (wire.HEADER.pack(b"DZ", version, wire.KIND_ENVIRONMENT, 9, 1, 0)
            + wire.ENVIRONMENT_HEAD.pack(0.0, len(entries)) + b"".join(entries))


@pytest.mark.parametrize("data", [_payload(_entry(float("nan"))), _payload(_entry(100.0, contact=float("inf"))),
                                  _payload(_entry(100.0))[:-3], wire.HEADER.pack(b"DZ", 1, 7, 0, 1, 0)])
def test_malformed_environment_payloads_raise(data):
    with pytest.raises(wire.WireError):
        wire.decode(data, wire.KIND_ENVIRONMENT)


def test_out_of_range_models_are_refused_with_a_reason():
    assert force.check_model(wire.EnvironmentModel(1, 1, 200.0, 0.0, 0.01, 10), 5, 5) is None
    assert "stiffness" in force.check_model(wire.EnvironmentModel(1, 1, 1e6, 0.0, 0.01, 10), 5, 5)
    assert "stiffness" in force.check_model(wire.EnvironmentModel(1, 1, -5.0, 0.0, 0.01, 10), 5, 5)
    assert "outside this 5×5" in force.check_model(wire.EnvironmentModel(9, 1, 200.0, 0.0, 0.01, 10), 5, 5)
    assert "contact" in force.check_model(wire.EnvironmentModel(1, 1, 200.0, 0.5, 0.01, 10), 5, 5)


@pytest.mark.parametrize("k", [60.0, 200.0])
def test_estimator_recovers_a_spring_from_noisy_samples(k):
    """A spring engaged at 20 mm sampled with 0.05 N of noise on the line's force and a pin
    rising against its friction (0.05 N): the fit is within 15 % and the contact within 1.5 mm."""
    rng = np.random.default_rng(0)
    est = force.EnvironmentEstimator(friction_n=0.05, stroke_m=0.0508)
    for h in np.linspace(0.0205, 0.025, 400):
        est.add((2, 2), h, k * (h - 0.020) + 0.05 + rng.normal(0, 0.05), 0.005)
    assert est.update((2, 2))
    assert est.stiffness((2, 2)) == pytest.approx(k, rel=0.15)
    (m,) = est.models(np.full((5, 5), 0.020))
    assert abs(m.contact_m) < 1.5e-3


def test_estimator_takes_the_friction_against_the_last_motion():
    """Up into the spring (friction down: the line pushes k·x + f), a rest, back down (friction
    up: k·x − f), a rest: with the friction's sign following the last motion the fit is the
    spring within 2 % and its contact within 0.1 mm; taken always as rising it would read the
    descent 2·f low."""
    k, f, contact = 100.0, 0.05, 0.020
    est = force.EnvironmentEstimator(friction_n=f, stroke_m=0.0508)
    for h in np.linspace(0.021, 0.026, 50):
        est.add((1, 1), h, k * (h - contact) + f, 0.004)
    for _ in range(50):
        est.add((1, 1), 0.026, k * 0.006 + f, 0.0)
    for h in np.linspace(0.026, 0.022, 50):
        est.add((1, 1), h, k * (h - contact) - f, -0.004)
    for _ in range(50):
        est.add((1, 1), 0.022, k * 0.002 - f, 0.0)
    assert est.update((1, 1))
    assert est.stiffness((1, 1)) == pytest.approx(k, rel=0.02)
    (m,) = est.models(np.full((5, 5), contact))
    assert abs(m.contact_m) < 0.1e-3


def test_estimator_leaves_out_fast_and_end_stop_samples():
    """Samples faster than the quasi-static bound, or on the stroke's top (the stop carries the
    force), change nothing."""
    k, stroke = 100.0, 0.0508
    est = force.EnvironmentEstimator(friction_n=0.0, stroke_m=stroke)
    for h in np.linspace(0.021, 0.026, 100):
        est.add((0, 0), h, k * (h - 0.020), 0.0)
    for h in np.linspace(0.021, 0.026, 100):
        est.add((0, 0), h, 0.7, 0.05)                      # 50 mm/s: the flow's, not the spring's
    for _ in range(100):
        est.add((0, 0), stroke - 0.2e-3, 0.7, 0.0)          # on the stop
    assert est.update((0, 0))
    assert est.stiffness((0, 0)) == pytest.approx(k, rel=1e-6)


def test_estimator_gives_no_model_without_a_spread_of_heights_or_with_too_much_noise():
    est = force.EnvironmentEstimator()
    for _ in range(200):
        est.add((0, 0), 0.021, 0.3, 0.0)
    assert not est.update((0, 0)) and est.stiffness((0, 0)) is None
    # 0.3 N of noise over 1.2 mm of 60 N/m (0.07 N): the slope is not known within 15 %.
    rng = np.random.default_rng(1)
    for h in np.linspace(0.0205, 0.0217, 300):
        est.add((1, 0), h, 0.1 + 60.0 * (h - 0.0205) + rng.normal(0, 0.3), 0.0)
    assert not est.update((1, 0)) and est.stiffness((1, 0)) is None


def test_renderer_changes_the_material_only_once_nothing_is_pressed():
    r = force.ModelRenderer(prior_n_per_m=100.0)
    r.take([wire.EnvironmentModel(2, 2, 200.0, 0.0, 0.01, 50)])
    assert r.step(pressed=True) == {} and r.deferred == 1
    assert r.rendered.get((2, 2), r.prior) == 100.0
    assert r.step(pressed=False) == {(2, 2): 200.0}
    assert r.step(pressed=False) == {}            # nothing pending any more
    r.take([wire.EnvironmentModel(2, 2, 201.0, 0.0, 0.01, 50)])
    assert r.step(pressed=False) == {}            # within 2 %: no change made


def test_a_node_counts_and_ignores_bad_environment_payloads():
    """A node rendering peer ``fb``'s environment: NaN, out-of-range, off-device, foreign and
    malformed payloads are counted (with a reason) and never reach the renderer; a good one
    does, and the pressed pin is not changed until it is released."""
    from digital_clay.net.bench import ForceLink

    with ForceLink(200.0, names=("ft-a", "ft-b")) as link:
        session = NetConfig(connect=[link.node_a.config.listen[0]]).open()
        try:
            key = Keys("ft-b").environment
            bad = [_payload(_entry(float("nan"))),                       # malformed: NaN stiffness
                   _payload(_entry(100.0), version=wire.WIRE_VERSION + 1),
                   b"garbage",
                   _payload(_entry(1e5)),                                # rejected: out of range
                   _payload(_entry(100.0, x=40)),                        # rejected: off the device
                   _payload(_entry(100.0, contact=0.3))]                 # rejected: contact out of range
            for seq, data in enumerate(bad, start=2):
                data = bytearray(data)
                if data[:2] == b"DZ":
                    data[8:12] = seq.to_bytes(4, "little")
                session.put(key, bytes(data))
            deadline = time.monotonic() + 5
            while time.monotonic() < deadline:
                c = link.node_a.counters.as_dict()
                if c["malformed"] + c["foreign_version"] + c["rejected"] >= 6:
                    break
                time.sleep(0.05)
            c = link.node_a.counters.as_dict()
            assert (c["malformed"], c["foreign_version"], c["rejected"]) == (2, 1, 3), c
            assert "contact height" in c["last_error"], c
            assert link.node_a.renderer.target == {}, "a bad model reached the renderer"
            session.put(key, wire.encode_environment(77, 1, 0.0, [wire.EnvironmentModel(1, 1, 150.0, 0.0, 0.01, 40)]))
            deadline = time.monotonic() + 5
            while (1, 1) not in link.node_a.renderer.rendered and time.monotonic() < deadline:
                time.sleep(0.05)
            assert link.node_a.renderer.rendered.get((1, 1)) == pytest.approx(150.0)
            materials = link.a.haptic_state().regions
            assert any(m.region.x == 1 and m.region.y == 1 and m.params["stiffness"] == pytest.approx(150.0)
                       for m in materials), materials
        finally:
            session.close()


def test_b_pushes_its_pin_into_a_soft_spring_with_as_force_and_a_renders_the_fit():
    """The remote-manipulator case end to end on loopback, with a 60 N/m spring (the softest
    of the bench, where the force observer could not identify it): a 0.4 N press on A pushes B's
    pin into B's spring; B's fit is within 20 % of the spring, reaches A at the release, and A's
    second press holds within 25 % of it."""
    from digital_clay.net.bench import ForceLink, force_metrics

    k = 60.0
    with ForceLink(k, names=("fs-a", "fs-b")) as link:
        first = link.press(0.4)
        assert np.nanmax(first["y"]) > 0, "the press was recorded"
        fit = link.node_b.estimator.stiffness((2, 2))
        assert fit == pytest.approx(k, rel=0.2), fit
        # A's hot area clears once its pin is back at the shape (≈2 s after the lift; more on a
        # loaded machine, where the lifted pin takes longer to settle).
        deadline = time.monotonic() + 15.0
        while (2, 2) not in link.node_a.renderer.rendered and time.monotonic() < deadline:
            time.sleep(0.05)
        assert link.node_a.renderer.rendered.get((2, 2)) == pytest.approx(k, rel=0.2)
        second = link.press(0.4)
    held = force_metrics(second, k)["held_n_per_m"]
    assert held == pytest.approx(k, rel=0.25), held


def test_b_stops_sampling_its_pin_once_the_touch_eases_off_and_keeps_the_fit_of_the_press():
    """A's hand presses 0.5 N, then eases to 0.2 N and stays: B's push ramps down and its pin
    rests low, where its friction is not known. From the moment B's push has come down, B takes
    no sample (its window stays as it was) and the model it publishes stays the press's, within
    20 % of the spring (before, those samples refilled the window and pulled the fit)."""
    from digital_clay.net.bench import FORCE_PIN, ForceLink
    from digital_clay.net.node import FIT_S

    with ForceLink(60.0, names=("fe-a", "fe-b")) as link:
        dev = link.a.device
        link.call(dev.set_environment, FORCE_PIN, "hand", force=([0.0, 1.0, 3.0, 3.2], [0.0, 0.5, 0.5, 0.2]))
        est, node_b = link.node_b.estimator, link.node_b
        # Until B's ramped push has come up with the press and down past half its peak with
        # the easing (later on a loaded machine).
        deadline = time.monotonic() + 15.0
        for above, force in ((True, 0.4), (False, 0.24)):
            while time.monotonic() < deadline:
                pushing = node_b._pushing
                if pushing is not None and (pushing[1] >= force) == above:
                    break
                time.sleep(0.02)
            else:
                pytest.fail(f"B's push did not follow the touch past {force} N: {node_b._pushing}")
        time.sleep(2 * FIT_S)  # the last refit of what was sampled
        fit, window = est.stiffness(FORCE_PIN), est.window(FORCE_PIN)
        assert fit == pytest.approx(60.0, rel=0.2), fit
        time.sleep(2.5)  # the pin rests at the eased push
        assert node_b._pushing is not None, "the eased touch is still pushed"
        assert est.window(FORCE_PIN) == window, "B sampled its pin after the touch eased off"
        assert est.stiffness(FORCE_PIN) == fit
        link.call(dev.set_environment, FORCE_PIN, "free")
