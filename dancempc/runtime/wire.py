"""The robot wire protocol: IMU and odometry up, velocity commands down (docs/hardware.md).

Three packet kinds, each with a sequence number ``seq`` (per kind and sender, wrapping at 2^32) and
a timestamp ``t_s``. Units are SI, frames REP-103 (x forward, y left, z up; angles
counter-clockwise about z).

``I`` -- one IMU sample, IMU frame (x forward, y left, z up on the torso disk)
    ``t_s``: sample time on the robot's monotonic clock [s]; ``gyro`` x, y, z [rad/s];
    ``acc`` specific force x, y, z [m/s^2] (+9.81 on z at rest). NaN is allowed in the six values
    (a sensor that flags a bad sample); the estimator bridges it.
``O`` -- wheel odometry
    ``t_s``: robot clock [s]; pose x [m], y [m], theta [rad] in the odometry frame (``odom``);
    twist vx [m/s], vy [m/s], omega [rad/s] in the body frame (``base_link``, as in
    ``nav_msgs/Odometry``); body acceleration ax, ay [m/s^2], alpha [rad/s^2] (zeros if unknown).
``C`` -- a velocity command
    ``t_s``: the controller's music time of the tick [s] (0 at the start of the routine); twist
    vx [m/s], vy [m/s], omega [rad/s] in the body frame (``base_link``, like ``cmd_vel``); the
    safety mode (0 normal, 1 reduced, 2 stop, 3 disabled).

Two encodings carry the same fields:

- **binary** (UDP, one packet per datagram), little-endian: ``b"DM"``, version ``u8`` (1),
  kind ``u8`` (ASCII ``I``/``O``/``C``), ``seq`` ``u32``, ``t_s`` ``f64``, the values as ``f64``
  (the mode as ``u8``), then the CRC-32 (zlib) of everything before it as ``u32``: 68, 92 and 45
  bytes.
- **text** (serial), one ASCII line per packet in the style of NMEA 0183:
  ``$DMI,<seq>,<t_s>,<gx>,<gy>,<gz>,<ax>,<ay>,<az>*HH`` then CR LF (``$DMO``, ``$DMC`` alike),
  where ``HH`` is the XOR of every byte between ``$`` and ``*`` as two upper-case hex digits.
  Numbers are decimal (``repr`` of a float round-trips exactly).

A packet that does not decode raises :class:`MalformedPacketError` with the reason (one of
:data:`MALFORMED_REASONS`); receivers count it and drop it.
"""

from __future__ import annotations

import math
import struct
import zlib
from dataclasses import dataclass
from typing import Final, Literal

import numpy as np

from dancempc.errors import DanceMpcError
from dancempc.types import ImuSample

__all__ = [
    "BINARY_SIZES",
    "MALFORMED_REASONS",
    "MODES",
    "CommandPacket",
    "ImuPacket",
    "MalformedPacketError",
    "OdomPacket",
    "Packet",
    "decode_binary",
    "decode_text",
    "encode_binary",
    "encode_text",
]

VERSION: Final = 1
MAGIC: Final = b"DM"
MODES: tuple[str, ...] = ("normal", "reduced", "stop", "disabled")
"""Safety modes of a command, by their wire code (index)."""
MALFORMED_REASONS: tuple[str, ...] = (
    "length",
    "magic",
    "version",
    "kind",
    "checksum",
    "fields",
    "number",
    "timestamp",
    "mode",
)
"""Why a packet was dropped (the keys of the ``malformed`` counts)."""

_HEADER = struct.Struct("<2sBBId")
_CRC = struct.Struct("<I")
_BODY = {"I": struct.Struct("<6d"), "O": struct.Struct("<9d"), "C": struct.Struct("<3dB")}
_N_VALUES = {"I": 6, "O": 9, "C": 4}
BINARY_SIZES: dict[str, int] = {k: _HEADER.size + b.size + _CRC.size for k, b in _BODY.items()}
"""Size in bytes of each kind's binary packet."""


