"""The wire protocol: round trips, corruption always detected, streams with bad packets."""

from __future__ import annotations

import math
import os
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dancempc.runtime import wire
from dancempc.runtime.links import (
    Downlink,
    LinkError,
    LinkStats,
    SerialTransport,
    UdpTransport,
    Uplink,
    parse_uri,
)
from dancempc.types import ImuSample

finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
maybe_nan = st.one_of(finite, st.just(math.nan))
seqs = st.integers(0, 2**32 - 1)
vec3 = st.tuples(finite, finite, finite)

imu_packets = st.builds(
    wire.ImuPacket,
    seqs,
    finite,
    st.tuples(maybe_nan, maybe_nan, maybe_nan),
    st.tuples(maybe_nan, maybe_nan, maybe_nan),
)
odom_packets = st.builds(wire.OdomPacket, seqs, finite, vec3, vec3, vec3)
command_packets = st.builds(wire.CommandPacket, seqs, finite, vec3, st.sampled_from(wire.MODES))
packets = st.one_of(imu_packets, odom_packets, command_packets)


def same(a: wire.Packet, b: wire.Packet) -> bool:
    """Equal, NaN equal to NaN, -0.0 distinct from 0.0 (bit-exact)."""
    if type(a) is not type(b) or a.seq != b.seq:
        return False
    va = (a.t_s, *a.values())
    vb = (b.t_s, *b.values())
    bits = np.array(va).view(np.uint64), np.array(vb).view(np.uint64)
    nan_a, nan_b = np.isnan(va), np.isnan(vb)
    return bool(np.all(nan_a == nan_b) and np.all((bits[0] == bits[1]) | nan_a)) and getattr(
        a, "mode", None
    ) == getattr(b, "mode", None)


@given(packets)
def test_binary_round_trip_is_bit_exact(packet):
    data = wire.encode_binary(packet)
    assert len(data) == wire.BINARY_SIZES[packet.kind]
    assert same(wire.decode_binary(data), packet)


@given(packets)
def test_text_round_trip_is_bit_exact(packet):
    line = wire.encode_text(packet)
    assert line.endswith(b"\r\n") and line.count(b"\n") == 1
    assert same(wire.decode_text(line), packet)


@given(packets, st.data())
def test_any_single_byte_corruption_of_a_binary_packet_is_detected(packet, data):
    raw = bytearray(wire.encode_binary(packet))
    i = data.draw(st.integers(0, len(raw) - 1))
    raw[i] ^= data.draw(st.integers(1, 255))
    with pytest.raises(wire.MalformedPacketError):
        wire.decode_binary(bytes(raw))


@given(packets, st.data())
def test_truncated_or_extended_binary_packet_is_detected(packet, data):
    raw = wire.encode_binary(packet)
    cut = data.draw(st.integers(0, len(raw) - 1))
    with pytest.raises(wire.MalformedPacketError, match="length|magic"):
        wire.decode_binary(raw[:cut])
    with pytest.raises(wire.MalformedPacketError, match="length"):
        wire.decode_binary(raw + b"\x00")


@given(packets, st.data())
def test_single_byte_change_of_a_text_line_is_detected_or_harmless(packet, data):
    raw = bytearray(wire.encode_text(packet))
    i = data.draw(st.integers(0, len(raw) - 1))
    new = data.draw(st.integers(0, 127).filter(lambda b: b != raw[i]))
    raw[i] = new
    try:
        decoded = wire.decode_text(bytes(raw))
    except wire.MalformedPacketError:
        return
    # only the line ending may change harmlessly (CR <-> LF): same packet
    assert i >= len(raw) - 2 and chr(new) in "\r\n"
    assert same(decoded, packet)


@settings(max_examples=300)
@given(st.binary(max_size=200))
def test_garbage_never_raises_anything_but_malformed(blob):
    for decode in (wire.decode_binary, wire.decode_text):
        try:
            decode(blob)
        except wire.MalformedPacketError as error:
            assert error.reason in wire.MALFORMED_REASONS


