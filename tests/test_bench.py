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


def test_the_press_by_depth_is_judged_against_the_hand_s_press_of_the_same_run():
    hand = {**_point(25, "press", 100.0, 150.0), "total_ns_per_pin_tick": 600.0}
    depth = {**_point(25, "press-by-depth", 100.0, 140.0), "total_ns_per_pin_tick": 700.0}
    name = f"5x5 press by depth: whole tick <= {bench.DEPTH_PRESS_TARGET:g}x the hand's press"
    check = {t["target"]: t for t in bench.targets({"points": [hand], "press_by_depth": [depth]})}[name]
    assert check["met"] and abs(check["value"] - 700 / 600) < 1e-12
    depth["total_ns_per_pin_tick"] = 600.0 * bench.DEPTH_PRESS_TARGET * 1.01
    assert not {t["target"]: t for t in bench.targets({"points": [hand], "press_by_depth": [depth]})}[name]["met"]
    # Without the hand's press in the run there is nothing to judge it by.
    assert name not in {t["target"] for t in bench.targets({"points": [], "press_by_depth": [depth]})}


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


def test_the_readme_s_scaling_block_is_written_from_the_run_and_a_readme_without_one_is_refused(tmp_path):
    import pytest

    points = [{**_point(10_000, kind, 40.0, 1.1), "rows": 100, "cols": 100, "twin_ns_per_pin_tick": 50.0,
               "total_ns_per_pin_tick": 90.0, "stack_threads": 2} for kind in bench.TARGET_SCENARIOS]
    run = {"points": points, "one_thread": [{**points[0], "stack_ns_per_pin_tick": 55.0}],
           "bandwidth_floor_ns_per_pin_tick": 11.0, "per_pin_channels": 21, "bytes_per_pin_tick": 336,
           "bandwidth_gb_s": 30.5}
    block = bench.scaling_markdown(run)
    assert "| 100×100 | press | 50.0 | 40.0 | 90.0 | 1.1 | 2 |" in block
    assert "one thread in the same run: press 55.0 ns" in block and "= 11.0 ns per pin-tick" in block
    assert "**missed**: 100x100 press: stack <= 30 ns/pin-tick — measured 40" in block
    readme = tmp_path / "README.md"
    readme.write_text(f"before\n{bench.README_BEGIN}\nold table\n{bench.README_END}\nafter\n")
    bench.write_readme_block(readme, block)
    text = readme.read_text()
    assert text.startswith("before\n") and text.endswith("after\n") and "old table" not in text and block in text
    bare = tmp_path / "BARE.md"
    bare.write_text("no block\n")
    with pytest.raises(ValueError, match="has no scaling block"):
        bench.write_readme_block(bare, block)
    assert bare.read_text() == "no block\n"
