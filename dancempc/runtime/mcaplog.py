"""MCAP logs with ROS 2 message types, so Foxglove and the ROS 2 bag tools open a run.

Every ``run`` and ``serve`` writes ``log.mcap`` (profile ``ros2``, CDR-encoded, zstd chunks) next
to ``timeseries.csv``, through the ``mcap`` and ``mcap-ros2-support`` libraries. Topics (one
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
from collections.abc import Mapping
from pathlib import Path
from typing import IO, Any

import numpy as np

__all__ = ["MSGDEFS", "TOPICS", "McapLog", "quaternion_from_rpy", "write_run_mcap"]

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
_UNKNOWN = [-1.0] + [0.0] * 8
_ZERO9 = [0.0] * 9


def quaternion_from_rpy(roll: float, pitch: float, yaw: float) -> dict[str, float]:
    """The unit quaternion of intrinsic z-y'-x'' (yaw, pitch, roll) angles [rad], as x, y, z, w."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return {
        "x": sr * cp * cy - cr * sp * sy,
        "y": cr * sp * cy + sr * cp * sy,
        "z": cr * cp * sy - sr * sp * cy,
        "w": cr * cp * cy + sr * sp * sy,
    }


def _stamp(t_s: float) -> dict[str, int]:
    ns = int(round(t_s * 1e9))
    return {"sec": ns // 1_000_000_000, "nanosec": ns % 1_000_000_000}


def _f(value: Any) -> float:
    x = float(value)
    return x if math.isfinite(x) else math.nan


def _int_text(value: Any) -> str:
    x = float(value)
    return str(int(x)) if math.isfinite(x) else "nan"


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
        from mcap_ros2.writer import Writer

        self.path = Path(path)
        self.epoch_s = float(epoch_s)
        self._handle: IO[bytes] = self.path.open("wb")
        self._writer = Writer(self._handle)
        self._schemas = {
            name: self._writer.register_msgdef(name, text) for name, text in MSGDEFS.items()
        }
        if metadata:
            self._writer.add_metadata("dancempc", {k: str(v) for k, v in metadata.items()})
        self.messages = 0

    def _write(self, topic: str, t_s: float, message: dict[str, Any]) -> None:
        ns = int(round((self.epoch_s + t_s) * 1e9))
        self._writer.write_message(
            topic,
            self._schemas[TOPICS[topic]],
            message,
            log_time=max(ns, 0),
            sequence=self.messages,
        )
        self.messages += 1

    def _header(self, t_s: float, frame: str) -> dict[str, Any]:
        return {"stamp": _stamp(self.epoch_s + t_s), "frame_id": frame}

    def write_imu(self, t_s: float, gyro_radps: Any, acc_mps2: Any) -> None:
        """One raw IMU sample at music time ``t_s`` [s] (IMU frame)."""
        g, a = [_f(x) for x in gyro_radps], [_f(x) for x in acc_mps2]
        self._write(
            "/imu",
            t_s,
            {
                "header": self._header(t_s, "imu_link"),
                "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
                "orientation_covariance": _UNKNOWN,
                "angular_velocity": {"x": g[0], "y": g[1], "z": g[2]},
                "angular_velocity_covariance": _ZERO9,
                "linear_acceleration": {"x": a[0], "y": a[1], "z": a[2]},
                "linear_acceleration_covariance": _ZERO9,
            },
        )

    def _pose(self, topic: str, t_s: float, x: float, y: float, theta: float) -> None:
        self._write(
            topic,
            t_s,
            {
                "header": self._header(t_s, "odom"),
                "pose": {
                    "position": {"x": _f(x), "y": _f(y), "z": 0.0},
                    "orientation": quaternion_from_rpy(0.0, 0.0, _f(theta)),
                },
            },
        )

    def write_tick(self, row: Mapping[str, Any], loop: Mapping[str, float] | None = None) -> None:
        """One control tick from a ``timeseries.csv`` row (column name -> value).

        ``loop`` adds the ``dancempc/loop`` diagnostics (e.g. ``tick_time_s``,
        ``deadline_miss``) of ``serve``.
        """
        t = float(row["t_s"])
        theta = _f(row["theta_rad"])
        c, s = math.cos(theta), math.sin(theta)
        vx, vy, wz = (_f(row[k]) for k in ("vx_cmd_mps", "vy_cmd_mps", "omega_cmd_radps"))
        self._write(
            "/cmd_vel",
            t,
            {
                "header": self._header(t, "base_link"),
                "twist": {
                    "linear": {"x": c * vx + s * vy, "y": -s * vx + c * vy, "z": 0.0},
                    "angular": {"x": 0.0, "y": 0.0, "z": wz},
                },
            },
        )
        self._pose("/pose", t, row["x_m"], row["y_m"], theta)
        self._pose("/pose/desired", t, row["x_des_m"], row["y_des_m"], row["theta_des_rad"])
        self._pose("/pose/reference", t, row["x_ref_m"], row["y_ref_m"], row["theta_ref_rad"])
        self._write(
            "/torso",
            t,
            {
                "header": self._header(t, "base_link"),
                "orientation": quaternion_from_rpy(
                    _f(row["roll_rel_rad"]), _f(row["pitch_rel_rad"]), _f(row["twist_rel_rad"])
                ),
                "orientation_covariance": _ZERO9,
                "angular_velocity": {"x": 0.0, "y": 0.0, "z": 0.0},
                "angular_velocity_covariance": _UNKNOWN,
                "linear_acceleration": {"x": 0.0, "y": 0.0, "z": 0.0},
                "linear_acceleration_covariance": _UNKNOWN,
            },
        )
        state = str(row["safety_state"])
        status = str(row["solver_status"])
        fallback = str(row["fallback"])
        solver_level = 0 if not fallback else 1
        if status not in ("none", "solved", "solved_inaccurate"):
            solver_level = 2
        statuses = [
            {
                "level": _LEVEL.get(state.partition(":")[0], 1),
                "name": "dancempc/safety",
                "message": state,
                "hardware_id": "",
                "values": [
                    {"key": k, "value": repr(_f(row[k]))}
                    for k in ("force_x_n", "force_y_n", "torque_z_nm")
                    if k in row
                ],
            },
            {
                "level": solver_level,
                "name": "dancempc/solver",
                "message": status,
                "hardware_id": "",
                "values": [
                    {"key": "solve_time_s", "value": repr(_f(row["solve_time_s"]))},
                    {"key": "iterations", "value": _int_text(row["iterations"])},
                    {"key": "fallback", "value": fallback},
                ],
            },
        ]
        if loop is not None:
            miss = bool(loop.get("deadline_miss", 0.0))
            statuses.append(
                {
                    "level": (1 if miss else 0),
                    "name": "dancempc/loop",
                    "message": "deadline missed" if miss else "ok",
                    "hardware_id": "",
                    "values": [{"key": k, "value": repr(float(v))} for k, v in loop.items()],
                }
            )
        self._write("/diagnostics", t, {"header": self._header(t, ""), "status": statuses})

    def close(self) -> None:
        """Finish and close the file."""
        self._writer.finish()
        self._handle.close()


def write_run_mcap(
    path: str | Path,
    data: Mapping[str, np.ndarray],
    metadata: Mapping[str, str] | None = None,
    epoch_s: float = 0.0,
) -> Path:
    """Write the MCAP log of a finished run from its columns (``Run.data`` or a served run)."""
    log = McapLog(path, epoch_s, metadata)
    try:
        names = list(data)
        for values in zip(*(data[n] for n in names), strict=True):
            log.write_tick(dict(zip(names, values, strict=True)))
    finally:
        log.close()
    return Path(path)