class MalformedPacketError(DanceMpcError, ValueError):
    """A packet that does not decode; ``reason`` is one of :data:`MALFORMED_REASONS`."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"malformed packet ({reason}): {detail}")
        self.reason = reason


@dataclass(frozen=True)
class ImuPacket:
    """One IMU sample (kind ``I``)."""

    seq: int
    t_s: float
    gyro_radps: tuple[float, float, float]
    acc_mps2: tuple[float, float, float]
    kind: Literal["I"] = "I"

    def sample(
        self, base_yaw_rate_radps: float = 0.0, base_accel_body: np.ndarray | None = None
    ) -> ImuSample:
        """The :class:`~dancempc.types.ImuSample`, with the base's odometry if known."""
        return ImuSample(
            t_s=self.t_s,
            gyro_radps=np.array(self.gyro_radps, dtype=float),
            acc_mps2=np.array(self.acc_mps2, dtype=float),
            base_yaw_rate_radps=float(base_yaw_rate_radps),
            base_accel_body_mps2=(
                np.zeros(3) if base_accel_body is None else np.array(base_accel_body, dtype=float)
            ),
        )

    def values(self) -> tuple[float, ...]:
        """The six values in wire order."""
        return (*self.gyro_radps, *self.acc_mps2)


@dataclass(frozen=True)
class OdomPacket:
    """Wheel odometry (kind ``O``): pose in ``odom``, twist and acceleration in ``base_link``."""

    seq: int
    t_s: float
    pose: tuple[float, float, float]
    twist_body: tuple[float, float, float]
    accel_body: tuple[float, float, float] = (0.0, 0.0, 0.0)
    kind: Literal["O"] = "O"

    def values(self) -> tuple[float, ...]:
        """The nine values in wire order."""
        return (*self.pose, *self.twist_body, *self.accel_body)


@dataclass(frozen=True)
class CommandPacket:
    """A velocity command (kind ``C``): body twist and the safety mode."""

    seq: int
    t_s: float
    twist_body: tuple[float, float, float]
    mode: str = "normal"
    kind: Literal["C"] = "C"

    def values(self) -> tuple[float, ...]:
        """The three twist values in wire order (the mode follows as its code)."""
        return tuple(self.twist_body)


Packet = ImuPacket | OdomPacket | CommandPacket


def _check_seq(seq: int) -> int:
    seq = int(seq)
    if not 0 <= seq < 2**32:
        raise ValueError(f"seq must be in [0, 2^32), got {seq}")
    return seq


def _mode_code(mode: str) -> int:
    try:
        return MODES.index(mode)
    except ValueError:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}") from None


def encode_binary(packet: Packet) -> bytes:
    """The binary (UDP) encoding of ``packet``."""
    head = _HEADER.pack(MAGIC, VERSION, ord(packet.kind), _check_seq(packet.seq), packet.t_s)
    if isinstance(packet, CommandPacket):
        body = _BODY["C"].pack(*packet.twist_body, _mode_code(packet.mode))
    else:
        body = _BODY[packet.kind].pack(*packet.values())
    data = head + body
    return data + _CRC.pack(zlib.crc32(data))


def _build(kind: str, seq: int, t_s: float, values: tuple[float, ...], mode: int = 0) -> Packet:
    if not math.isfinite(t_s):
        raise MalformedPacketError("timestamp", f"t_s={t_s!r} is not finite")
    v = values
    if kind == "I":
        return ImuPacket(seq, t_s, (v[0], v[1], v[2]), (v[3], v[4], v[5]))
    if not all(math.isfinite(x) for x in v):
        raise MalformedPacketError("number", f"kind {kind} values must be finite, got {v}")
    if kind == "O":
        return OdomPacket(seq, t_s, (v[0], v[1], v[2]), (v[3], v[4], v[5]), (v[6], v[7], v[8]))
    if not 0 <= mode < len(MODES):
        raise MalformedPacketError("mode", f"mode code {mode} not in 0..{len(MODES) - 1}")
    return CommandPacket(seq, t_s, (v[0], v[1], v[2]), MODES[mode])


