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
    """A spring engaged at 20 mm sampled with the EKF's noise (0.05 N RMS) and a pin moving up
    against its friction: the fit is within 15 %."""
    rng = np.random.default_rng(0)
    est = force.EnvironmentEstimator(friction_n=0.05)
    for h in np.linspace(0.0205, 0.025, 400):
        est.add((2, 2), h, k * (h - 0.020) + 0.05 + rng.normal(0, 0.05), 0.01)
    assert est.update((2, 2))
    assert est.stiffness((2, 2)) == pytest.approx(k, rel=0.15)
    (m,) = est.models(np.full((5, 5), 0.020))
    assert abs(m.contact_m) < 1.5e-3


def test_estimator_gives_no_model_without_a_spread_of_heights():
    est = force.EnvironmentEstimator()
    for _ in range(200):
        est.add((0, 0), 0.021, 0.3, 0.0)
    assert not est.update((0, 0)) and est.stiffness((0, 0)) is None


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
