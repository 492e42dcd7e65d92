"""Campaigns over seeds (issue 18): engines agree, statistics are right, the CLI writes them."""

import csv
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from scipy import stats as sps

from dancempc import campaign
from dancempc.cli import main
from dancempc.metrics import METRIC_NAMES
from tests.conftest import EXPERIMENTS, experiment

# A short, cheap experiment. The 10 s solver time budget takes the wall clock (machine load) out of
# the results, so the engines must agree exactly.
SHORT = {"duration_s": 2.5, "plant.kind": "linear", "solver.time_budget_s": 10.0}
SEEDS = (0, 1, 2)
TWO = ("paper", "mpc")  # two modes keep the engine tests cheap; the third changes nothing here


def _comparable(result):
    return {
        (r.seed, r.mode): {k: v for k, v in r.metrics.items() if k not in campaign.TIMING_METRICS}
        for r in result.results
    }


@pytest.fixture(scope="module")
def local_one():
    return campaign.run_campaign(experiment("ccl_push", **SHORT), SEEDS, TWO, workers=1)


def _fake(values_by_mode):
    from dancempc.config import ExperimentConfig  # noqa: F401

    seeds = tuple(range(len(next(iter(values_by_mode.values())))))
    results = []
    for s in seeds:
        for mode, values in values_by_mode.items():
            results.append(campaign.SeedResult(s, mode, {"force_rms_n": float(values[s])}))
    return campaign.CampaignResult(
        experiment("ccl_push"), seeds, tuple(values_by_mode), tuple(results)
    )


def test_local_workers_give_identical_results(local_one):
    """Two local worker processes give bit-identical per-seed metrics to one (timing aside)."""
    two = campaign.run_campaign(experiment("ccl_push", **SHORT), SEEDS, TWO, workers=2)
    assert [(r.seed, r.mode) for r in two.results] == [(r.seed, r.mode) for r in local_one.results]
    assert _comparable(two) == _comparable(local_one)
    assert all(r.ok for r in local_one.results)


def test_seeds_differ(local_one):
    """Different seeds draw different sensor noise: the metrics are not all equal."""
    force = local_one.values("track_rms_m", "mpc", SEEDS)
    assert len(set(force.tolist())) == len(SEEDS)


def test_statistics_of_a_known_shift():
    """mpc = paper - 1 on every seed: difference mean -1 with a zero-width CI, small p."""
    paper = np.arange(20, dtype=float) * 0.37 + 5.0
    result = _fake({"paper": paper, "mpc": paper - 1.0})
    s = campaign.statistics(result, ["force_rms_n"])["force_rms_n"]
    assert s["difference"]["mean"] == pytest.approx(-1.0, abs=1e-12)
    assert s["difference"]["ci95_low"] == pytest.approx(-1.0, abs=1e-12)
    assert s["difference"]["ci95_high"] == pytest.approx(-1.0, abs=1e-12)
    assert s["paper"]["mean"] == pytest.approx(np.mean(paper), rel=1e-12)
    assert s["paper"]["std"] == pytest.approx(np.std(paper, ddof=1), rel=1e-12)
    assert s["paper"]["ci95_low"] < s["paper"]["mean"] < s["paper"]["ci95_high"]
    assert s["p_value"] < 1e-4
    assert s["n"] == 20


def test_statistics_agree_with_scipy_and_cover_the_mean():
    """Noisy paired data: p-value equals SciPy's Wilcoxon; the bootstrap CI of the difference
    contains the sample mean and lies within the t-interval widened by 50 %."""
    rng = np.random.default_rng(7)
    paper = rng.normal(10.0, 2.0, 40)
    mpc = paper + rng.normal(0.3, 1.0, 40)
    s = campaign.statistics(_fake({"paper": paper, "mpc": mpc}), ["force_rms_n"])["force_rms_n"]
    d = mpc - paper
    assert s["p_value"] == pytest.approx(sps.wilcoxon(mpc, paper).pvalue, rel=1e-12)
    low, high = s["difference"]["ci95_low"], s["difference"]["ci95_high"]
    assert low < d.mean() < high
    half = sps.t.ppf(0.975, d.size - 1) * d.std(ddof=1) / np.sqrt(d.size)
    assert high - low < 2 * 1.5 * half
    assert high - low > 2 * 0.5 * half


