"""`serve` and `sim-robot` as two processes (UDP on 127.0.0.1, a serial pseudo-terminal pair).

Nothing here asserts timing: the machine is shared. What is asserted: commands arrive, the robot
moves, the deadline-miss fraction is reported (and consistent with the per-tick record), and the
served log equals an offline, as-fast-as-possible replay of the stream it recorded (exactly, every
column but the measured ``solve_time_s``).
"""

from __future__ import annotations

import csv
import json
import os
import select
import signal
import subprocess
import sys
import threading
import time
import tty
from pathlib import Path

import numpy as np
import pytest
import yaml

from dancempc.cli import main
from dancempc.runtime import wire

TIMEOUT_S = 300.0
"""Generous: a loaded 2-core machine may take long to start Python and Pinocchio."""


@pytest.fixture
def experiment(tmp_path):
    data = yaml.safe_load(Path("experiments/ccl_push.yaml").read_text())
    data["estimator"] = {"calibration_samples": 50}
    data["corrector"]["mode"] = "paper"
    path = tmp_path / "exp.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def _start(args, **kw):
    return subprocess.Popen(
        [sys.executable, "-m", "dancempc.cli", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        **kw,
    )


def _wait_line(proc, prefix):
    end = time.monotonic() + TIMEOUT_S
    while time.monotonic() < end:
        ready, _, _ = select.select([proc.stdout], [], [], 1.0)
        if ready:
            line = proc.stdout.readline()
            if line.startswith(prefix):
                return line[len(prefix) :].strip()
            if not line and proc.poll() is not None:
                break
    proc.kill()
    raise AssertionError(f"no {prefix!r} line; stderr: {proc.stderr.read()}")


def _finish(proc, timeout=TIMEOUT_S):
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
        raise AssertionError(f"process did not end; stderr: {err}") from None
    return proc.returncode, out, err


def _stop_robot(robot):
    if robot.poll() is None:
        robot.send_signal(signal.SIGTERM)
    return _finish(robot)


def _rows(path):
    with open(path, newline="") as handle:
        return list(csv.DictReader(handle))


def _check_served(out: Path, robot_out: Path, experiment: Path, tmp_path: Path) -> None:
    metrics = json.loads((out / "metrics.json").read_text())
    n = metrics["ticks"]
    assert n == 100  # 2 s at 50 Hz
    # the deadline-miss fraction is reported and agrees with the per-tick record
    loop = _rows(out / "loop.csv")
    misses = sum(float(r["deadline_miss"]) for r in loop)
    assert metrics["deadline_misses"] == misses
    assert metrics["deadline_miss_fraction"] == pytest.approx(misses / n)
    assert 0.0 <= metrics["deadline_miss_fraction"] <= 1.0
    assert metrics["tick_time_median_s"] > 0.0
    assert metrics["imu_samples"] > 0 and metrics["link"]["received"]["O"] > 0
    assert metrics["commands_sent"] == n + 1  # every tick, then the final stop
    # the robot got commands and moved
    summary = json.loads((robot_out / "summary.json").read_text())
    assert summary["commands"] > 0
    assert summary["link"]["malformed_total"] == 0
    served = _rows(out / "timeseries.csv")
    x = np.array([float(r["x_m"]) for r in served])
    assert x[-1] - x[0] > 0.02  # CCL goes forward first
    # an offline replay of the recorded stream, as fast as possible, gives the same log
    offline = tmp_path / "offline"
    rc = main(
        ["serve", str(experiment), "--imu", f"replay:{out / 'uplink.csv'}", "--drive", "null:",
         "--speed", "inf", "--out", str(offline)]
    )  # fmt: skip
    assert rc == 0
    replayed = _rows(offline / "timeseries.csv")
    assert len(replayed) == len(served)
    for live, again in zip(served, replayed, strict=True):
        live.pop("solve_time_s")
        again.pop("solve_time_s")
        assert live == again  # tolerance: exact (same CSV text)


def test_serve_and_sim_robot_over_udp(experiment, tmp_path):
    out, robot_out = tmp_path / "served", tmp_path / "robot"
    serve = _start(
        ["serve", str(experiment), "--imu", "udp://127.0.0.1:0", "--drive", "reply:",
         "--duration", "2", "--imu-wait", "300", "--out", str(out)]
    )  # fmt: skip
    robot = None
    try:
        address = _wait_line(serve, "imu: listening on ")
        host, port = address.removeprefix("udp://").split(":")
        robot = _start(
            ["sim-robot", str(experiment), "--imu-to", address, "--drive-from",
             "udp://127.0.0.1:0", "--duration", "600", "--out", str(robot_out)]
        )  # fmt: skip
        # junk in the stream is counted and dropped, never fatal
        import socket

        junk = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        for _ in range(7):
            junk.sendto(b"not a packet", (host, int(port)))
        good = wire.encode_binary(wire.ImuPacket(0, 0.0, (0.0, 0.0, 0.0), (0.0, 0.0, 9.81)))
        junk.sendto(good[:-1] + bytes([good[-1] ^ 1]), (host, int(port)))  # bad CRC
        junk.close()
        rc, stdout, stderr = _finish(serve)
        assert rc == 0, stderr
        assert "deadline_miss_fraction" in stdout
    finally:
        if serve.poll() is None:
            serve.kill()
        if robot is not None:
            rc_robot, _, err_robot = _stop_robot(robot)
    assert rc_robot == 0, err_robot
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["link"]["malformed"] == {"length": 7, "checksum": 1}
    _check_served(out, robot_out, experiment, tmp_path)


class NullModem:
    """Two pseudo-terminals joined master to master (what socat or a null-modem cable does).

    No byte is lost, however slowly a side reads (a loaded machine): what a master cannot take
    now (``os.write`` wrote part of it, or none) waits in that direction's queue, in order.
    """

    def __init__(self) -> None:
        self.fds = []
        self.paths = []
        for _ in range(2):
            master, slave = os.openpty()
            tty.setraw(slave)
            os.set_blocking(master, False)
            self.fds.append((master, slave))
            self.paths.append(os.ttyname(slave))
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._relay, daemon=True)
        self._thread.start()

    def _relay(self) -> None:
        a, b = self.fds[0][0], self.fds[1][0]
        other = {a: b, b: a}
        pending = {a: bytearray(), b: bytearray()}  # bytes waiting to be written to each master
        while not self._stop.is_set():
            writers = [fd for fd, data in pending.items() if data]
            ready, writable, _ = select.select([a, b], writers, [], 0.05)
            for fd in ready:
                try:
                    pending[other[fd]] += os.read(fd, 65536)
                except (BlockingIOError, OSError):
                    pass  # nothing to read after all
            for fd in writable:
                try:
                    written = os.write(fd, pending[fd])
                except (BlockingIOError, OSError):
                    continue  # full: kept for the next round
                del pending[fd][:written]

    def close(self) -> None:
        self._stop.set()
        self._thread.join(10)
        for master, slave in self.fds:
            os.close(master)
            os.close(slave)


