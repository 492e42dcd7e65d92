"""The served loop's bookkeeping on an injected clock: pacing, deadline misses, replay."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dancempc.runtime import wire
from dancempc.runtime.loop import CalibrationError, run_loop
from dancempc.runtime.pacing import FreeRunPacer, GridPacer
from dancempc.runtime.replay import ReplaySource, UplinkRecorder
from dancempc.types import BaseState, ImuSample


class FakeClock:
    def __init__(self) -> None:
        self.t = 100.0
        self.sleeps: list[float] = []

    def __call__(self) -> float:
        return self.t

    def sleep(self, d: float) -> None:
        assert d > 0
        self.sleeps.append(d)
        self.t += d


@given(st.lists(st.floats(0.0, 0.05), min_size=1, max_size=60))
def test_grid_pacer_keeps_slots_on_the_grid(work):
    """Each tick starts at its grid slot, or at once if the last one overran it; a tick more
    than a period late restarts the grid there (and only then is time lost)."""
    clock = FakeClock()
    period = 0.02
    pacer = GridPacer(period, clock, clock.sleep)
    pacer.start()
    t0, k = clock.t, 0
    end_previous = None
    lost = 0.0
    for w in work:
        slot = t0 + k * period
        if end_previous is not None and end_previous > slot + period:  # restart expected
            lost += end_previous - slot
            t0, k, slot = end_previous, 0, end_previous
        start = clock.t
        assert start == pytest.approx(slot if end_previous is None else max(slot, end_previous))
        assert pacer.deadline() == pytest.approx(slot + period)
        clock.t += w
        end_previous = clock.t
        k += 1
        pacer.wait()
    if end_previous > t0 + k * period + period:  # the last wait restarted the grid too
        lost += end_previous - (t0 + k * period)
    assert pacer.slip_s == pytest.approx(lost)


def test_grid_pacer_catches_up_then_restarts_after_a_long_stall():
    clock = FakeClock()
    pacer = GridPacer(0.01, clock, clock.sleep)
    pacer.start()
    t0 = clock.t
    clock.t += 0.015  # late by half a period: next slot has begun, no sleep
    pacer.wait()
    assert clock.sleeps == [] and pacer.slip_s == 0.0
    pacer.wait()  # slot 2 at t0 + 0.02: sleep 5 ms
    assert clock.sleeps == [pytest.approx(0.005)] and clock.t == pytest.approx(t0 + 0.02)
    clock.t += 0.05  # a stall of five periods
    pacer.wait()
    assert pacer.slip_s == pytest.approx(0.04)
    assert pacer.deadline() == pytest.approx(clock.t + 0.01)


@dataclass
class Cmd:
    t_s: float
    velocity_world: np.ndarray
    velocity_body: np.ndarray
    mode: str = "normal"


class StubController:
    """Calibrates on 4 samples; each tick costs ``cost[k]`` seconds of the fake clock."""

    def __init__(self, clock: FakeClock, cost: list[float]) -> None:
        self.clock = clock
        self.cost = cost
        self.n_cal = 0
        self.seen: list[float] = []
        self.bases: list[BaseState] = []

    def calibrate(self, samples):
        self.n_cal += len(list(samples))
        return self.n_cal >= 4

    def observe(self, sample):
        self.seen.append(sample.t_s)

    def tick(self, t_s, base):
        k = len(self.bases)
        self.bases.append(base)
        self.clock.t += self.cost[k]
        v = np.array([0.1, 0.0, 0.0])
        return Cmd(t_s, v, v)


class ListSource:
    def __init__(self, batches):
        self.batches = list(batches)
        self.ticks: list[int | None] = []

    def start(self, tick):
        self.ticks.append(tick)

    def read(self, timeout_s):
        return self.batches.pop(0) if self.batches else []

    def base_state(self):
        return None


class ListSink:
    def __init__(self):
        self.sent = []

    def send(self, command):
        self.sent.append((command.t_s, command.mode))

    def send_twist(self, t_s, twist, mode):
        self.sent.append((t_s, mode))


def s(t):
    return ImuSample(t, np.zeros(3), np.array([0.0, 0.0, 9.81]))


def test_loop_counts_exactly_the_late_ticks_on_a_fake_clock():
    clock = FakeClock()
    dt = 0.02
    cost = [0.001, 0.019, 0.021, 0.001, 0.05, 0.001, 0.001]
    ctl = StubController(clock, cost)
    source = ListSource([[s(0.0), s(0.005)], [s(0.01), s(0.015)], [s(0.02)], [], [s(0.03)]])
    sink = ListSink()
    result = run_loop(
        ctl,
        source,
        sink,
        len(cost),
        dt,
        lambda c: (c.t_s,),
        pacer=GridPacer(dt, clock, clock.sleep),
        clock=clock,
        pose0=np.array([1.0, 0.0, 0.0]),
    )
    assert result.deadline_miss == [False, False, True, False, True, False, False]
    np.testing.assert_allclose(result.tick_time_s, cost)
    assert result.samples_per_tick == [1, 0, 1, 0, 0, 0, 0]
    assert sink.sent[-1] == (len(cost) * dt, "stop")  # brake after the last tick
    assert [t for t, _ in sink.sent[:-1]] == [k * dt for k in range(len(cost))]
    assert source.ticks == [None, None, *range(len(cost))]
    # no odometry: the base is dead-reckoned from the commands (0.1 m/s forward)
    assert [b.pose[0] for b in ctl.bases] == pytest.approx(
        [1.0 + 0.1 * dt * k for k in range(len(cost))]
    )
    # after the 50 ms stall the grid restarted: music time lags the wall by the slip
    assert result.wall_s - len(cost) * dt > 0.0


def test_no_imu_or_a_calibration_that_never_completes_is_an_error():
    clock = FakeClock()

    class Silent(ListSource):
        def read(self, timeout_s):
            clock.t += timeout_s
            return []

    with pytest.raises(CalibrationError, match="no IMU sample arrived"):
        run_loop(
            StubController(clock, []), Silent([]), ListSink(), 5, 0.02, lambda c: (),
            clock=clock, imu_wait_s=3.0,
        )  # fmt: skip
    assert clock.t == pytest.approx(100.0 + 3.0, abs=0.021)

    class Trickle(ListSource):  # one sample, then nothing: the calibration never completes
        def read(self, timeout_s):
            clock.t += timeout_s
            return [s(clock.t)] if clock.t < 200.03 else []

    clock.t = 200.0
    with pytest.raises(CalibrationError, match="calibration did not complete"):
        run_loop(
            StubController(clock, []), Trickle([]), ListSink(), 5, 0.02, lambda c: (),
            clock=clock, calibration_timeout_s=1.0, imu_wait_s=100.0,
        )  # fmt: skip
    assert clock.t == pytest.approx(200.02 + 1.0, abs=0.021)


def test_interrupt_ends_the_run_with_a_brake():
    clock = FakeClock()

    class Interrupting(StubController):
        def tick(self, t_s, base):
            if len(self.bases) == 3:
                raise KeyboardInterrupt
            return super().tick(t_s, base)

    sink = ListSink()
    result = run_loop(
        Interrupting(clock, [0.0] * 10),
        ListSource([[s(0), s(1), s(2), s(3)]]),
        sink,
        10,
        0.02,
        lambda c: (c.t_s,),
        clock=clock,
        pacer=FreeRunPacer(0.02, clock),
    )
    assert result.interrupted and result.n_ticks == 3
    assert sink.sent[-1] == (0.06, "stop")


packets_per_read = st.lists(st.lists(st.sampled_from("IO"), max_size=4), min_size=1, max_size=12)


@settings(max_examples=40, deadline=None)
@given(
    calibration=st.lists(st.lists(st.sampled_from("IO"), max_size=3), max_size=4),
    ticks=packets_per_read,
)
def test_replay_of_a_recording_returns_each_read_exactly(tmp_path_factory, calibration, ticks):
    """What the live loop consumed in each read, replay returns in the same read (bit-exact),
    up to the last read, also when the last reads got nothing."""
    path = tmp_path_factory.mktemp("rec") / "uplink.csv"
    rec = UplinkRecorder(path)
    seq = {"I": 0, "O": 0}
    t = [0.0]

    def make(kind):
        t[0] += 0.001
        k = seq[kind]
        seq[kind] += 1
        if kind == "I":
            return wire.ImuPacket(k, t[0], (0.1 * k, -0.0, math.nan), (1e-300, 2.0, 9.81))
        return wire.OdomPacket(
            k, t[0], (float(k), 2.0, 0.5), (0.1, 0.2, 0.3), (0.0, 0.0, 1.0 / 3.0)
        )

    live_cal, live_ticks = [], []
    for batch in calibration:
        rec.start_read(None)
        ps = [make(kind) for kind in batch]
        for p in ps:
            rec(p)
        if ps:
            live_cal.append(ps)
    for k, batch in enumerate(ticks):
        rec.start_read(k)
        ps = [make(kind) for kind in batch]
        for p in ps:
            rec(p)
        live_ticks.append(ps)
    rec.close()

    source = ReplaySource(path, 0.02)
    assert source.recorded
    # every tick read is replayed, also trailing ones that received nothing (the end row)
    assert source.last_tick == len(ticks) - 1
    seen: list = []

    class Seen:
        def start_read(self, tick):
            pass

        def __call__(self, packet):
            seen.append(packet)

    source.recorder = Seen()
    for batch in live_cal:
        source.start(None)
        source.read(0.0)
        assert [repr(p) for p in seen] == [repr(p) for p in batch]
        seen.clear()
    for k, batch in enumerate(live_ticks):
        source.start(k)
        samples = source.read(0.0)
        assert [repr(p) for p in seen] == [repr(p) for p in batch]
        assert len(samples) == sum(p.kind == "I" for p in batch)
        seen.clear()


def test_a_row_after_the_end_row_is_refused_with_its_line(tmp_path):
    """A recording appended to after it was closed is not a recording: LogFormatError names the
    line (a run directory's files are written once)."""
    from dancempc.errors import LogFormatError

    path = tmp_path / "uplink.csv"
    rec = UplinkRecorder(path)
    rec.start_read(0)
    rec(wire.ImuPacket(0, 0.001, (0.0, 0.0, 0.0), (0.0, 0.0, 9.81)))
    rec.close()
    lines = path.read_text().splitlines()
    assert lines[-1].split(",")[:2] == ["0", "end"]
    path.write_text("\n".join([*lines, lines[1]]) + "\n")
    with pytest.raises(LogFormatError, match="line 4.*after the 'end' row"):
        ReplaySource(path, 0.02)


def test_replay_of_an_imu_log_falls_into_ticks_by_time(tmp_path):
    path = tmp_path / "imu.csv"
    rows = ["t_s,gyr_x,gyr_y,gyr_z,acc_x,acc_y,acc_z"]
    rows += [f"{0.005 * k},0,0,{k},0,0,9.81" for k in range(40)]
    path.write_text("\n".join(rows) + "\n")
    source = ReplaySource(path, 0.02)
    assert not source.recorded and source.base_state() is None
    source.start(None)
    cal = source.read(0.0)
    assert [x.gyro_radps[2] for x in cal] == [0, 1, 2, 3]  # one control period per read
    for k in range(3):
        source.start(k)
        got = [x.gyro_radps[2] for x in source.read(0.0)]
        assert got == ([] if k == 0 else [4 * k, 4 * k + 1, 4 * k + 2, 4 * k + 3])


@settings(max_examples=40, deadline=None)
@given(
    offset_s=st.one_of(st.just(0.0), st.floats(1.0, 4e9), st.integers(1, 4 * 10**9).map(float)),
    per_tick=st.integers(1, 5),
    rate_hz=st.sampled_from([50.0, 100.0, 200.0]),
)
def test_replay_of_an_imu_log_does_not_depend_on_where_its_clock_starts(
    tmp_path_factory, offset_s, per_tick, rate_hz
):
    """Tick k gets the same samples whether the log's time starts at 0 or at a UNIX time.

    Found by replaying a log stamped from 1.7e9 s (a UNIX time) at 100 Hz into 50 Hz ticks: 31
    of 200 ticks got 1 or 3 samples instead of 2, as ``t - t_start`` at a tick boundary was off
    by the timestamps' rounding (2.4e-7 s there), more than the fixed 1e-9 s allowed.
    """
    dt = 1.0 / rate_hz
    period = dt / per_tick
    path = tmp_path_factory.mktemp("offset") / "imu.csv"
    rows = ["t_s,gyr_x,gyr_y,gyr_z,acc_x,acc_y,acc_z"]
    rows += [f"{offset_s + period * k!r},0,0,{k},0,0,9.81" for k in range(12 * per_tick)]
    path.write_text("\n".join(rows) + "\n")
    source = ReplaySource(path, dt)
    source.start(None)
    assert [x.gyro_radps[2] for x in source.read(0.0)] == list(range(per_tick))
    for k in range(11):
        source.start(k)
        got = [x.gyro_radps[2] for x in source.read(0.0)]
        assert got == ([] if k == 0 else list(range(per_tick * k, per_tick * (k + 1))))


def test_replay_of_a_broad_hdf5_log(tmp_path):
    h5py = pytest.importorskip("h5py")
    path = tmp_path / "trial.hdf5"
    n = 30
    with h5py.File(path, "w") as f:
        f.attrs["sampling_rate"] = 100.0
        f["imu_gyr"] = np.column_stack([np.arange(n), np.zeros(n), np.zeros(n)]).astype(float)
        f["imu_acc"] = np.tile([0.0, 0.0, 9.81], (n, 1))
    source = ReplaySource(path, 0.02)  # 2 samples per control period
    source.start(None)
    assert [x.gyro_radps[0] for x in source.read(0.0)] == [0.0, 1.0]
    source.start(0)
    assert source.read(0.0) == []
    source.start(1)
    assert [(x.t_s, x.gyro_radps[0]) for x in source.read(0.0)] == [(0.02, 2.0), (0.03, 3.0)]