def test_no_difference_has_p_one():
    """Identical modes: difference 0 and p = 1 (Wilcoxon is undefined; defined here as 1)."""
    x = np.linspace(1.0, 2.0, 10)
    s = campaign.statistics(_fake({"paper": x, "mpc": x.copy()}), ["force_rms_n"])["force_rms_n"]
    assert s["difference"]["mean"] == 0.0
    assert s["p_value"] == 1.0


def test_failed_seed_is_reported_not_fatal(monkeypatch):
    """A run that raises is kept as an error; the others finish and are paired without it."""
    from dancempc import simulate

    original = simulate.run

    def flaky(config, *args, **kwargs):
        if config.seed == 1 and config.corrector.mode == "mpc":
            raise RuntimeError("deterministic test fault")
        return original(config, *args, **kwargs)

    monkeypatch.setattr(simulate, "run", flaky)
    result = campaign.run_campaign(experiment("ccl_push", **SHORT), SEEDS, TWO, workers=1)
    assert [(r.seed, r.mode) for r in result.failed] == [(1, "mpc")]
    assert "deterministic test fault" in result.failed[0].error
    assert result.paired_seeds() == [0, 2]
    assert campaign.statistics(result, ["force_rms_n"])["force_rms_n"]["n"] == 2


def test_bad_campaign_arguments_raise():
    """No seeds, repeated seeds, one mode, zero workers: ValueError naming the problem."""
    config = experiment("ccl_push", **SHORT)
    for kwargs, word in (
        ({"seeds": []}, "at least one seed"),
        ({"seeds": [1, 1]}, "distinct"),
        ({"seeds": [0], "modes": ("mpc",)}, "two distinct modes"),
        ({"seeds": [0], "workers": 0}, "workers"),
    ):
        with pytest.raises(ValueError, match=word):
            campaign.run_campaign(config, **kwargs)


def _short_yaml(tmp_path):
    import yaml

    data = yaml.safe_load((EXPERIMENTS / "ccl_push.yaml").read_text())
    data.update({"duration_s": 2.5})
    data["plant"] = {"kind": "linear"}
    data["solver"] = {"time_budget_s": 10.0}
    data["human"]["windows"][0]["magnitude_n"] = {"dist": "normal", "mean": 30, "std": 5, "low": 5}
    path = tmp_path / "short.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def test_cli_campaign_writes_every_output(tmp_path, capsys):
    """``compare --seeds 3``: per_seed.csv with every registry metric, statistics.json in the
    documented shape, table.txt, the figure; the drawn push magnitude is recorded per seed."""
    out = tmp_path / "camp"
    args = ["compare", str(_short_yaml(tmp_path)), "--seeds", "3", "--modes", "paper", "mpc"]
    assert main([*args, "--out", str(out)]) == 0
    rows = list(csv.DictReader((out / "per_seed.csv").open()))
    assert [(int(r["seed"]), r["mode"]) for r in rows] == [
        (s, m) for s in range(3) for m in ("paper", "mpc")
    ]
    assert set(METRIC_NAMES) <= set(rows[0])
    # every cell a number; a metric the run leaves null (partner_lag_s: no leading partner) is
    # empty, as a failed run's are (audit: it was the text None)
    assert all(r["partner_lag_s"] == "" for r in rows)
    assert all(
        math.isfinite(float(r[n])) for r in rows for n in METRIC_NAMES if n != "partner_lag_s"
    )
    draws = [float(r["draw:human.windows.0.magnitude_n"]) for r in rows]
    assert draws[0] == draws[1] and draws[0] != draws[2]  # paired within a seed, varies by seed
    stats = json.loads((out / "statistics.json").read_text())
    for name in METRIC_NAMES:
        entry = stats[name]
        assert set(entry["paper"]) == {"mean", "std", "ci95_low", "ci95_high"}
        assert set(entry["difference"]) == {"mean", "ci95_low", "ci95_high"}
        assert "p_value" in entry
    assert (out / "statistics.png").stat().st_size > 10_000
    assert "force_rms_n" in (out / "table.txt").read_text()
    assert "campaign directory" in capsys.readouterr().out