def decode_binary(data: bytes) -> Packet:
    """Decode one binary packet; raise :class:`MalformedPacketError` naming what is wrong."""
    if len(data) < _HEADER.size + _CRC.size:
        raise MalformedPacketError("length", f"{len(data)} bytes, shorter than any packet")
    magic, version, kind_code, seq, t_s = _HEADER.unpack_from(data)
    if magic != MAGIC:
        raise MalformedPacketError("magic", f"starts {magic!r}, expected {MAGIC!r}")
    if version != VERSION:
        raise MalformedPacketError("version", f"version {version}, this reader speaks {VERSION}")
    kind = chr(kind_code)
    if kind not in _BODY:
        raise MalformedPacketError("kind", f"kind {kind!r}, expected one of {sorted(_BODY)}")
    if len(data) != BINARY_SIZES[kind]:
        raise MalformedPacketError(
            "length", f"kind {kind}: {len(data)} bytes, expected {BINARY_SIZES[kind]}"
        )
    (crc,) = _CRC.unpack_from(data, len(data) - _CRC.size)
    if crc != zlib.crc32(data[: -_CRC.size]):
        raise MalformedPacketError("checksum", "CRC-32 does not match")
    body = _BODY[kind].unpack_from(data, _HEADER.size)
    if kind == "C":
        return _build(kind, seq, t_s, tuple(body[:3]), int(body[3]))
    return _build(kind, seq, t_s, tuple(body))


def _xor(text: str) -> int:
    acc = 0
    for byte in text.encode("ascii"):
        acc ^= byte
    return acc


def encode_text(packet: Packet) -> bytes:
    """The text (serial) line of ``packet``, ending in CR LF."""
    fields = [f"DM{packet.kind}", str(_check_seq(packet.seq)), repr(float(packet.t_s))]
    fields += [repr(float(x)) for x in packet.values()]
    if isinstance(packet, CommandPacket):
        fields.append(str(_mode_code(packet.mode)))
    body = ",".join(fields)
    return f"${body}*{_xor(body):02X}\r\n".encode("ascii")


def decode_text(line: bytes | str) -> Packet:
    """Decode one text line (with or without CR LF); raise :class:`MalformedPacketError`."""
    if isinstance(line, bytes):
        try:
            text = line.decode("ascii")
        except UnicodeDecodeError:
            raise MalformedPacketError("fields", "line is not ASCII") from None
    else:
        text = line
    text = text.rstrip("\r\n")
    if not text.startswith("$"):
        raise MalformedPacketError("magic", f"line does not start with '$': {text[:20]!r}")
    star = text.rfind("*")
    if star < 0 or len(text) != star + 3:
        raise MalformedPacketError("checksum", "no '*HH' checksum at the end of the line")
    body, digits = text[1:star], text[star + 1 :]
    if any(c not in "0123456789ABCDEF" for c in digits) or int(digits, 16) != _xor(body):
        raise MalformedPacketError("checksum", f"{digits!r} does not match {_xor(body):02X}")
    fields = body.split(",")
    head = fields[0]
    if len(head) != 3 or not head.startswith("DM"):
        raise MalformedPacketError("magic", f"sentence {head!r}, expected DMI, DMO or DMC")
    kind = head[2]
    if kind not in _N_VALUES:
        raise MalformedPacketError("kind", f"kind {kind!r}, expected one of {sorted(_N_VALUES)}")
    if len(fields) != 3 + _N_VALUES[kind]:
        raise MalformedPacketError(
            "fields", f"kind {kind}: {len(fields)} fields, expected {3 + _N_VALUES[kind]}"
        )
    try:
        seq = int(fields[1])
        numbers = [float(f) for f in fields[2:]]
    except ValueError as error:
        raise MalformedPacketError("number", str(error)) from None
    if not 0 <= seq < 2**32:
        raise MalformedPacketError("number", f"seq {seq} not in [0, 2^32)")
    if kind == "C":
        code = numbers[4]
        if code != int(code):
            raise MalformedPacketError("mode", f"mode {fields[-1]!r} is not an integer")
        return _build(kind, seq, numbers[0], tuple(numbers[1:4]), int(code))
    return _build(kind, seq, numbers[0], tuple(numbers[1:]))