def test_malformed_reasons_name_the_problem():
    good = wire.encode_binary(wire.ImuPacket(1, 0.5, (0.0, 0.0, 0.0), (0.0, 0.0, 9.81)))
    cases = {
        "magic": b"XX" + good[2:],
        "version": good[:2] + b"\x07" + good[3:],
        "kind": good[:3] + b"Z" + good[4:],
        "length": good[:-1],
    }
    for reason, raw in cases.items():
        with pytest.raises(wire.MalformedPacketError) as info:
            wire.decode_binary(raw)
        assert info.value.reason == reason
    bad_t = wire.ImuPacket(1, math.inf, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    for enc, dec in (
        (wire.encode_binary, wire.decode_binary),
        (wire.encode_text, wire.decode_text),
    ):
        with pytest.raises(wire.MalformedPacketError) as info:
            dec(enc(bad_t))
        assert info.value.reason == "timestamp"
    with pytest.raises(wire.MalformedPacketError) as info:
        wire.decode_text(b"$DMI,1,2.0,3*00")
    assert info.value.reason == "checksum"
    body = "DMC,1,0.0,0.1,0.0,0.0,9"
    line = f"${body}*{wire._xor(body):02X}"
    with pytest.raises(wire.MalformedPacketError) as info:
        wire.decode_text(line)
    assert info.value.reason == "mode"


def test_documented_text_example_decodes():
    body = "DMI,7,12.5,0.01,-0.02,0.0,0.1,0.2,9.81"
    line = f"${body}*{wire._xor(body):02X}\r\n"
    packet = wire.decode_text(line)
    assert isinstance(packet, wire.ImuPacket)
    assert packet.seq == 7 and packet.t_s == 12.5
    assert packet.gyro_radps == (0.01, -0.02, 0.0) and packet.acc_mps2 == (0.1, 0.2, 9.81)


def test_sequence_numbers_count_losses_reorders_and_wrap():
    stats = LinkStats()

    def imu(seq):
        return wire.ImuPacket(seq, 0.0, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))

    assert stats.accept(imu(2**32 - 2))
    assert stats.accept(imu(2**32 - 1))
    assert stats.accept(imu(2))  # wraps: 0 and 1 lost
    assert stats.lost == 2
    assert not stats.accept(imu(1))  # older: dropped
    assert stats.out_of_order == 1
    assert stats.received["I"] == 3


@pytest.mark.parametrize(
    "uri",
    [
        "tcp://x:1",
        "udp://host",
        "udp://:5",
        "udp://h:99999",
        "serial://",
        "serial:///dev/x?bd=3",
        "serial:///dev/x?baud=-1",
        "replay:",
        "null:x",
        "nothing",
    ],
)
def test_bad_uris_are_refused_with_what_is_allowed(uri):
    with pytest.raises(LinkError, match="endpoint"):
        parse_uri(uri)


def test_good_uris_parse():
    assert parse_uri("udp://127.0.0.1:0").port == 0
    u = parse_uri("serial:///dev/ttyUSB0?baud=921600")
    assert (u.path, u.baud) == ("/dev/ttyUSB0", 921600)
    assert parse_uri("serial:///dev/ttyACM0").baud == 115200
    assert parse_uri("replay:runs/a/uplink.csv").path == "runs/a/uplink.csv"
    assert parse_uri("null:").scheme == "null"


def _sample(t, gz=0.0):
    return ImuSample(t_s=t, gyro_radps=np.array([0.0, 0.0, gz]), acc_mps2=np.array([0, 0, 9.81]))


def _read_until(uplink, n, timeout_s=20.0):
    got = []
    end = time.monotonic() + timeout_s
    while len(got) < n and time.monotonic() < end:
        got += uplink.read(0.05)
    return got


def test_udp_uplink_drops_malformed_packets_and_replies_to_the_robot():
    uplink = Uplink(UdpTransport(bind=("127.0.0.1", 0), reply=True))
    host, port = uplink.transport.local_uri.removeprefix("udp://").split(":")
    robot = Downlink(UdpTransport(bind=("127.0.0.1", 0), peer=(host, int(port))))
    junk = UdpTransport(peer=(host, int(port)))
    try:
        robot.send_odometry(
            0.0, np.array([1.0, 2.0, math.pi / 2]), np.array([0.5, 0, 0.1]), np.zeros(3)
        )
        for k in range(5):
            robot.send_imu(_sample(0.005 * (k + 1), gz=0.1 * k))
            junk.send(b"garbage")
        junk.send(wire.encode_binary(wire.CommandPacket(0, 0.0, (0.0, 0.0, 0.0))))
        got = _read_until(uplink, 5)
        assert [s.t_s for s in got] == [0.005 * (k + 1) for k in range(5)]
        assert got[-1].base_yaw_rate_radps == 0.1  # odometry's omega rides along
        assert uplink.stats.malformed["length"] == 5
        # a command packet is not something the controller takes: counted, dropped
        end = time.monotonic() + 10
        while uplink.stats.malformed.get("unexpected_kind", 0) < 1 and time.monotonic() < end:
            uplink.read(0.05)
        assert uplink.stats.malformed["unexpected_kind"] == 1
        base = uplink.base_state()
        assert base is not None
        np.testing.assert_allclose(base.pose, [1.0, 2.0, math.pi / 2])
        np.testing.assert_allclose(base.velocity, [0.0, 0.5, 0.1], atol=1e-15)  # body x = world y
        # reply: the command goes back to the robot's socket
        from dancempc.runtime.links import CommandSink

        CommandSink(uplink.transport).send_twist(0.02, np.array([0.1, 0.2, 0.3]), "reduced")
        commands = []
        end = time.monotonic() + 10
        while not commands and time.monotonic() < end:
            commands = robot.commands(0.05)
        assert commands[0].twist_body == (0.1, 0.2, 0.3) and commands[0].mode == "reduced"
    finally:
        for t in (uplink, robot, junk):
            t.close()