def test_serve_and_sim_robot_over_serial(experiment, tmp_path):
    modem = NullModem()
    out, robot_out = tmp_path / "served", tmp_path / "robot"
    robot_port = f"serial://{modem.paths[0]}?baud=921600"
    host_port = f"serial://{modem.paths[1]}?baud=921600"
    serve = _start(
        ["serve", str(experiment), "--imu", host_port, "--drive", host_port, "--duration", "2",
         "--imu-wait", "300", "--out", str(out)]
    )  # fmt: skip
    robot = None
    try:
        _wait_line(serve, "imu: listening on ")
        robot = _start(
            ["sim-robot", str(experiment), "--imu-to", robot_port, "--drive-from", robot_port,
             "--duration", "600", "--out", str(robot_out)]
        )  # fmt: skip
        rc, _, stderr = _finish(serve)
        assert rc == 0, stderr
    finally:
        if serve.poll() is None:
            serve.kill()
        if robot is not None:
            rc_robot, _, err_robot = _stop_robot(robot)
        modem.close()
    assert rc_robot == 0, err_robot
    _check_served(out, robot_out, experiment, tmp_path)


def test_bad_endpoint_is_a_clear_error(experiment, tmp_path, capsys):
    rc = main(["serve", str(experiment), "--imu", "tcp://x:1", "--drive", "null:", "--out",
               str(tmp_path / "o")])  # fmt: skip
    assert rc == 2
    err = capsys.readouterr().err
    assert "tcp://x:1" in err and "udp://HOST:PORT" in err
    assert not (tmp_path / "o").exists()


