"""The benchmark's target check: each target is judged against the figure it names."""

from digital_clay import bench


def _point(pins, scenario, stack, x_real_time):
    return {"pins": pins, "scenario": scenario, "stack_ns_per_pin_tick": stack, "x_real_time": x_real_time}


def test_targets_are_met_or_missed_on_their_own_figures():
    points = [_point(10_000, kind, 25.0, 1.6) for kind in bench.TARGET_SCENARIOS]
    points[1] = _point(10_000, "refresh", 31.0, 1.4)  # misses both of its targets
    points += [_point(10_000, "driven", 300.0, 0.3), _point(25, "press", 100.0, 150.0)]
    checks = {t["target"]: t for t in bench.targets({"points": points})}
    missed = sorted(name for name, t in checks.items() if not t["met"])
    assert missed == ["100x100 refresh: stack <= 30 ns/pin-tick", "100x100 refresh: whole tick >= 1.5x real time",
                      "5x5 press: whole tick >= 200x real time"]
    assert checks["100x100 driven: whole tick >= 0.25x real time"]["met"]
    # Sizes the run did not measure have no verdict.
    assert not any(name.startswith("200x200") for name in checks)


def test_the_stack_threads_are_chosen_by_the_array_and_bad_counts_are_refused():
    import pytest

    from digital_clay import Device

    small = Device.simulated(rows=5, cols=5, seed=0)
    assert small.stack_threads == 1  # one block: nothing to split
    for bad in (0, 65, 1.5, True, "2"):
        with pytest.raises(ValueError, match=r"threads = .* must be a whole number in \[1, 64\]"):
            small.set_stack_threads(bad)
    small.set_stack_threads(2)
    assert small.stack_threads == 2