@pytest.mark.parametrize(
    "extra",
    [
        ["--seeds", "0"],
        ["--seeds", "99999999999999999999"],
        ["--seeds", "100001"],
        ["--seed-list", ",".join(str(i) for i in range(100_001))],
        ["--seed-list", "a,b"],
        ["--seed-list", "1,1"],
        ["--workers", "0"],
        ["--scheduler", "tcp://localhost:8786"],
        ["--seeds", "2", "--workers", "0"],
        ["--seeds", "2", "--seed", "3"],
        ["--seeds", "2", "--scheduler", "localhost:8786"],
        ["--seeds", "2", "--seed-list", "1,2"],
    ],
)
def test_cli_bad_campaign_arguments_exit_2(tmp_path, capsys, extra):
    """Contradictory or malformed campaign arguments: exit 2, a message, nothing written."""
    out = tmp_path / "camp"
    assert main(["compare", str(EXPERIMENTS / "ccl_push.yaml"), *extra, "--out", str(out)]) == 2
    assert "error" in capsys.readouterr().err
    assert not out.exists()


def _start(args, log):
    return subprocess.Popen(args, stdout=log, stderr=subprocess.STDOUT, env={**os.environ})


def test_dask_cluster_gives_the_local_results(tmp_path, local_one):
    """A scheduler and two workers as separate processes on 127.0.0.1: identical results."""
    pytest.importorskip("distributed")
    bin_dir = Path(sys.executable).parent
    file = tmp_path / "scheduler.json"
    log = (tmp_path / "dask.log").open("w")
    procs = [
        _start(
            [
                str(bin_dir / "dask"),
                "scheduler",
                "--host",
                "127.0.0.1",
                "--port",
                "0",
                "--no-dashboard",
                "--scheduler-file",
                str(file),
            ],
            log,
        )
    ]
    try:
        deadline = time.monotonic() + 120.0
        while not file.exists() and time.monotonic() < deadline:
            time.sleep(0.2)
        assert file.exists(), (tmp_path / "dask.log").read_text()
        for _ in range(2):
            procs.append(
                _start(
                    [
                        str(bin_dir / "dask"),
                        "worker",
                        "--scheduler-file",
                        str(file),
                        "--nthreads",
                        "1",
                        "--host",
                        "127.0.0.1",
                        "--no-dashboard",
                    ],
                    log,
                )
            )
        address = json.loads(file.read_text())["address"]
        assert address.startswith("tcp://127.0.0.1:")
        result = campaign.run_campaign(
            experiment("ccl_push", **SHORT), SEEDS, TWO, scheduler=address
        )
        assert _comparable(result) == _comparable(local_one)
    finally:
        for p in procs[::-1]:
            p.terminate()
        for p in procs:
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()
        log.close()


@pytest.mark.parametrize("start_method", ["fork", "spawn"])
@pytest.mark.parametrize("workers", [1, 2])
def test_map_local_keeps_the_order_and_raises(start_method, workers):
    """map_local: the results in the order of the calls, on any engine; a call's exception is
    raised in the caller; ``meanwhile`` runs once."""
    import operator

    from dancempc.campaign import map_local

    calls = [(float(i), 4.0) for i in range(7)]
    ran = []
    seen = []
    out = map_local(
        operator.truediv, calls, workers, lambda d, n: seen.append((d, n)), start_method,
        meanwhile=lambda: ran.append(1),
    )  # fmt: skip
    assert out == [i / 4.0 for i in range(7)]
    assert ran == [1] and seen[-1] == (7, 7) and len(seen) == 7
    with pytest.raises(ZeroDivisionError):
        map_local(operator.truediv, [(1.0, 2.0), (1.0, 0.0)], workers, None, start_method)


