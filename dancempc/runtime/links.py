"""Byte transports (UDP, serial), the IMU sources and drive sinks built on them, and their URIs.

URIs (docs/hardware.md):

- ``udp://HOST:PORT``: as an IMU source, bind HOST:PORT and receive binary packets (port 0: the
  system picks one; :attr:`UdpTransport.local_uri` says which); as a drive sink, send to
  HOST:PORT (from the IMU socket when the IMU is on UDP too).
- ``reply:``: drive sink only: send the commands back to the address the last valid IMU or
  odometry packet came from (the robot then needs no fixed address for the controller).
- ``serial:///dev/ttyX?baud=N``: text lines over a serial port (pyserial), 115200 baud unless
  ``baud`` says otherwise. The IMU source and the drive sink may name the same port; it is opened
  once.
- ``replay:PATH``: IMU source only; see :mod:`dancempc.runtime.replay`.
- ``null:``: drive sink only: discard the commands.

A malformed packet is counted (:class:`LinkStats`) and dropped; a packet older than the last one of
its kind (by sequence number) is counted as out of order and dropped; a gap in the sequence numbers
is counted as lost packets.

A robot that restarts (reboots) mid-run starts its sequence numbers and its clock again near 0.
Its new packets are all older than the last one: they are dropped, so the base stops on
``safety.imu_timeout_s``. Once :data:`RESTART_RUN` consecutive sequence numbers arrive at least
:data:`RESTART_MIN_GAP` behind the expected one (no reordering does that), the link counts a
restart, logs it, and from then on drops every packet of that sender for the rest of the run:
before, the rebooted robot's packets were taken again once its sequence passed the old one, and
the run resumed on a robot with a new clock, reset odometry and an uncalibrated IMU. Restart
``serve`` to calibrate again. No old sequence number is ever accepted again (no replay).
"""

from __future__ import annotations

import errno
import logging
import math
import select
import socket
import time
import urllib.parse
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from dancempc.errors import DanceMpcError
from dancempc.robot.drive import rotation_world_to_body
from dancempc.runtime import wire
from dancempc.types import BaseState, ImuSample

RESTART_RUN = 3
"""Consecutive sequence numbers behind the expected one that show the robot restarted."""
RESTART_MIN_GAP = 64
"""... at least this many behind (a reordered packet is a few behind; 0.3 s at 200 Hz)."""

__all__ = [
    "DEFAULT_BAUD",
    "CommandSink",
    "LinkError",
    "LinkStats",
    "NullSink",
    "SerialTransport",
    "Transport",
    "UdpTransport",
    "Uplink",
    "parse_uri",
]

log = logging.getLogger(__name__)

DEFAULT_BAUD = 115200
"""Serial baud rate when the URI does not give one."""
MAX_LINE_BYTES = 512
"""A serial line longer than this without a newline is dropped (counted as ``length``)."""
_MAX_DATAGRAM = 2048


class LinkError(DanceMpcError, ValueError):
    """A URI that cannot be used, or a port that cannot be opened (the message says why)."""


@dataclass(frozen=True)
class Uri:
    """A parsed endpoint URI.

    Attributes
    ----------
    scheme
        ``udp``, ``serial``, ``replay``, ``reply`` or ``null``.
    host, port
        For ``udp``.
    path
        For ``serial`` (the device) and ``replay`` (the file).
    baud
        For ``serial``.
    text
        The URI as given.
    """

    scheme: str
    text: str
    host: str = ""
    port: int = 0
    path: str = ""
    baud: int = DEFAULT_BAUD


SCHEMES = ("udp", "serial", "replay", "reply", "null")


