"""MCAP logs: read back with independent decoders (rosbags' CDR, mcap-ros2-support's)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dancempc.runtime import mcaplog

rosbags_typesys = pytest.importorskip("rosbags.typesys")


@pytest.fixture(scope="module")
def typestore():
    return rosbags_typesys.get_typestore(rosbags_typesys.Stores.ROS2_HUMBLE)


def read(path, typestore):
    from mcap.reader import make_reader

    out: dict[str, list] = {}
    with open(path, "rb") as handle:
        reader = make_reader(handle)
        assert reader.get_header().profile == "ros2"
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            assert channel.message_encoding == "cdr"
            msg = typestore.deserialize_cdr(message.data, schema.name)
            out.setdefault(channel.topic, []).append((message.log_time, msg))
    return out


def test_message_definitions_match_ros2_humble(typestore):
    # our hand-written .msg texts parse to the same fields as the real ROS 2 types
    for name, text in mcaplog.MSGDEFS.items():
        types = rosbags_typesys.get_types_from_msg(text.split("=" * 80)[0], name)
        ours = types[name][1]
        theirs = typestore.fielddefs[name][1]
        assert [f[0] for f in ours] == [f[0] for f in theirs], name


def _columns(n, rng):
    from dancempc.simulate import COLUMNS

    data = {c: rng.normal(size=n) for c in COLUMNS}
    data["t_s"] = np.arange(n) * 0.02
    data["theta_rad"] = rng.uniform(-math.pi, math.pi, n)
    data["iterations"] = rng.integers(0, 50, n).astype(float)
    data["solver_status"] = np.array(["solved"] * n, dtype=object)
    data["fallback"] = np.array([""] * (n - 1) + ["shifted"], dtype=object)
    data["safety_state"] = np.array(
        ["normal"] * (n - 2) + ["reduced:startup", "stop:watchdog"], dtype=object
    )
    return data


def test_run_log_reads_back_with_rosbags(tmp_path, typestore):
    rng = np.random.default_rng(3)
    n = 40
    data = _columns(n, rng)
    path = mcaplog.write_run_mcap(tmp_path / "log.mcap", data, {"experiment": "x"})
    topics = read(path, typestore)
    assert set(topics) == set(mcaplog.TOPICS) - {"/imu"}
    assert all(len(v) == n for v in topics.values())
    for k, (log_time, msg) in enumerate(topics["/pose"]):
        assert log_time == round(data["t_s"][k] * 1e9)
        assert msg.header.frame_id == "odom"
        assert (msg.pose.position.x, msg.pose.position.y) == (data["x_m"][k], data["y_m"][k])
        q = msg.pose.orientation
        assert math.isclose(
            math.atan2(2 * q.w * q.z, 1 - 2 * q.z**2), data["theta_rad"][k], abs_tol=1e-12
        )
    for k, (_, msg) in enumerate(topics["/cmd_vel"]):
        # body twist rotated back to the world is the logged world command (tolerance 1e-12)
        th = data["theta_rad"][k]
        vx = math.cos(th) * msg.twist.linear.x - math.sin(th) * msg.twist.linear.y
        vy = math.sin(th) * msg.twist.linear.x + math.cos(th) * msg.twist.linear.y
        assert math.isclose(vx, data["vx_cmd_mps"][k], abs_tol=1e-12)
        assert math.isclose(vy, data["vy_cmd_mps"][k], abs_tol=1e-12)
        assert msg.twist.angular.z == data["omega_cmd_radps"][k]
        assert msg.header.frame_id == "base_link"
    last = topics["/diagnostics"][-1][1].status
    assert [s.name for s in last] == ["dancempc/safety", "dancempc/solver"]
    assert last[0].level == 2 and last[0].message == "stop:watchdog"
    assert (
        last[1].level == 1
        and dict((v.key, v.value) for v in last[1].values)["fallback"] == "shifted"
    )
    assert topics["/diagnostics"][-2][1].status[0].level == 1


def test_imu_topic_and_loop_diagnostics(tmp_path, typestore):
    from dancempc.types import ImuSample

    rng = np.random.default_rng(4)
    data = _columns(3, rng)
    imu = [
        (0.005 * k, ImuSample(0.005 * k, rng.normal(size=3), rng.normal(size=3))) for k in range(12)
    ]
    loop = {"tick_time_s": np.array([1e-3, 2e-3, 3e-2]), "deadline_miss": np.array([0.0, 0.0, 1.0])}
    path = mcaplog.write_run_mcap(tmp_path / "a.mcap", data, epoch_s=1000.0, imu=imu, loop=loop)
    topics = read(path, typestore)
    assert len(topics["/imu"]) == 12
    for (t_music, sample), (log_time, msg) in zip(imu, topics["/imu"], strict=True):
        assert log_time == round((1000.0 + t_music) * 1e9)
        assert msg.header.stamp.sec == int(1000.0 + t_music)
        assert [msg.angular_velocity.x, msg.angular_velocity.y, msg.angular_velocity.z] == list(
            sample.gyro_radps
        )
        assert msg.orientation_covariance[0] == -1.0  # REP-145: orientation not provided
    loop_status = topics["/diagnostics"][-1][1].status[-1]
    assert loop_status.name == "dancempc/loop" and loop_status.level == 1


text = st.text(st.characters(codec="utf-8", exclude_categories=("Cs",)), max_size=12)
f64 = st.floats(allow_nan=False, width=64)


@settings(max_examples=60, deadline=None)
@given(
    t=st.floats(0, 2e9),
    frame=text,
    v=st.lists(f64, min_size=6, max_size=6),
    statuses=st.lists(
        st.tuples(st.integers(0, 3), text, text, st.lists(st.tuples(text, text), max_size=3)),
        max_size=3,
    ),
)
def test_cdr_encoder_agrees_byte_for_byte_with_mcap_ros2(t, frame, v, statuses):
    from mcap_ros2._dynamic import serialize_dynamic

    def enc(name):
        return serialize_dynamic(name, mcaplog.MSGDEFS[name])[name]

    ns = int(round(t * 1e9))
    header = {"stamp": {"sec": ns // 10**9, "nanosec": ns % 10**9}, "frame_id": frame}
    twist = {
        "header": header,
        "twist": {
            "linear": dict(zip("xyz", v[:3], strict=False)),
            "angular": dict(zip("xyz", v[3:], strict=False)),
        },
    }
    assert mcaplog.encode_twist_stamped(t, frame, v[:3], v[3:]) == enc(
        "geometry_msgs/msg/TwistStamped"
    )(twist)
    pose = {
        "header": header,
        "pose": {
            "position": dict(zip("xyz", v[:3], strict=False)),
            "orientation": dict(zip("xyzw", v[2:], strict=False)),
        },
    }
    assert mcaplog.encode_pose_stamped(t, frame, v[:3], v[2:]) == enc(
        "geometry_msgs/msg/PoseStamped"
    )(pose)
    nine = (v * 2)[:9]
    imu = {
        "header": header,
        "orientation": dict(zip("xyzw", v[:4], strict=False)),
        "orientation_covariance": nine,
        "angular_velocity": dict(zip("xyz", v[:3], strict=False)),
        "angular_velocity_covariance": nine,
        "linear_acceleration": dict(zip("xyz", v[3:], strict=False)),
        "linear_acceleration_covariance": nine,
    }
    ours = mcaplog.encode_imu(t, frame, v[:4], nine, v[:3], nine, v[3:], nine)
    assert ours == enc("sensor_msgs/msg/Imu")(imu)
    diag = {
        "header": header,
        "status": [
            {
                "level": lv,
                "name": n,
                "message": m,
                "hardware_id": "",
                "values": [{"key": a, "value": b} for a, b in kv],
            }
            for lv, n, m, kv in statuses
        ],
    }
    ours = mcaplog.encode_diagnostic_array(
        t, frame, [mcaplog.Status(lv, n, m, tuple(kv)) for lv, n, m, kv in statuses]
    )
    assert ours == enc("diagnostic_msgs/msg/DiagnosticArray")(diag)


@given(st.floats(-3, 3), st.floats(-1.5, 1.5), st.floats(-3, 3))
def test_quaternion_is_unit_and_matches_scipy(roll, pitch, yaw):
    from scipy.spatial.transform import Rotation

    q = mcaplog.quaternion_from_rpy(roll, pitch, yaw)
    ref = Rotation.from_euler("ZYX", [yaw, pitch, roll]).as_quat()  # x, y, z, w
    assert math.isclose(sum(x * x for x in q), 1.0, abs_tol=1e-12)
    assert np.allclose(q, ref, atol=1e-12) or np.allclose(q, -ref, atol=1e-12)


def test_every_run_directory_has_a_log_that_matches_its_timeseries(tmp_path, typestore):
    from dancempc import config as cfg
    from dancempc import metrics, rundir, simulate

    experiment = cfg.load("experiments/ccl_push.yaml").with_updates(
        {"duration_s": 1.0, "plant.kind": "linear"}
    )
    run = simulate.run(experiment)
    out = rundir.write_run(run, metrics.compute(run), tmp_path / "run")
    topics = read(out / "log.mcap", typestore)
    n = len(run.data["t_s"])
    assert len(topics["/pose"]) == n and len(topics["/diagnostics"]) == n
    x = np.array([m.pose.position.x for _, m in topics["/pose"]])
    np.testing.assert_array_equal(x, run.data["x_m"])
    states = [m.status[0].message for _, m in topics["/diagnostics"]]
    assert states == [str(s) for s in run.data["safety_state"]]
