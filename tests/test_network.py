"""Zenoh payloads and a served node on loopback: malformed and foreign-version payloads are
counted and ignored, never crash the node, and good commands still work after them."""

import struct
import time

import numpy as np
import pytest

from digital_clay.net import wire
from digital_clay.net.launch import query, serve_child, wait_idle
from digital_clay.net.session import QOS, Keys, NetConfig, free_endpoint


def test_heights_round_trip_with_unknown_pins():
    h = np.array([[0.0, 0.0123, np.nan], [0.048, 0.02, 0.001]])
    lsb = wire.height_lsb_nm(0.048)
    m = wire.decode(wire.encode_heights(7, 3, 1.5, h, lsb), wire.KIND_HEIGHTS)
    assert (m.epoch, m.seq, m.kind) == (7, 3, wire.KIND_HEIGHTS)
    got = m.body.heights_m
    assert np.isnan(got[0, 2]) and np.isnan(got).sum() == 1
    np.testing.assert_allclose(np.nan_to_num(got), np.nan_to_num(h), atol=lsb * 1e-9)


def test_touch_and_shape_round_trip():
    touches = [wire.Touch(1, 2, 0.004, 0.5), wire.Touch(0, 0, 0.001)]
    m = wire.decode(wire.encode_touch(1, 1, 0.0, touches), wire.KIND_TOUCH)
    assert [(t.x, t.y) for t in m.body] == [(1, 2), (0, 0)]
    assert m.body[0].depth_m == pytest.approx(0.004) and np.isnan(m.body[1].force_n)
    s = wire.decode(wire.encode_shape(1, 2, np.full((2, 3), 0.02), "column"), wire.KIND_SHAPE)
    assert s.body.schedule == "column" and s.body.heights_m.shape == (2, 3)


BAD = [
    b"",                                                    # empty
    b"DZ\x01",                                              # a header cut short
    b"XX" + bytes(18),                                      # another magic
    wire.HEADER.pack(b"DZ", 1, 99, 0, 1, 0),                # unknown kind
    wire.HEADER.pack(b"DZ", 1, wire.KIND_SHAPE, 0, 1, 0) + wire.SHAPE_HEAD.pack(5, 5, 0),  # no heights
    wire.HEADER.pack(b"DZ", 1, wire.KIND_SHAPE, 0, 1, 0) + wire.SHAPE_HEAD.pack(60000, 60000, 0),  # forged size
    wire.HEADER.pack(b"DZ", 1, wire.KIND_SHAPE, 0, 1, 0) + wire.SHAPE_HEAD.pack(1, 1, 0) + struct.pack("<f", np.nan),
    wire.HEADER.pack(b"DZ", 1, wire.KIND_TOUCH, 0, 1, 0) + wire.TOUCH_HEAD.pack(0.0, 3),  # touches missing
    wire.encode_json(wire.KIND_MODE, 0, 1, {"mode": "display"}),                        # a mode on the shape key
    wire.HEADER.pack(b"DZ", 1, wire.KIND_MODE, 0, 1, 0) + b"\xff\xfe",                   # not JSON
]


@pytest.mark.parametrize("data", BAD)
def test_malformed_payloads_raise_wire_error(data):
    with pytest.raises(wire.WireError):
        wire.decode(data, wire.KIND_SHAPE if b"XX" not in data[:2] else None)


def test_foreign_version_and_stale_are_counted():
    c = wire.Counters()
    good = wire.encode_touch(5, 2, 0.0, [])
    foreign = bytearray(good)
    foreign[2] = 2
    assert c.take("k", bytes(foreign), wire.KIND_TOUCH) is None
    assert c.take("k", good, wire.KIND_TOUCH) is not None
    assert c.take("k", good, wire.KIND_TOUCH) is None                            # repeated: stale
    assert c.take("k", wire.encode_touch(5, 5, 0.0, []), wire.KIND_TOUCH) is not None  # 3 and 4 lost
    assert c.take("k", wire.encode_touch(6, 1, 0.0, []), wire.KIND_TOUCH) is not None  # a restarted sender
    d = c.as_dict()
    assert (d["foreign_version"], d["stale"], d["gaps"], d["received"]) == (1, 1, 2, 3)