def parse_uri(text: str) -> Uri:
    """Parse an endpoint URI; raise :class:`LinkError` naming what is wrong and what is allowed."""
    allowed = (
        "udp://HOST:PORT, serial:///dev/ttyX?baud=N, replay:PATH, reply: (drive only), "
        "null: (drive only)"
    )
    scheme, sep, rest = text.partition(":")
    if not sep or scheme not in SCHEMES:
        raise LinkError(f"endpoint {text!r}: unknown scheme; allowed: {allowed}")
    if scheme in ("null", "reply"):
        if rest not in ("", "//"):
            raise LinkError(f"endpoint {text!r}: {scheme}: takes nothing after the colon")
        return Uri(scheme, text)
    if scheme == "replay":
        path = rest[2:] if rest.startswith("//") else rest
        if not path:
            raise LinkError(f"endpoint {text!r}: replay: needs a file path, e.g. replay:log.csv")
        return Uri(scheme, text, path=path)
    parsed = urllib.parse.urlsplit(text)
    if scheme == "udp":
        try:
            port = parsed.port
        except ValueError:
            port = None
        if not parsed.hostname or port is None or parsed.path not in ("", "/"):
            raise LinkError(f"endpoint {text!r}: expected udp://HOST:PORT (PORT 0..65535)")
        return Uri(scheme, text, host=parsed.hostname, port=port)
    query = urllib.parse.parse_qs(parsed.query)
    unknown = set(query) - {"baud"}
    if unknown:
        raise LinkError(f"endpoint {text!r}: unknown option(s) {sorted(unknown)}; allowed: baud")
    baud = DEFAULT_BAUD
    if "baud" in query:
        try:
            baud = int(query["baud"][-1])
        except ValueError:
            baud = 0
        if baud <= 0:
            raise LinkError(f"endpoint {text!r}: baud must be a positive integer")
    if not parsed.path or parsed.netloc:
        raise LinkError(f"endpoint {text!r}: expected serial:///dev/ttyX?baud=N")
    return Uri(scheme, text, path=parsed.path, baud=baud)


# ---------------------------------------------------------------------------------- transports


class Transport(Protocol):
    """Moves whole packets (datagrams or lines) of one encoding."""

    def encode(self, packet: wire.Packet) -> bytes:
        """The packet in this transport's encoding."""

    def decode(self, data: bytes) -> wire.Packet:
        """One received packet; raises :class:`~dancempc.runtime.wire.MalformedPacketError`."""

    def receive(self, timeout_s: float) -> list[bytes]:
        """Raw packets arrived since the last call; waits at most ``timeout_s`` for the first."""

    def send(self, data: bytes) -> bool:
        """Send one packet; False if it could not be sent now (never blocks for long)."""

    def close(self) -> None:
        """Release the port."""