def _still_log(path: Path, n: int, gap: tuple[int, int] | None = None, rate_hz: float = 200.0):
    """A still, upright IMU log (CSV, SI units), optionally with samples [a, b) missing."""
    rng = np.random.default_rng(0)
    rows = ["t_s,gyr_x,gyr_y,gyr_z,acc_x,acc_y,acc_z"]
    for k in range(n):
        if gap and gap[0] <= k < gap[1]:
            continue
        g = rng.normal(0.0, 1e-3, 3)
        a = rng.normal(0.0, 1e-2, 3) + [0.0, 0.0, 9.81]
        rows.append(",".join(repr(float(x)) for x in (k / rate_hz, *g, *a)))
    path.write_text("\n".join(rows) + "\n")


def test_imu_timeout_brakes_and_the_loop_keeps_running(experiment, tmp_path):
    """A 1 s hole in the IMU stream: the supervisor stops the base (imu_timeout), no crash."""
    log = tmp_path / "imu.csv"
    # calibration 2 x 50 samples, then 3 s of music with samples 0.5 s .. 1.5 s missing
    n_cal = 100
    _still_log(log, n_cal + 600, gap=(n_cal + 100, n_cal + 300))
    out = tmp_path / "o"
    rc = main(["serve", str(experiment), "--imu", f"replay:{log}", "--drive", "null:",
               "--speed", "inf", "--duration", "3", "--out", str(out)])  # fmt: skip
    assert rc == 0
    rows = _rows(out / "timeseries.csv")
    assert len(rows) == 150
    t = np.array([float(r["t_s"]) for r in rows])
    states = [r["safety_state"] for r in rows]
    stopped = np.array(["imu_timeout" in s and s.startswith("stop") for s in states])
    # no stop before the hole + imu_timeout_s; stopped through the rest of the hole
    assert not stopped[t < 0.5 + 0.5].any()
    assert stopped[(t > 1.0 + 0.05) & (t < 1.5)].all()
    loop = _rows(out / "loop.csv")
    # tick 0 reads nothing (the calibration took every sample up to it), then the hole
    empty = [float(r["t_s"]) for r in loop if float(r["imu_samples"]) == 0]
    assert empty[0] == 0.0
    assert empty[1] == pytest.approx(0.52) and empty[-1] == pytest.approx(1.5)
    assert len(empty) == 1 + 50
    metrics = json.loads((out / "metrics.json").read_text())
    assert any(e["reason"] == "imu_timeout" for e in metrics["safety_events"])
    assert metrics["ticks_without_imu"] == len(empty)


def test_a_run_interrupted_in_a_tick_replays_to_the_same_ticks(experiment, tmp_path, monkeypatch):
    """Ctrl-C inside tick k (not in the sleep between ticks): the run directory holds ticks
    0..k-1, and a replay of its uplink.csv runs exactly those ticks, with the same log.

    Found by interrupting a served run inside the controller's tick: uplink.csv's ``end`` row
    named tick k, the tick read but never finished, so the replay ran one tick more.
    """
    from dancempc import controller as ctl

    log = tmp_path / "imu.csv"
    _still_log(log, 100 + 400)
    tick = ctl.Controller.tick

    def interrupted(self, t_s, base):
        if t_s >= 0.5 - 1e-9:
            raise KeyboardInterrupt
        return tick(self, t_s, base)

    served = tmp_path / "served"
    with monkeypatch.context() as patch:
        patch.setattr(ctl.Controller, "tick", interrupted)
        rc = main(["serve", str(experiment), "--imu", f"replay:{log}", "--drive", "null:",
                   "--speed", "inf", "--duration", "2", "--out", str(served)])  # fmt: skip
    assert rc == 0 and json.loads((served / "metrics.json").read_text())["interrupted"]
    live = _rows(served / "timeseries.csv")
    assert len(live) == 25  # ticks 0..24; tick 25 (t = 0.5 s) was interrupted
    again = tmp_path / "again"
    rc = main(["serve", str(experiment), "--imu", f"replay:{served / 'uplink.csv'}",
               "--drive", "null:", "--speed", "inf", "--out", str(again)])  # fmt: skip
    assert rc == 0
    replayed = _rows(again / "timeseries.csv")
    assert len(replayed) == len(live)
    for a, b in zip(live, replayed, strict=True):
        assert {k: v for k, v in a.items() if k != "solve_time_s"} == {
            k: v for k, v in b.items() if k != "solve_time_s"
        }