@pytest.mark.parametrize("start_method", ["fork", "spawn"])
def test_an_interrupted_map_local_exits_with_calls_still_queued(start_method, tmp_path):
    """An interrupt while calls wait in the pool's queue (arguments larger than a pipe holds,
    every worker busy for 600 s) ends the caller at once: the workers are killed, and neither
    the pool's clean-up nor the interpreter's exit waits for the calls still queued. The
    interrupt is deterministic: raised by ``meanwhile`` right after the calls are submitted."""
    code = (
        "import sys, time\n"
        "from dancempc.campaign import map_local\n"
        "def slow(payload, seconds):\n"
        "    time.sleep(seconds)\n"
        "def interrupt():\n"
        "    raise KeyboardInterrupt\n"
        "if __name__ == '__main__':\n"
        "    calls = [(bytes(4_000_000), 600.0) for _ in range(6)]  # 4 MB each: > a pipe\n"
        "    try:\n"
        f"        map_local(slow, calls, 2, start_method={start_method!r}, meanwhile=interrupt)\n"
        "    except KeyboardInterrupt:\n"
        "        print('interrupted', flush=True)\n"
    )
    script = tmp_path / "interrupted.py"  # a file: spawned workers import their function
    script.write_text(code)
    # a hang is the failure; 120 s is far above the ~1 s this takes on a loaded machine
    out = subprocess.run(
        [sys.executable, str(script)], capture_output=True, text=True, timeout=120, check=False
    )
    assert out.stdout.strip() == "interrupted", out.stderr[-2000:]
    assert out.returncode == 0


@pytest.mark.parametrize("start_method", ["fork", "spawn"])
def test_an_interrupt_while_a_result_is_half_written_exits(start_method, tmp_path):
    """A worker killed while it writes its result leaves half a message in the result pipe
    (found by interrupting ``compare`` at random times: 1 run in 25 never exited). Made
    deterministic: ``meanwhile`` writes a message header and part of its body into the pool's
    result pipe, then interrupts. The caller must still exit; before the fix the pool's reader
    thread waited for the rest of the message for ever, and the interpreter's exit joined it."""
    code = (
        "import os, struct, time\n"
        "import concurrent.futures\n"
        "from dancempc.campaign import map_local\n"
        "pools = []\n"
        "real_init = concurrent.futures.ProcessPoolExecutor.__init__\n"
        "def init(self, *args, **kwargs):\n"
        "    real_init(self, *args, **kwargs)\n"
        "    pools.append(self)\n"
        "concurrent.futures.ProcessPoolExecutor.__init__ = init\n"
        "def slow(x):\n"
        "    time.sleep(600)\n"
        "def half_a_result():\n"
        "    fd = pools[0]._result_queue._writer.fileno()\n"
        "    os.write(fd, struct.pack('!i', 1000) + bytes(10))  # 10 of 1000 bytes\n"
        "    raise KeyboardInterrupt\n"
        "if __name__ == '__main__':\n"
        "    try:\n"
        f"        map_local(slow, [(1,), (2,)], 2, start_method={start_method!r},\n"
        "                  meanwhile=half_a_result)\n"
        "    except KeyboardInterrupt:\n"
        "        print('interrupted', flush=True)\n"
    )
    script = tmp_path / "half.py"
    script.write_text(code)
    try:  # a hang is the failure; 120 s is far above the ~1 s this takes on a loaded machine
        out = subprocess.run(
            [sys.executable, str(script)], capture_output=True, text=True, timeout=120, check=False
        )
    except subprocess.TimeoutExpired:
        pytest.fail("the interrupted caller never exited (the pool's reader thread waits)")
    assert out.stdout.strip() == "interrupted", out.stderr[-2000:]
    assert out.returncode == 0