def test_serial_link_over_a_pseudo_terminal_pair():
    master, slave = os.openpty()
    path = os.ttyname(slave)
    uplink = Uplink(SerialTransport(path, 115200))
    try:
        lines = [
            wire.encode_text(wire.ImuPacket(k, 0.01 * k, (0.0, 0.0, 0.0), (0.0, 0.0, 9.8)))
            for k in range(4)
        ]
        stream = lines[0] + b"$DMI,garbage*00\r\n" + lines[1] + lines[2][:20]
        os.write(master, stream)
        got = _read_until(uplink, 2)
        os.write(master, lines[2][20:] + b"x" * 600 + b"\r\n" + lines[3])  # split line, overlong
        got += _read_until(uplink, 2)
        assert [s.t_s for s in got] == [0.0, 0.01, 0.02, 0.03]
        assert uplink.stats.malformed["checksum"] == 1
        assert uplink.transport.overlong == 1
    finally:
        uplink.close()
        os.close(master)
        os.close(slave)


def test_udp_drive_sink_sends_from_the_imu_socket_and_null_discards():
    from dancempc.runtime.links import open_controller_links

    robot = UdpTransport(bind=("127.0.0.1", 0))
    rport = int(robot.local_uri.rsplit(":", 1)[1])
    source, sink = open_controller_links("udp://127.0.0.1:0", f"udp://127.0.0.1:{rport}", 0.02)
    try:
        sink.send_twist(0.5, np.array([0.3, -0.1, 0.2]), "stop")
        got, end = [], time.monotonic() + 20
        while not got and time.monotonic() < end:
            got = robot.receive(0.05)
        packet = wire.decode_binary(got[0])
        assert isinstance(packet, wire.CommandPacket)
        assert (packet.t_s, packet.twist_body, packet.mode) == (0.5, (0.3, -0.1, 0.2), "stop")
        assert robot.last_sources[0] == source.transport._sock.getsockname()[:2]
    finally:
        sink.close()
        source.close()
        robot.close()
    with pytest.raises(LinkError, match="reply"):
        open_controller_links("replay:x.csv", "reply:", 0.02)
    with pytest.raises(LinkError, match="IMU source"):
        open_controller_links("null:", "null:", 0.02)


def _imu(seq: int, t_s: float = 0.0) -> wire.ImuPacket:
    return wire.ImuPacket(seq, t_s, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))


def test_a_robot_restart_is_counted_and_its_new_packets_never_taken():
    """The robot ran 1000 packets, rebooted and counts from 0 again: every new packet is
    dropped, also once its sequence passes the old one (before: accepted again from 1000 on,
    and the run resumed on a rebooted robot); one restart counted; old packets stay dropped."""
    stats = LinkStats(drop_after_restart=True)  # as the controller's Uplink has it
    assert all(stats.accept(_imu(k)) for k in range(1000))
    assert not any(stats.accept(_imu(k)) for k in range(1500))  # the new boot
    assert stats.restarts == 1
    assert stats.received["I"] == 1000 and stats.out_of_order == 1500
    assert not stats.accept(_imu(999)) and not stats.accept(_imu(5000))
    assert stats.as_dict()["restarts"] == 1
    robot_end = LinkStats()  # the robot's end: a new controller session is only counted
    assert all(robot_end.accept(_imu(k)) for k in range(1000))
    assert not any(robot_end.accept(_imu(k)) for k in range(1000))
    assert robot_end.restarts == 1 and robot_end.accept(_imu(1000))


def test_the_controller_uplink_drops_a_restarted_robot():
    from dancempc.runtime.links import Uplink

    assert Uplink(None, "").stats.drop_after_restart  # type: ignore[arg-type]


@settings(max_examples=200, deadline=None)
@given(
    start=st.integers(0, 2**32 - 1),
    delays=st.lists(st.integers(0, 30), min_size=10, max_size=400),
)
def test_reordering_by_less_than_the_restart_gap_is_never_a_restart(start, delays):
    """Each packet delayed by up to 30 places (so at most 31 behind the newest: fewer than
    RESTART_MIN_GAP), sequence numbers wrapping too: no restart, every packet taken or counted
    out of order."""
    order = sorted(range(len(delays)), key=lambda k: (k + delays[k], k))
    stats = LinkStats(drop_after_restart=True)
    taken = [stats.accept(_imu((start + k) % 2**32)) for k in order]
    assert stats.restarts == 0
    assert sum(taken) + stats.out_of_order == len(delays)
    assert taken[0] and stats.received["I"] == sum(taken)