def test_qos_keeps_reliable_traffic_off_every_best_effort_priority():
    # Reliable traffic never shares a priority with best-effort traffic, so a blocking publisher
    # cannot hold the state back; best effort never blocks.
    best_effort = {q["priority"] for q in QOS.values() if not q["reliable"]}
    for key, q in QOS.items():
        if key.startswith("state/heights") or key in ("state/touch", "cmd/touch"):
            assert (q["reliable"], q["priority"], q["express"], q["congestion"]) == (False, "REAL_TIME", True, "DROP")
        elif q["reliable"]:
            assert q["priority"] not in best_effort and q["congestion"] == "BLOCK", key
        else:
            assert q["congestion"] == "DROP" and q["priority"] != "REAL_TIME", key
    assert QOS["state/scene"]["reliable"] is False  # a teleoperation remote's scene: the newest is what counts


def test_bad_names_and_endpoints_are_refused():
    with pytest.raises(ValueError, match="device name"):
        Keys("a/b")
    with pytest.raises(ValueError, match="endpoint"):
        NetConfig(listen=["127.0.0.1:7447"])
    with pytest.raises(ValueError, match="router"):
        NetConfig(mode="client")


def test_served_node_counts_and_ignores_malformed_payloads():
    """Every bad payload on a served device's command keys is counted, the node answers its
    queries after them, and a good shape after them is displayed."""
    from digital_clay.remote import RemoteDevice

    endpoint = free_endpoint()
    node = serve_child("nettest", "--listen", endpoint)
    session = None
    try:
        session = NetConfig(connect=[endpoint]).open()
        keys = Keys("nettest")
        deadline = time.monotonic() + 10
        caps = None
        while caps is None and time.monotonic() < deadline:
            caps = query(session, keys.capabilities)
        assert caps is not None, "the node's capabilities queryable did not answer within 10 s"
        assert (caps["rows"], caps["cols"], caps["wire_version"]) == (5, 5, wire.WIRE_VERSION)
        foreign = bytearray(wire.encode_shape(1, 1, np.full((5, 5), 0.01)))
        foreign[2] = wire.WIRE_VERSION + 1
        for data in BAD:
            session.put(keys.shape, data)
        session.put(keys.shape, bytes(foreign))
        session.put(keys.touch_cmd, b"garbage")
        session.put(keys.mode, wire.encode_json(wire.KIND_MODE, 1, 1, {"mode": "no-such-mode"}))
        session.put(keys.shape, wire.encode_shape(1, 2, np.full((3, 3), 0.01)))  # the wrong size: refused
        session.put(keys.shape, wire.encode_shape(1, 3, np.full((5, 5), 0.015)))
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            stats = query(session, keys.stats)
            c = stats["counters"]
            if c["malformed"] + c["foreign_version"] >= len(BAD) + 2 and c["rejected"] >= 2:
                break
            time.sleep(0.1)
        assert c["malformed"] == len(BAD) + 1, c
        assert c["foreign_version"] == 1, c
        assert c["rejected"] == 2, c           # the unknown mode and the 3×3 shape
        remote = RemoteDevice(node.url)
        wait_idle(remote)
        heights = remote.telemetry()["heights_m"]
        assert np.max(np.abs(heights - 0.015)) < 1e-3, f"the good shape after the bad ones is not shown: {heights}"
        assert node.proc.poll() is None, "the node died"
    finally:
        if session is not None:
            session.close()
        code = node.stop()
    assert code == 0, "".join(node.lines[-20:])


@pytest.mark.parametrize("argv,message", [
    (["serve", "--mirror", "b"], "need --net-name"),
    (["serve", "--net-name", "a/b"], "device name"),
    (["serve", "--net-name", "a", "--listen", "7447"], "endpoint"),
    (["serve", "--net-name", "a", "--link-loss", "1.5"], "link loss"),
    (["link", "same", "same"], "different names"),
    (["tiles", "--grid", "2by2"], "ROWSxCOLS"),
])
def test_bad_network_options_are_refused_with_a_message(argv, message, capsys):
    from digital_clay import cli

    assert cli.main(argv) == 2
    assert message in capsys.readouterr().err
