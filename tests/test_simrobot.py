"""The simulated robot on the wire: commands move it, it streams IMU and odometry, watchdog."""

from __future__ import annotations

import time

import numpy as np
import pytest

from dancempc import config as cfg
from dancempc.runtime import wire
from dancempc.runtime.links import Downlink, UdpTransport, Uplink
from dancempc.runtime.pacing import GridPacer
from dancempc.runtime.simrobot import run_sim_robot
from tests.test_runtime_loop import FakeClock


@pytest.fixture
def pair():
    uplink = Uplink(UdpTransport(bind=("127.0.0.1", 0), reply=True))
    host, port = uplink.transport.local_uri.removeprefix("udp://").split(":")
    robot = Downlink(UdpTransport(bind=("127.0.0.1", 0), peer=(host, int(port))))
    yield uplink, robot
    uplink.close()
    robot.close()


def _send_command(robot, twist, t_s=0.0):
    rh, rp = robot.transport._sock.getsockname()[:2]
    sender = UdpTransport(peer=(rh, rp))
    sender.send(wire.encode_binary(wire.CommandPacket(0, t_s, twist)))
    sender.close()
    end = time.monotonic() + 20
    import select

    while time.monotonic() < end:  # wait until the datagram is queued at the robot
        ready, _, _ = select.select([robot.transport._sock], [], [], 0.05)
        if ready:
            return
    raise AssertionError("command never arrived")


@pytest.mark.parametrize("kind", ["linear", "pinocchio"])
def test_commands_move_the_robot_and_it_streams_imu_and_odometry(pair, kind):
    uplink, robot = pair
    experiment = cfg.load("experiments/ccl_push.yaml").with_updates({"plant.kind": kind})
    clock = FakeClock()
    _send_command(robot, (0.2, 0.0, 0.0))
    result = run_sim_robot(
        experiment,
        robot,
        1.0,
        pacer=GridPacer(experiment.dt_s, clock, clock.sleep),
        clock=clock,
        command_timeout_s=0.5,
    )
    d = result.data
    n = len(d["robot_t_s"])
    assert n == 50 and result.commands == 1
    # the first 0.5 s at 0.2 m/s forward (heading 0), then the watchdog stops it
    assert np.all(d["vx_cmd_body_mps"][:25] == 0.2) and np.all(d["vx_cmd_body_mps"][26:] == 0.0)
    assert result.watchdog_ticks == 25 - 1 or result.watchdog_ticks == 25
    assert 0.05 < d["x_m"][-1] < 0.125  # 0.2 m/s for ~0.5 s, plus the motors lag
    assert abs(d["y_m"][-1]) < 1e-3
    # music time starts at the command's t_s; the person's push (1.5 s into the music) not yet
    assert d["music_t_s"][0] == pytest.approx(experiment.dt_s)
    assert np.all(d["human_force_x_n"] == 0.0)
    samples, end = [], time.monotonic() + 20
    while len(samples) < 200 and time.monotonic() < end:
        samples += uplink.read(0.05)
    assert len(samples) == 200  # 200 Hz for 1 s
    assert uplink.stats.malformed_total == 0 and uplink.stats.lost == 0
    base = uplink.base_state()
    assert base is not None and base.pose[0] == pytest.approx(d["x_m"][-1])
    assert np.mean([s.acc_mps2[2] for s in samples[:20]]) == pytest.approx(9.81, abs=0.2)


def test_the_human_pushes_in_music_time(pair):
    uplink, robot = pair
    experiment = cfg.load("experiments/ccl_push.yaml").with_updates({"plant.kind": "linear"})
    clock = FakeClock()
    _send_command(robot, (0.0, 0.0, 0.0), t_s=1.6)  # music time 1.6 s: the push is on
    result = run_sim_robot(
        experiment,
        robot,
        0.1,
        pacer=GridPacer(experiment.dt_s, clock, clock.sleep),
        clock=clock,
    )
    assert np.all(result.data["human_force_x_n"] > 0.0)


def test_a_refused_out_exits_2_before_the_robot_starts(tmp_path, capsys):
    """`sim-robot --out` that is a file or a non-empty directory: exit 2, named, untouched."""
    from dancempc.cli import main

    taken = tmp_path / "taken"
    taken.mkdir()
    (taken / "mine.txt").write_text("keep")
    a_file = tmp_path / "file"
    a_file.write_text("keep")
    for out in (taken, a_file):
        code = main(
            ["sim-robot", "experiments/ccl_push.yaml", "--imu-to", "udp://127.0.0.1:9",
             "--drive-from", "udp://127.0.0.1:0", "--duration", "1", "--out", str(out)]
        )  # fmt: skip
        assert code == 2
        assert str(out) in capsys.readouterr().err
    assert (taken / "mine.txt").read_text() == "keep" and a_file.read_text() == "keep"
