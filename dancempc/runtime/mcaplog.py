"""MCAP logs with ROS 2 message types, so Foxglove and the ROS 2 bag tools open a run.

Every ``run`` and ``serve`` writes ``log.mcap`` (profile ``ros2``, CDR-encoded, zstd chunks) next
to ``timeseries.csv``, with the ``mcap`` library (the messages are CDR-encoded by :class:`Cdr`,
which agrees byte for byte with ``mcap-ros2-support``'s encoder and is faster). Topics (one
message per control tick unless said otherwise; frames REP-103/105):

========================  ==================================  ==================================
topic                     type                                content
========================  ==================================  ==================================
``/imu``                  ``sensor_msgs/msg/Imu``             each raw IMU sample (``serve``
                                                              only), frame ``imu_link``;
                                                              orientation unknown
                                                              (``orientation_covariance[0] = -1``)
``/torso``                ``sensor_msgs/msg/Imu``             the estimated torso tilt (roll,
                                                              pitch, twist) as orientation,
                                                              frame ``base_link``; rates unknown
``/cmd_vel``              ``geometry_msgs/msg/TwistStamped``  the command sent, body frame
                                                              ``base_link`` [m/s, rad/s]
``/pose``                 ``geometry_msgs/msg/PoseStamped``   the base pose in ``odom``
``/pose/desired``         ``geometry_msgs/msg/PoseStamped``   the music-timed desired pose
``/pose/reference``       ``geometry_msgs/msg/PoseStamped``   the corrected reference
``/diagnostics``          ``diagnostic_msgs/msg/              ``dancempc/safety`` (level OK /
                          DiagnosticArray``                   WARN reduced / ERROR stop, message
                                                              the ``safety_state``),
                                                              ``dancempc/solver`` (status, solve
                                                              time, iterations, fallback),
                                                              ``dancempc/loop`` (``serve``: tick
                                                              time, deadline miss)
========================  ==================================  ==================================

Stamps: ``header.stamp`` and the log time are ``epoch + t`` where ``t`` is music time [s]
(``run``: epoch 0, so the log starts at 0 s; ``serve``: the UNIX time of music time 0). An IMU
sample's music time is its robot timestamp minus the robot timestamp of the last calibration
sample.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import numpy as np

__all__ = [
    "MSGDEFS",
    "TOPICS",
    "Cdr",
    "McapLog",
    "Status",
    "encode_diagnostic_array",
    "encode_imu",
    "encode_pose_stamped",
    "encode_twist_stamped",
    "quaternion_from_rpy",
    "write_run_mcap",
]

_SEP = "=" * 80 + "\n"


def _msgdef(main: str, *deps: tuple[str, str]) -> str:
    return main + "".join(f"{_SEP}MSG: {name}\n{text}" for name, text in deps)


_TIME = ("builtin_interfaces/Time", "int32 sec\nuint32 nanosec\n")
_HEADER = ("std_msgs/Header", "builtin_interfaces/Time stamp\nstring frame_id\n")
_QUAT = ("geometry_msgs/Quaternion", "float64 x\nfloat64 y\nfloat64 z\nfloat64 w\n")
_VEC3 = ("geometry_msgs/Vector3", "float64 x\nfloat64 y\nfloat64 z\n")
_POINT = ("geometry_msgs/Point", "float64 x\nfloat64 y\nfloat64 z\n")

MSGDEFS: dict[str, str] = {
    "sensor_msgs/msg/Imu": _msgdef(
        "std_msgs/Header header\n"
        "geometry_msgs/Quaternion orientation\n"
        "float64[9] orientation_covariance\n"
        "geometry_msgs/Vector3 angular_velocity\n"
        "float64[9] angular_velocity_covariance\n"
        "geometry_msgs/Vector3 linear_acceleration\n"
        "float64[9] linear_acceleration_covariance\n",
        _HEADER, _TIME, _QUAT, _VEC3,
    ),
    "geometry_msgs/msg/TwistStamped": _msgdef(
        "std_msgs/Header header\ngeometry_msgs/Twist twist\n",
        _HEADER, _TIME,
        ("geometry_msgs/Twist", "geometry_msgs/Vector3 linear\ngeometry_msgs/Vector3 angular\n"),
        _VEC3,
    ),
    "geometry_msgs/msg/PoseStamped": _msgdef(
        "std_msgs/Header header\ngeometry_msgs/Pose pose\n",
        _HEADER, _TIME,
        (
            "geometry_msgs/Pose",
            "geometry_msgs/Point position\ngeometry_msgs/Quaternion orientation\n",
        ),
        _POINT, _QUAT,
    ),
    "diagnostic_msgs/msg/DiagnosticArray": _msgdef(
        "std_msgs/Header header\ndiagnostic_msgs/DiagnosticStatus[] status\n",
        _HEADER, _TIME,
        (
            "diagnostic_msgs/DiagnosticStatus",
            "byte OK=0\nbyte WARN=1\nbyte ERROR=2\nbyte STALE=3\n"
            "byte level\nstring name\nstring message\nstring hardware_id\n"
            "diagnostic_msgs/KeyValue[] values\n",
        ),
        ("diagnostic_msgs/KeyValue", "string key\nstring value\n"),
    ),
}  # fmt: skip
"""The ROS 2 message definitions (rosbag2's concatenated ``.msg`` form) of every topic type."""

TOPICS: dict[str, str] = {
    "/imu": "sensor_msgs/msg/Imu",
    "/torso": "sensor_msgs/msg/Imu",
    "/cmd_vel": "geometry_msgs/msg/TwistStamped",
    "/pose": "geometry_msgs/msg/PoseStamped",
    "/pose/desired": "geometry_msgs/msg/PoseStamped",
    "/pose/reference": "geometry_msgs/msg/PoseStamped",
    "/diagnostics": "diagnostic_msgs/msg/DiagnosticArray",
}
"""Topic -> message type."""

_LEVEL = {"normal": 0, "disabled": 0, "reduced": 1, "stop": 2}
_UNKNOWN = (-1.0,) + (0.0,) * 8
_ZERO9 = (0.0,) * 9
_IDENTITY = (0.0, 0.0, 0.0, 1.0)


def quaternion_from_rpy(roll: float, pitch: float, yaw: float) -> tuple[float, float, float, float]:
    """The unit quaternion (x, y, z, w) of intrinsic z-y'-x'' (yaw, pitch, roll) angles [rad]."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return (
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
        cr * cp * cy + sr * sp * sy,
    )


def _f(value: Any) -> float:
    return float(value)


def _int_text(value: Any) -> str:
    x = float(value)
    return str(int(x)) if math.isfinite(x) else "nan"


class Cdr:
    """A little-endian CDR (XCDR1, the ROS 2 default) message being encoded.

    Written for the fixed message types of this log because ``mcap-ros2-support``'s generic
    encoder spends about four times as long per tick (``benchmarks/serve_loop.py``); the tests
    check it byte for byte against that encoder and decode it with ``rosbags``.
    """

    __slots__ = ("buf",)

    def __init__(self) -> None:
        self.buf = bytearray(b"\x00\x01\x00\x00")  # encapsulation: CDR little-endian

    def _align(self, n: int) -> None:
        pad = -(len(self.buf) - 4) % n
        if pad:
            self.buf += bytes(pad)

    def u8(self, value: int) -> None:
        """One byte (``byte``/``uint8``)."""
        self.buf.append(value & 0xFF)

    def u32(self, value: int) -> None:
        """``uint32`` (also sequence lengths)."""
        self._align(4)
        self.buf += _U32.pack(value)

    def time(self, t_s: float) -> None:
        """``builtin_interfaces/Time`` from seconds."""
        ns = int(round(t_s * 1e9))
        self._align(4)
        self.buf += _TIME_S.pack(ns // 1_000_000_000, ns % 1_000_000_000)

    def string(self, text: str) -> None:
        """``string``: length with the terminating NUL, the bytes, NUL."""
        data = text.encode("utf-8")
        self.u32(len(data) + 1)
        self.buf += data
        self.buf.append(0)

    def f64(self, values: Sequence[float]) -> None:
        """Consecutive ``float64`` fields (aligned once: they pack with no padding)."""
        self._align(8)
        self.buf += struct.pack(f"<{len(values)}d", *values)

    def header(self, t_s: float, frame: str) -> None:
        """``std_msgs/Header``."""
        self.time(t_s)
        self.string(frame)


_U32 = struct.Struct("<I")
_TIME_S = struct.Struct("<iI")


_ENCAPSULATION = b"\x00\x01\x00\x00"  # CDR little-endian
_PADS = tuple(bytes(n) for n in range(8))


def _stamp(t_s: float) -> bytes:
    """``builtin_interfaces/Time`` from seconds (at offset 0: aligned)."""
    sec, nanosec = divmod(int(round(t_s * 1e9)), 1_000_000_000)
    return _TIME_S.pack(sec, nanosec)


_FRAMES: dict[str, bytes] = {}


def _frame_tail(frame: str) -> bytes:
    """The header's ``frame_id`` after its stamp, padded so that float64 fields follow aligned.

    A header is always at the start of the message (offset 0 after the encapsulation): its
    bytes, and so the padding after it, depend on the frame alone (what :meth:`Cdr.header`
    followed by :meth:`Cdr.f64` writes).
    """
    tail = _FRAMES.get(frame)
    if tail is None:
        c = Cdr()
        c.header(0.0, frame)
        c._align(8)
        tail = _FRAMES[frame] = bytes(c.buf[12:])
    return tail


def _fixed_message(t_s: float, frame: str, values: Sequence[float]) -> bytes:
    """A header and float64 fields: the bytes :class:`Cdr` writes, in one join."""
    return b"".join(
        (_ENCAPSULATION, _stamp(t_s), _frame_tail(frame), struct.pack(f"<{len(values)}d", *values))
    )


def encode_imu(
    t_s: float,
    frame: str,
    orientation: Sequence[float],
    orientation_covariance: Sequence[float],
    angular_velocity: Sequence[float],
    angular_velocity_covariance: Sequence[float],
    linear_acceleration: Sequence[float],
    linear_acceleration_covariance: Sequence[float],
) -> bytes:
    """``sensor_msgs/msg/Imu``; the orientation as x, y, z, w."""
    return _fixed_message(
        t_s, frame,
        (*orientation, *orientation_covariance, *angular_velocity, *angular_velocity_covariance,
         *linear_acceleration, *linear_acceleration_covariance),
    )  # fmt: skip


def encode_twist_stamped(
    t_s: float, frame: str, linear: Sequence[float], angular: Sequence[float]
) -> bytes:
    """``geometry_msgs/msg/TwistStamped``."""
    return _fixed_message(t_s, frame, (*linear, *angular))


def encode_pose_stamped(
    t_s: float, frame: str, position: Sequence[float], orientation: Sequence[float]
) -> bytes:
    """``geometry_msgs/msg/PoseStamped``; the orientation as x, y, z, w."""
    return _fixed_message(t_s, frame, (*position, *orientation))


_STRINGS: dict[str, bytes] = {}
"""CDR strings (length with the NUL, bytes, NUL) by text: the names, keys and states repeat."""


def _put_string(buf: bytearray, text: str) -> None:
    """:meth:`Cdr.string` into ``buf`` (a message whose encapsulation header is 4 bytes)."""
    encoded = _STRINGS.get(text)
    if encoded is None:
        data = text.encode("utf-8")
        encoded = _U32.pack(len(data) + 1) + data + b"\x00"
        if len(_STRINGS) < 4096:
            _STRINGS[text] = encoded
    buf += _PADS[-len(buf) % 4]
    buf += encoded


@dataclass(frozen=True)
class Status:
    """One ``diagnostic_msgs/msg/DiagnosticStatus``."""

    level: int
    name: str
    message: str
    values: tuple[tuple[str, str], ...] = ()
    hardware_id: str = ""


def encode_diagnostic_array(t_s: float, frame: str, statuses: Sequence[Status]) -> bytes:
    """``diagnostic_msgs/msg/DiagnosticArray``."""
    buf = bytearray(_ENCAPSULATION)
    buf += _stamp(t_s)
    _put_string(buf, frame)
    buf += _PADS[-len(buf) % 4]
    buf += _U32.pack(len(statuses))
    for st in statuses:
        buf.append(st.level & 0xFF)
        _put_string(buf, st.name)
        _put_string(buf, st.message)
        _put_string(buf, st.hardware_id)
        buf += _PADS[-len(buf) % 4]
        buf += _U32.pack(len(st.values))
        for key, value in st.values:
            _put_string(buf, key)
            _put_string(buf, value)
    return bytes(buf)


class McapLog:
    """An MCAP file being written; :meth:`close` finishes it (a file not closed is unreadable).

    Parameters
    ----------
    path
        The ``.mcap`` file to create.
    epoch_s
        UNIX time [s] of music time 0 (0 for a simulation).
    metadata
        Strings stored in the file's ``dancempc`` metadata record (experiment, mode, ...).
    """

    def __init__(
        self, path: str | Path, epoch_s: float = 0.0, metadata: Mapping[str, str] | None = None
    ) -> None:
        from mcap.well_known import MessageEncoding, Profile, SchemaEncoding
        from mcap.writer import CompressionType, Writer

        self.path = Path(path)
        self.epoch_s = float(epoch_s)
        self._handle: IO[bytes] = self.path.open("wb")
        self._writer = Writer(self._handle, compression=CompressionType.ZSTD)
        self._writer.start(profile=Profile.ROS2, library="dancempc")
        schemas = {
            name: self._writer.register_schema(name, SchemaEncoding.ROS2, text.encode())
            for name, text in MSGDEFS.items()
        }
        self._channels = {
            topic: self._writer.register_channel(topic, MessageEncoding.CDR, schemas[kind])
            for topic, kind in TOPICS.items()
        }
        if metadata:
            self._writer.add_metadata("dancempc", {k: str(v) for k, v in metadata.items()})
        self.messages = 0

    def _write(self, topic: str, t_s: float, data: bytes) -> None:
        ns = max(int(round((self.epoch_s + t_s) * 1e9)), 0)
        self._writer.add_message(
            channel_id=self._channels[topic], log_time=ns, publish_time=ns,
            sequence=self.messages, data=data,
        )  # fmt: skip
        self.messages += 1

    def write_imu(self, t_s: float, gyro_radps: Any, acc_mps2: Any) -> None:
        """One raw IMU sample at music time ``t_s`` [s] (IMU frame)."""
        stamp = self.epoch_s + t_s
        self._write(
            "/imu", t_s,
            encode_imu(stamp, "imu_link", _IDENTITY, _UNKNOWN, [float(x) for x in gyro_radps],
                       _ZERO9, [float(x) for x in acc_mps2], _ZERO9),
        )  # fmt: skip

    def write_tick(self, row: Mapping[str, Any], loop: Mapping[str, float] | None = None) -> None:
        """One control tick from a ``timeseries.csv`` row (column name -> value).

        ``loop`` adds the ``dancempc/loop`` diagnostics (e.g. ``tick_time_s``,
        ``deadline_miss``) of ``serve``.
        """
        t = float(row["t_s"])
        stamp = self.epoch_s + t
        theta = _f(row["theta_rad"])
        c, s = math.cos(theta), math.sin(theta)
        vx, vy, wz = (_f(row[k]) for k in ("vx_cmd_mps", "vy_cmd_mps", "omega_cmd_radps"))
        self._write(
            "/cmd_vel", t,
            encode_twist_stamped(stamp, "base_link", (c * vx + s * vy, -s * vx + c * vy, 0.0),
                                 (0.0, 0.0, wz)),
        )  # fmt: skip
        for topic, (kx, ky, kt) in _POSES.items():
            self._write(
                topic, t,
                encode_pose_stamped(stamp, "odom", (_f(row[kx]), _f(row[ky]), 0.0),
                                    quaternion_from_rpy(0.0, 0.0, _f(row[kt]))),
            )  # fmt: skip
        tilt = quaternion_from_rpy(
            _f(row["roll_rel_rad"]), _f(row["pitch_rel_rad"]), _f(row["twist_rel_rad"])
        )
        self._write(
            "/torso", t,
            encode_imu(stamp, "base_link", tilt, _ZERO9, (0.0, 0.0, 0.0), _UNKNOWN,
                       (0.0, 0.0, 0.0), _UNKNOWN),
        )  # fmt: skip
        state = str(row["safety_state"])
        status = str(row["solver_status"])
        fallback = str(row["fallback"])
        solver_level = 0 if not fallback else 1
        if status not in ("none", "solved", "solved_inaccurate"):
            solver_level = 2
        statuses = [
            Status(
                _LEVEL.get(state.partition(":")[0], 1), "dancempc/safety", state,
                tuple((k, repr(_f(row[k]))) for k in ("force_x_n", "force_y_n", "torque_z_nm")
                      if k in row),
            ),
            Status(
                solver_level, "dancempc/solver", status,
                (("solve_time_s", repr(_f(row["solve_time_s"]))),
                 ("iterations", _int_text(row["iterations"])), ("fallback", fallback)),
            ),
        ]  # fmt: skip
        if loop is not None:
            miss = bool(loop.get("deadline_miss", 0.0))
            statuses.append(
                Status(
                    1 if miss else 0, "dancempc/loop", "deadline missed" if miss else "ok",
                    tuple((k, repr(float(v))) for k, v in loop.items()),
                )
            )  # fmt: skip
        self._write("/diagnostics", t, encode_diagnostic_array(stamp, "", statuses))

    def close(self) -> None:
        """Finish and close the file."""
        self._writer.finish()
        self._handle.close()


_POSES = {
    "/pose": ("x_m", "y_m", "theta_rad"),
    "/pose/desired": ("x_des_m", "y_des_m", "theta_des_rad"),
    "/pose/reference": ("x_ref_m", "y_ref_m", "theta_ref_rad"),
}


def write_run_mcap(
    path: str | Path,
    data: Mapping[str, np.ndarray],
    metadata: Mapping[str, str] | None = None,
    epoch_s: float = 0.0,
    imu: Sequence[tuple[float, Any]] = (),
    loop: Mapping[str, np.ndarray] | None = None,
) -> Path:
    """Write the MCAP log of a finished run from its columns (``Run.data`` or a served run).

    ``imu`` holds ``(music_time_s, ImuSample)`` pairs (``/imu``); ``loop`` per-tick columns for
    the ``dancempc/loop`` diagnostics (``serve``).
    """
    log = McapLog(path, epoch_s, metadata)
    try:
        names = list(data)
        columns = [np.asarray(data[n]).tolist() for n in names]
        loop_names = list(loop or {})
        loop_columns = [np.asarray(loop[n]).tolist() for n in loop_names] if loop else []
        j = 0
        for k, values in enumerate(zip(*columns, strict=True)):
            row = dict(zip(names, values, strict=True))
            while j < len(imu) and imu[j][0] <= float(row["t_s"]) + 1e-9:
                log.write_imu(imu[j][0], imu[j][1].gyro_radps, imu[j][1].acc_mps2)
                j += 1
            extra = {n: c[k] for n, c in zip(loop_names, loop_columns, strict=True)} or None
            log.write_tick(row, extra)
        for t_music, sample in imu[j:]:
            log.write_imu(t_music, sample.gyro_radps, sample.acc_mps2)
    finally:
        log.close()
    return Path(path)