class UdpTransport:
    """A UDP socket; binary packets, one per datagram.

    Parameters
    ----------
    bind
        ``(host, port)`` to bind (port 0: any free port), or None for an unbound sender.
    peer
        Where :meth:`send` sends; None until set or learnt (``reply``: the last sender).
    reply
        Send to the address the last received datagram came from.
    """

    def encode(self, packet: wire.Packet) -> bytes:
        """The binary encoding of ``packet``."""
        return wire.encode_binary(packet)

    def decode(self, data: bytes) -> wire.Packet:
        """Decode one binary packet."""
        return wire.decode_binary(data)

    def __init__(
        self,
        bind: tuple[str, int] | None = None,
        peer: tuple[str, int] | None = None,
        reply: bool = False,
    ) -> None:
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        if bind is not None:
            try:
                self._sock.bind(bind)
            except OSError as error:
                self._sock.close()
                raise LinkError(f"cannot bind udp://{bind[0]}:{bind[1]}: {error}") from None
        self._sock.setblocking(False)
        self.peer = peer
        self.reply = reply
        self.send_errors = 0
        self.last_sources: list[tuple[str, int]] = []
        """The sender of each datagram the last :meth:`receive` returned."""

    def accepted(self, index: int) -> None:
        """The ``index``-th datagram of the last receive was valid: reply to its sender."""
        if self.reply:
            self.peer = self.last_sources[index]

    @property
    def local_uri(self) -> str:
        """The bound address as a URI (with the port the system picked)."""
        host, port = self._sock.getsockname()[:2]
        return f"udp://{host}:{port}"

    def receive(self, timeout_s: float) -> list[bytes]:
        """Datagrams arrived since the last call (waits at most ``timeout_s`` for the first)."""
        out: list[bytes] = []
        self.last_sources = []
        if timeout_s > 0.0:
            ready, _, _ = select.select([self._sock], [], [], timeout_s)
            if not ready:
                return out
        while True:
            try:
                data, address = self._sock.recvfrom(_MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                return out
            except OSError as error:  # e.g. ICMP port unreachable reported on Linux
                if error.errno in (errno.ECONNREFUSED, errno.ECONNRESET):
                    continue
                raise
            out.append(data)
            self.last_sources.append(address[:2])

    def send(self, data: bytes) -> bool:
        """Send one datagram to :attr:`peer`; False if there is none yet or it failed."""
        return False if self.peer is None else self.send_to(data, self.peer)

    def send_to(self, data: bytes, address: tuple[str, int]) -> bool:
        """Send one datagram to ``address``; False if it failed (counted)."""
        try:
            self._sock.sendto(data, address)
            return True
        except OSError:
            self.send_errors += 1
            return False

    def close(self) -> None:
        """Close the socket."""
        self._sock.close()


class _SendTo:
    """Sends datagrams to a fixed address through a (possibly shared) UDP socket."""

    def encode(self, packet: wire.Packet) -> bytes:
        return wire.encode_binary(packet)

    def __init__(self, udp: UdpTransport, address: tuple[str, int], owned: bool) -> None:
        self._udp = udp
        self._address = address
        self._owned = owned

    def send(self, data: bytes) -> bool:
        return self._udp.send_to(data, self._address)

    def close(self) -> None:
        if self._owned:
            self._udp.close()


class Sender(Protocol):
    """What a command sink needs of its transport."""

    def encode(self, packet: wire.Packet) -> bytes:
        """The packet in this transport's encoding."""

    def send(self, data: bytes) -> bool:
        """Send one packet; False if it could not be sent now."""

    def close(self) -> None:
        """Release the port."""


class SerialTransport:
    """A serial port (pyserial); text lines, CR LF terminated.

    Parameters
    ----------
    path
        The device, e.g. ``/dev/ttyUSB0`` (a pseudo-terminal works too).
    baud
        Baud rate.
    """

    def encode(self, packet: wire.Packet) -> bytes:
        """The text encoding of ``packet``."""
        return wire.encode_text(packet)

    def decode(self, data: bytes) -> wire.Packet:
        """Decode one text packet."""
        return wire.decode_text(data)

    def __init__(self, path: str, baud: int = DEFAULT_BAUD) -> None:
        import serial

        try:
            self._port = serial.Serial(path, baudrate=baud, timeout=0, write_timeout=0.05)
        except (serial.SerialException, OSError, ValueError) as error:
            raise LinkError(f"cannot open serial port {path} at {baud} baud: {error}") from None
        self.path = path
        self._buffer = b""
        self.overlong = 0
        """Lines dropped for being longer than :data:`MAX_LINE_BYTES`."""
        self.send_errors = 0

    def receive(self, timeout_s: float) -> list[bytes]:
        """Complete lines arrived since the last call (waits at most ``timeout_s`` for bytes)."""
        port = self._port
        chunk = port.read(port.in_waiting or 1)
        if not chunk and timeout_s > 0.0:
            ready, _, _ = select.select([port.fileno()], [], [], timeout_s)
            if ready:
                chunk = port.read(port.in_waiting or 1)
        while chunk:
            self._buffer += chunk
            chunk = port.read(port.in_waiting) if port.in_waiting else b""
        *lines, self._buffer = self._buffer.split(b"\n")
        if len(self._buffer) > MAX_LINE_BYTES:
            self._buffer = b""
            self.overlong += 1
        out = []
        for line in lines:
            if len(line) > MAX_LINE_BYTES:
                self.overlong += 1
            elif line.strip():
                out.append(line)
        return out

    def send(self, data: bytes) -> bool:
        """Write one line; False if the port did not take it in time."""
        import serial

        try:
            self._port.write(data)
            return True
        except (serial.SerialException, OSError):
            self.send_errors += 1
            return False

    def close(self) -> None:
        """Close the port."""
        self._port.close()


# ----------------------------------------------------------------------------------- counting


@dataclass
class LinkStats:
    """What a receiver saw.

    Attributes
    ----------
    received
        Valid packets per kind (``I``, ``O``, ``C``).
    malformed
        Dropped malformed packets per reason (:data:`~dancempc.runtime.wire.MALFORMED_REASONS`
        and ``unexpected_kind`` for a valid packet of a kind this end does not take).
    lost
        Packets missing from the sequence numbers.
    out_of_order
        Packets older than one already received (dropped).
    restarts
        Restarts of the sender seen (module docstring).
    drop_after_restart
        After a restart, drop every packet (the controller's uplink from the robot); False (the
        robot's end, a new controller session): only counted, the old rule stays (dropped until
        the sequence passes the old one).
    """

    received: dict[str, int] = field(default_factory=lambda: {"I": 0, "O": 0, "C": 0})
    malformed: dict[str, int] = field(default_factory=dict)
    lost: int = 0
    out_of_order: int = 0
    restarts: int = 0
    drop_after_restart: bool = False
    _next_seq: dict[str, int] = field(default_factory=dict)
    _behind: dict[str, tuple[int, int]] = field(default_factory=dict)
    """Per kind: the last sequence number of the current run of old packets, and its length."""

    @property
    def malformed_total(self) -> int:
        """All malformed packets."""
        return int(sum(self.malformed.values()))

    def count_malformed(self, reason: str) -> None:
        """Count one dropped packet."""
        self.malformed[reason] = self.malformed.get(reason, 0) + 1

    def accept(self, packet: wire.Packet) -> bool:
        """Check ``packet``'s sequence number; True if it is new (count it), False if stale."""
        if self.restarts and self.drop_after_restart:
            self.out_of_order += 1
            return False
        expected = self._next_seq.get(packet.kind)
        if expected is not None:
            delta = (packet.seq - expected) % 2**32
            if delta >= 2**31:
                self.out_of_order += 1
                self._old(packet, expected)
                return False
            self.lost += delta
        self._behind.pop(packet.kind, None)
        self._next_seq[packet.kind] = (packet.seq + 1) % 2**32
        self.received[packet.kind] += 1
        return True

    def _old(self, packet: wire.Packet, expected: int) -> None:
        """An old packet: the robot restarted if it continues a long enough run far behind."""
        if (expected - packet.seq) % 2**32 < RESTART_MIN_GAP:
            self._behind.pop(packet.kind, None)
            return
        last, length = self._behind.get(packet.kind, (-2, 0))
        length = length + 1 if packet.seq == (last + 1) % 2**32 else 1
        self._behind[packet.kind] = (packet.seq, length)
        if length == RESTART_RUN:
            self.restarts += 1
            first = (packet.seq - length + 1) % 2**32
            if self.drop_after_restart:
                log.error(
                    "the robot restarted: %s packets went back from sequence %d to %d; its "
                    "packets are dropped for the rest of the run (the base stops on the IMU "
                    "timeout): restart serve to calibrate again",
                    packet.kind, (expected - 1) % 2**32, first,
                )  # fmt: skip
            else:
                log.warning(
                    "the sender restarted: %s packets went back from sequence %d to %d",
                    packet.kind, (expected - 1) % 2**32, first,
                )  # fmt: skip

    def as_dict(self) -> dict[str, Any]:
        """For ``metrics.json``."""
        return {
            "received": dict(self.received),
            "malformed": dict(sorted(self.malformed.items())),
            "malformed_total": self.malformed_total,
            "lost": self.lost,
            "out_of_order": self.out_of_order,
            "restarts": self.restarts,
        }


def decode_all(
    transport: Transport, raw: list[bytes], stats: LinkStats, kinds: str
) -> list[wire.Packet]:
    """Decode raw packets, count and drop the malformed, stale and unexpected ones."""
    out = []
    accepted = getattr(transport, "accepted", None)
    for i, data in enumerate(raw):
        try:
            packet = transport.decode(data)
        except wire.MalformedPacketError as error:
            stats.count_malformed(error.reason)
            log.debug("dropped %s", error)
            continue
        if packet.kind not in kinds:
            stats.count_malformed("unexpected_kind")
            continue
        if stats.accept(packet):
            out.append(packet)
            if accepted is not None:
                accepted(i)
    return out


def base_state_from_odometry(packet: wire.OdomPacket) -> BaseState:
    """The world-frame :class:`~dancempc.types.BaseState` of an odometry packet."""
    theta = packet.pose[2]
    to_world = rotation_world_to_body(theta).T
    return BaseState(
        pose=np.array(packet.pose, dtype=float),
        velocity=to_world @ np.array(packet.twist_body, dtype=float),
        accel=to_world @ np.array(packet.accel_body, dtype=float),
    )


# ------------------------------------------------------------------------ controller side


class Recorder(Protocol):
    """Receives every accepted packet (``uplink.csv``)."""

    def start_read(self, tick: int | None) -> None:
        """The next packets belong to control tick ``tick`` (None: a calibration read)."""

    def __call__(self, packet: wire.Packet) -> None:
        """Record one packet."""


class Uplink:
    """The IMU source of a live robot: IMU and odometry packets over one transport.

    Each IMU sample carries the latest odometry's yaw rate and body acceleration (the
    ``base_*`` fields of :class:`~dancempc.types.ImuSample`). ``recorder``, if set, is called with
    every accepted packet in arrival order (the served run's ``uplink.csv``).
    """

    def __init__(self, transport: Transport, uri: str = "") -> None:
        self.transport = transport
        self.uri = uri
        self.stats = LinkStats(drop_after_restart=True)
        self.recorder: Recorder | None = None
        self._odom: wire.OdomPacket | None = None
        self._last_imu_t = -math.inf
        self.last_packet_wall_s: float | None = None

    def start(self, tick: int | None) -> None:
        """The next read belongs to control tick ``tick`` (None: a calibration read)."""
        if self.recorder is not None:
            self.recorder.start_read(tick)

    def read(self, timeout_s: float) -> list[ImuSample]:
        """IMU samples arrived since the last call, in time order (at most ``timeout_s`` wait)."""
        raw = self.transport.receive(timeout_s)
        if raw:
            self.last_packet_wall_s = time.monotonic()
        return self.consume(decode_all(self.transport, raw, self.stats, "IO"))

    def consume(self, packets: list[wire.Packet]) -> list[ImuSample]:
        """Turn accepted packets into samples (odometry updates the base state)."""
        samples = []
        for packet in packets:
            if isinstance(packet, wire.OdomPacket):
                self._odom = packet
            elif isinstance(packet, wire.ImuPacket):
                if not packet.t_s > self._last_imu_t:
                    self.stats.out_of_order += 1
                    continue
                self._last_imu_t = packet.t_s
                odom = self._odom
                samples.append(
                    packet.sample(
                        odom.twist_body[2] if odom else 0.0,
                        np.array(odom.accel_body) if odom else None,
                    )
                )
            else:  # pragma: no cover - filtered by decode_all
                continue
            if self.recorder is not None:
                self.recorder(packet)
        return samples

    def base_state(self) -> BaseState | None:
        """The latest odometry, world frame; None before the first odometry packet."""
        return None if self._odom is None else base_state_from_odometry(self._odom)

    def close(self) -> None:
        """Close the transport."""
        self.transport.close()


class CommandSink:
    """Sends each tick's command (body twist + safety mode) as a ``C`` packet."""

    def __init__(self, transport: Sender, uri: str = "") -> None:
        self.transport = transport
        self.uri = uri
        self.sent = 0
        self.failed = 0
        self._seq = 0

    def send_twist(self, t_s: float, twist_body: np.ndarray, mode: str) -> None:
        """Send one command; a failure is counted, never raised."""
        v = [float(x) for x in twist_body]
        packet = wire.CommandPacket(
            self._seq, float(t_s), (v[0], v[1], v[2]), mode if mode in wire.MODES else "stop"
        )
        self._seq = (self._seq + 1) % 2**32
        if self.transport.send(self.transport.encode(packet)):
            self.sent += 1
        else:
            self.failed += 1

    def send(self, command: Any) -> None:
        """Send a :class:`~dancempc.controller.Command`."""
        self.send_twist(command.t_s, command.velocity_body, command.mode)

    def close(self) -> None:
        """Close the transport (a shared one is closed by its owner too; closing twice is ok)."""
        self.transport.close()


class NullSink:
    """``null:``: discards every command (counts them)."""

    uri = "null:"

    def __init__(self) -> None:
        self.sent = 0
        self.failed = 0

    def send_twist(self, t_s: float, twist_body: np.ndarray, mode: str) -> None:
        """Discard."""
        self.sent += 1

    def send(self, command: Any) -> None:
        """Discard."""
        self.sent += 1

    def close(self) -> None:
        """Nothing to release."""


# ------------------------------------------------------------------------------ robot side


class Downlink:
    """The robot's end: receives commands, sends IMU and odometry packets (``sim-robot``)."""

    def __init__(self, transport: Transport) -> None:
        self.transport = transport
        self.stats = LinkStats()
        self._seq = {"I": 0, "O": 0}
        self.sent = 0
        self.failed = 0

    def commands(self, timeout_s: float = 0.0) -> list[wire.CommandPacket]:
        """Commands arrived since the last call, oldest first."""
        raw = self.transport.receive(timeout_s)
        packets = decode_all(self.transport, raw, self.stats, "C")
        return [p for p in packets if isinstance(p, wire.CommandPacket)]

    def _send(self, packet: wire.Packet) -> None:
        if self.transport.send(self.transport.encode(packet)):
            self.sent += 1
        else:
            self.failed += 1

    def send_imu(self, sample: ImuSample) -> None:
        """Send one IMU sample."""
        g, a = sample.gyro_radps, sample.acc_mps2
        seq = self._seq["I"]
        self._seq["I"] = (seq + 1) % 2**32
        self._send(
            wire.ImuPacket(
                seq,
                float(sample.t_s),
                (float(g[0]), float(g[1]), float(g[2])),
                (float(a[0]), float(a[1]), float(a[2])),
            )
        )

    def send_odometry(
        self, t_s: float, pose: np.ndarray, twist_body: np.ndarray, accel_body: np.ndarray
    ) -> None:
        """Send one odometry packet (pose in ``odom``, twist and acceleration in the body)."""
        seq = self._seq["O"]
        self._seq["O"] = (seq + 1) % 2**32
        p, v, a = (np.asarray(x, dtype=float).tolist() for x in (pose, twist_body, accel_body))
        self._send(
            wire.OdomPacket(
                seq, float(t_s), (p[0], p[1], p[2]), (v[0], v[1], v[2]), (a[0], a[1], a[2])
            )
        )

    def close(self) -> None:
        """Close the transport."""
        self.transport.close()


# ------------------------------------------------------------------------------- factories


class _Ports:
    """Serial ports opened once per path (an IMU source and a drive sink may share one)."""

    def __init__(self) -> None:
        self.serial: dict[str, SerialTransport] = {}

    def open_serial(self, uri: Uri) -> SerialTransport:
        port = self.serial.get(uri.path)
        if port is None:
            port = self.serial[uri.path] = SerialTransport(uri.path, uri.baud)
        return port


def open_controller_links(imu_uri: str, drive_uri: str, dt_s: float) -> tuple[Uplink, Any]:
    """Open the IMU source and drive sink of ``serve``; raise :class:`LinkError` on a bad URI.

    Both URIs are checked before anything is opened; on an error nothing stays open.
    """
    imu, drive = parse_uri(imu_uri), parse_uri(drive_uri)
    if imu.scheme not in ("udp", "serial", "replay"):
        raise LinkError(
            f"--imu {imu_uri!r}: an IMU source is udp://HOST:PORT, serial:///dev/ttyX or "
            "replay:PATH"
        )
    if drive.scheme not in ("udp", "reply", "serial", "null"):
        raise LinkError(
            f"--drive {drive_uri!r}: a drive sink is udp://HOST:PORT, reply:, "
            "serial:///dev/ttyX or null:"
        )
    if drive.scheme == "reply" and imu.scheme != "udp":
        raise LinkError("--drive reply: needs a udp:// IMU source (it replies to its sender)")
    ports = _Ports()
    source: Uplink
    if imu.scheme == "udp":
        source = Uplink(UdpTransport(bind=(imu.host, imu.port)), imu.text)
    elif imu.scheme == "serial":
        source = Uplink(ports.open_serial(imu), imu.text)
    else:
        from dancempc.runtime.replay import ReplaySource

        source = ReplaySource(imu.path, dt_s)
    try:
        sink: Any
        if drive.scheme == "null":
            sink = NullSink()
        elif drive.scheme == "udp":
            own = source.transport if isinstance(source.transport, UdpTransport) else None
            udp = own if own is not None else UdpTransport()
            sink = CommandSink(
                _SendTo(udp, (drive.host, drive.port), owned=own is None), drive.text
            )
        elif drive.scheme == "reply":
            assert isinstance(source.transport, UdpTransport)
            source.transport.reply = True
            sink = CommandSink(source.transport, drive.text)
        else:
            sink = CommandSink(ports.open_serial(drive), drive.text)
    except BaseException:
        source.close()
        raise
    return source, sink


def open_robot_link(imu_to: str, drive_from: str) -> Downlink:
    """Open the robot's end (``sim-robot``): send IMU to ``imu_to``, receive ``drive_from``."""
    up, down = parse_uri(imu_to), parse_uri(drive_from)
    if up.scheme != down.scheme or up.scheme not in ("udp", "serial"):
        raise LinkError(
            f"--imu-to {imu_to!r} and --drive-from {drive_from!r}: both udp:// or both "
            "serial:// (the robot speaks one link)"
        )
    if up.scheme == "udp":
        return Downlink(UdpTransport(bind=(down.host, down.port), peer=(up.host, up.port)))
    ports = _Ports()
    port = ports.open_serial(up)
    if ports.open_serial(down) is not port:
        raise LinkError("sim-robot over serial: --imu-to and --drive-from must name the same port")
    return Downlink(port)
