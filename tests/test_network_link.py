"""Two served twins mirror each other's presses over Zenoh on loopback, both ways, without an
echo, within a stated latency."""

import time

import numpy as np
import pytest

from digital_clay.net.bench import press_trial, wait_released
from digital_clay.net.launch import query, start_link, wait_idle
from digital_clay.net.session import Keys, NetConfig

#: A press on one side moves the pin on the other within this (press request → pin 0.5 mm
#: down; measured ≈15 ms on loopback, docs/network.md), s.
MIRROR_LATENCY_S = 0.25


@pytest.fixture(scope="module")
def link():
    from digital_clay.remote import RemoteDevice

    a, b, endpoint = start_link("test-a", "test-b")
    session = None
    try:
        remotes = {"test-a": RemoteDevice(a.url), "test-b": RemoteDevice(b.url)}
        for r in remotes.values():
            r.display(np.full((5, 5), 0.02))
        for r in remotes.values():
            wait_idle(r)
        session = NetConfig(connect=[endpoint]).open()
        yield session, remotes
    finally:
        if session is not None:
            session.close()
        codes = (b.stop(), a.stop())
    assert codes == (0, 0), "".join(a.lines[-10:] + b.lines[-10:])


@pytest.mark.parametrize("names,pin", [(("test-a", "test-b"), (2, 2)), (("test-b", "test-a"), (1, 3))])
def test_press_is_mirrored_without_echo(link, names, pin):
    session, remotes = link
    trial = press_trial(session, remotes, names, pin)
    assert trial["total_s"] < MIRROR_LATENCY_S, trial
    assert not trial["echo"], f"{names[1]} took the mirrored pin as its own touch: {trial}"
    # Released on both sides: neither owns a touch, and the mirroring side has freed its
    # fingertip (wait_released raises, saying what is still held, if not). Whether the freed pin
    # then rises is the surface's, not the link's (docs/network.md, "pin re-shown").
    wait_released(session, remotes)
    stats = query(session, Keys(names[1]).stats)
    assert stats["mirrored"] == [] and stats["owned"] == [], stats


def test_untouched_pins_stay_and_nothing_is_owned_at_rest(link):
    session, remotes = link
    time.sleep(0.3)
    for name in remotes:
        stats = query(session, Keys(name).stats)
        assert stats["owned"] == [] and stats["mirrored"] == [], stats
        assert stats["counters"]["malformed"] == 0 and stats["counters"]["foreign_version"] == 0


def test_dclay_link_serves_both_and_stops_cleanly():
    """``dclay link A B`` serves two twins that mirror each other, and Ctrl-C stops both."""
    from digital_clay.net.launch import Child
    from digital_clay.remote import RemoteDevice

    child = Child("link", "cli-a", "cli-b", "--ports", "0", "0", label="dclay link")
    session = None
    try:
        line = child.wait_for("dclay link:", 90)
        url_a = line.split("cli-a at ", 1)[1].split(",")[0]
        url_b = line.split("cli-b at ", 1)[1].split()[0]
        endpoint = line.split("(Zenoh ", 1)[1].split(")")[0]
        a, b = RemoteDevice(url_a), RemoteDevice(url_b)
        for r in (a, b):
            r.display(np.full((5, 5), 0.02))
        for r in (a, b):
            wait_idle(r)
        session = NetConfig(connect=[endpoint]).open()
        trial = press_trial(session, {"cli-a": a, "cli-b": b}, ("cli-a", "cli-b"), (2, 2))
        assert trial["total_s"] < MIRROR_LATENCY_S and not trial["echo"], trial
    finally:
        if session is not None:
            session.close()
        code = child.stop(grace_s=20.0)
    assert code == 0, "".join(child.lines[-20:])


def test_two_clients_mirror_a_press_through_a_router():
    """``dclay router`` routes for two ``dclay serve --zenoh-mode client`` that reach each other
    only through it: a press on one is mirrored on the other within the same latency, no echo."""
    from digital_clay.net.launch import Child, serve_child
    from digital_clay.net.session import free_endpoint
    from digital_clay.remote import RemoteDevice

    endpoint = free_endpoint()
    router = Child("router", "--listen", endpoint, label="dclay router")
    children, session = [], None
    try:
        router.wait_for("dclay router:", 30)
        for name, peer in (("rt-a", "rt-b"), ("rt-b", "rt-a")):
            children.append(serve_child(name, "--zenoh-mode", "client", "--connect", endpoint, "--mirror", peer))
        remotes = {name: RemoteDevice(c.url) for name, c in zip(("rt-a", "rt-b"), children)}
        for r in remotes.values():
            r.display(np.full((5, 5), 0.02))
        for r in remotes.values():
            wait_idle(r)
        session = NetConfig(mode="client", connect=[endpoint]).open()
        trial = press_trial(session, remotes, ("rt-a", "rt-b"), (2, 2))
        assert trial["total_s"] < MIRROR_LATENCY_S and not trial["echo"], trial
    finally:
        if session is not None:
            session.close()
        codes = [c.stop() for c in children] + [router.stop()]
    assert codes == [0, 0, 0], "".join(router.lines[-10:] + [line for c in children for line in c.lines[-10:]])


def test_a_router_started_by_a_parent_that_ignores_ctrl_c_still_stops_on_it():
    """A parent ignoring SIGINT passes that on through exec; the launcher takes Ctrl-C's default
    back in the child, or ``dclay router`` would never stop on :meth:`Child.stop`."""
    import signal

    from digital_clay.net.launch import Child

    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        router = Child("router", label="dclay router")
    finally:
        signal.signal(signal.SIGINT, previous)
    router.wait_for("dclay router:", 30)
    assert router.stop() == 0, "".join(router.lines[-10:])