def test_an_interrupt_right_after_a_workers_fork_leaves_no_worker(tmp_path):
    """SIGTERM delivered in the parent just after a worker's fork (deterministic: os.fork is
    wrapped to send it there), before the pool records the new process: every worker is gone
    when map_local has raised. Without the interrupts held over the pool's start the worker
    of that fork survived its parent, running its call."""
    code = (
        "import os, signal, time\n"
        "from dancempc.campaign import map_local\n"
        "def slow(x):\n"
        "    time.sleep(600)\n"
        "def terminated(signum, frame):\n"
        "    raise KeyboardInterrupt\n"
        "if __name__ == '__main__':\n"
        "    signal.signal(signal.SIGTERM, terminated)\n"
        "    forked, real_fork = [], os.fork\n"
        "    def fork():\n"
        "        pid = real_fork()\n"
        "        if pid:\n"
        "            forked.append(pid)\n"
        "            os.kill(os.getpid(), signal.SIGTERM)\n"
        "        return pid\n"
        "    os.fork = fork\n"
        "    try:\n"
        "        map_local(slow, [(1,), (2,), (3,)], 2, start_method='fork')\n"
        "    except KeyboardInterrupt:\n"
        "        pass\n"
        "    alive = []\n"
        "    for pid in forked:\n"
        "        try:\n"
        "            state = open(f'/proc/{pid}/stat').read().split(')')[-1].split()[0]\n"
        "        except FileNotFoundError:\n"
        "            continue\n"
        "        if state != 'Z':\n"
        "            alive.append(pid)\n"
        "            os.kill(pid, signal.SIGKILL)  # do not leave it behind when this fails\n"
        "    print(len(forked), alive, flush=True)\n"
    )
    if not Path("/proc/self/stat").exists() or sys.platform != "linux":
        pytest.skip("needs Linux's /proc and fork")
    script = tmp_path / "forked.py"
    script.write_text(code)
    out = subprocess.run(
        [sys.executable, str(script)], capture_output=True, text=True, timeout=120, check=False
    )
    assert out.returncode == 0, out.stderr[-2000:]
    n_forked, alive = out.stdout.split(maxsplit=1)
    assert int(n_forked) >= 1 and alive.strip() == "[]"


def test_map_local_starts_the_costliest_first_and_keeps_the_order(monkeypatch):
    """With ``costs`` the pool is handed the calls costliest first (ties in call order); the
    results still come back in the order of the calls."""
    import concurrent.futures
    import operator

    from dancempc.campaign import map_local

    submitted = []

    class Recording(concurrent.futures.ProcessPoolExecutor):
        def submit(self, fn, /, *args, **kwargs):
            submitted.append(args)
            return super().submit(fn, *args, **kwargs)

    monkeypatch.setattr(concurrent.futures, "ProcessPoolExecutor", Recording)
    calls = [(float(i), 4.0) for i in range(5)]
    costs = [1.0, 3.0, 2.0, 3.0, 0.5]
    out = map_local(operator.truediv, calls, 2, None, "fork", costs=costs)
    assert out == [i / 4.0 for i in range(5)]
    assert submitted == [calls[1], calls[3], calls[2], calls[0], calls[4]]


def _freeze_count(_: int) -> int:
    import gc

    return gc.get_freeze_count()


@pytest.mark.skipif(sys.platform != "linux", reason="fork workers on Linux only")
def test_forked_workers_start_with_the_heap_frozen_and_the_caller_gets_it_back():
    """With fork, the workers start with this process's objects frozen out of the garbage
    collector (a collection there traverses only what the worker makes); ``meanwhile`` runs
    with them frozen too; afterwards this process's freeze count is what it was, also when a
    call raises. A spawned worker starts with nothing frozen."""
    import gc
    import operator

    from dancempc.campaign import map_local

    before = gc.get_freeze_count()
    during = []
    counts = map_local(
        _freeze_count, [(i,) for i in range(3)], 2, None, "fork",
        meanwhile=lambda: during.append(gc.get_freeze_count()),
    )  # fmt: skip
    assert min(counts) > 1000 and during[0] > 1000
    assert gc.get_freeze_count() == before
    with pytest.raises(ZeroDivisionError):
        map_local(operator.truediv, [(1.0, 0.0), (1.0, 2.0)], 2, None, "fork")
    assert gc.get_freeze_count() == before
    assert map_local(_freeze_count, [(0,), (1,)], 2, None, "spawn") == [0, 0]
