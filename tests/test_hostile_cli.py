"""Issue 15, property: whatever the input, `run`, `compare`, `tune` and `estimate` either succeed
(exit 0) or exit 2 with a `dancempc: error:` message: never a traceback, within bounded time and
memory.

Inputs: random bytes as the YAML or the log; random YAML documents; and valid experiments with
one key (any key of the generated configuration reference) set to a random value of a random
type. The commands run in this process (an exception other than the package's own fails the
test). Cost stays small: the base experiment lasts 0.1 s on the linear plant, few examples, and
the hypothesis deadline is generous for a loaded machine. A separate test runs the hostile files
that used to take gigabytes in a subprocess under a memory limit.
"""

from __future__ import annotations

import contextlib
import io
import resource
import subprocess
import sys
import typing
from pathlib import Path
from typing import Any

import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dancempc import config as cfg
from dancempc.cli import main
from tests.conftest import EXPERIMENTS

DATA = Path(__file__).resolve().parent / "data"
DEADLINE_MS = 120_000  # per example; a short run takes ~1 s on an idle machine
HOSTILE = settings(
    max_examples=12,
    deadline=DEADLINE_MS,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)

BASE: dict[str, Any] = yaml.safe_load((EXPERIMENTS / "ccl_push.yaml").read_text())
BASE.update({"duration_s": 0.1, "plant": {"kind": "linear", "rate_hz": 200.0}})
BASE["estimator"] = {"calibration_samples": 10}
BASE["corrector"] = {"mpc": {"horizon": 5}}
BASE["solver"] = {"time_budget_s": 1.0}

COST_KEYS = (
    "duration_s",
    "rate_hz",
    "calibration_samples",
    "horizon",
    "max_iter",
    "routine",
    "tempo_bpm",
    "beats",
    "iter_limit",
)
"""Keys whose valid values legitimately make a run long; they are not mutated here."""


def _keys() -> list[str]:
    """Every leaf key of the schema (dotted), from the pydantic models themselves."""
    from pydantic import BaseModel

    keys: list[str] = []

    def walk(model: type[BaseModel], prefix: str) -> None:
        for name, info in model.model_fields.items():
            key = f"{prefix}{name}"
            nested = [m for m, _ in cfg._models_in(info.annotation) if not key.endswith("base_dir")]
            if nested and typing.get_origin(info.annotation) is not list:
                walk(nested[0], f"{key}.")
            elif name != "base_dir" and not any(part in key for part in COST_KEYS):
                keys.append(key)

    walk(cfg.ExperimentConfig, "")
    return keys


KEYS = _keys()

scalars = (
    st.none()
    | st.booleans()
    | st.integers(-(10**12), 10**12)
    | st.floats(allow_nan=True, allow_infinity=True)
    | st.sampled_from([0, -1, 1e308, -1e308, 1e-320, "2 deg", "no", "yes", "", "nan", "1e9"])
    | st.text(max_size=20)
)
values = st.recursive(
    scalars,
    lambda inner: (
        st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4)
    ),
    max_leaves=10,
)


def _invoke(argv: list[str]) -> tuple[int, str]:
    """Run the CLI in this process; return (exit code, stderr). Any other exception fails."""
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        try:
            code = main(argv)
        except SystemExit as exit_:  # argparse
            code = int(exit_.code or 0)
    return code, err.getvalue()


def _assert_clean(code: int, err: str) -> None:
    assert "Traceback" not in err
    assert code in (0, 2), (code, err[-2000:])
    if code == 2:
        assert "error:" in err, err[-2000:]


def _set(data: dict[str, Any], key: str, value: Any) -> None:
    node = data
    parts = key.split(".")
    for part in parts[:-1]:
        child = node.get(part)
        if not isinstance(child, dict):
            child = {}
            node[part] = child
        node = child
    node[parts[-1]] = value


def _fresh(tmp_path_factory: Any) -> Path:
    return tmp_path_factory.mktemp("hostile")


@HOSTILE
@given(raw=st.binary(max_size=2000))
def test_random_bytes_as_the_experiment(tmp_path_factory, raw):
    folder = _fresh(tmp_path_factory)
    path = folder / "exp.yaml"
    path.write_bytes(raw)
    for command in ("run", "compare"):
        code, err = _invoke([command, str(path), "--out", str(folder / command)])
        _assert_clean(code, err)
        assert code == 2  # bytes are never a whole experiment


@HOSTILE
@given(document=values)
def test_random_yaml_documents(tmp_path_factory, document):
    folder = _fresh(tmp_path_factory)
    path = folder / "exp.yaml"
    path.write_text(yaml.safe_dump(document))
    code, err = _invoke(["run", str(path), "--out", str(folder / "out")])
    _assert_clean(code, err)


@HOSTILE
@given(key=st.sampled_from(KEYS), value=values, mode=st.sampled_from(["paper", "mpc"]))
def test_one_key_of_the_schema_set_to_anything(tmp_path_factory, key, value, mode):
    folder = _fresh(tmp_path_factory)
    data = yaml.safe_load(yaml.safe_dump(BASE))
    _set(data, key, value)
    path = folder / "exp.yaml"
    try:
        path.write_text(yaml.safe_dump(data))
    except (ValueError, OverflowError):  # not representable in YAML
        return
    code, err = _invoke(["run", str(path), "--mode", mode, "--out", str(folder / "out")])
    _assert_clean(code, err)


@settings(HOSTILE, max_examples=4)
@given(key=st.sampled_from(KEYS), value=values)
def test_compare_with_one_key_set_to_anything(tmp_path_factory, key, value):
    folder = _fresh(tmp_path_factory)
    data = yaml.safe_load(yaml.safe_dump(BASE))
    _set(data, key, value)
    path = folder / "exp.yaml"
    path.write_text(yaml.safe_dump(data))
    code, err = _invoke(["compare", str(path), "--out", str(folder / "out")])
    _assert_clean(code, err)


TUNE_KEYS = ["name", "set", "search", "objective", "n_trials", "sampler", "seed", "experiments"]


@settings(HOSTILE, max_examples=6)
@given(
    key=st.sampled_from(TUNE_KEYS),
    value=values,
    raw=st.none() | st.binary(max_size=500),
)
def test_tune_spec_set_to_anything(tmp_path_factory, key, value, raw):
    folder = _fresh(tmp_path_factory)
    spec = yaml.safe_load((DATA / "tune_small.yaml").read_text())
    spec["experiments"] = [{"path": str((EXPERIMENTS / "ccl_push.yaml").resolve())}]
    spec["set"].update({"duration_s": 0.1, "estimator.calibration_samples": 10})
    spec[key] = value
    path = folder / "spec.yaml"
    if raw is not None:
        path.write_bytes(raw)
    else:
        path.write_text(yaml.safe_dump(spec))
    code, err = _invoke(["tune", str(path), "--out", str(folder / "out"), "--trials", "1"])
    _assert_clean(code, err)


HEADER = b"t_s,gyr_x,gyr_y,gyr_z,acc_x,acc_y,acc_z\n"


@settings(HOSTILE, max_examples=15)
@given(
    body=st.binary(max_size=1500),
    prefix=st.sampled_from([b"", HEADER, b"\x89HDF\r\n\x1a\n"]),
    config=st.none() | values,
)
def test_estimate_random_logs_and_configs(tmp_path_factory, body, prefix, config):
    folder = _fresh(tmp_path_factory)
    log = folder / "log.csv"
    log.write_bytes(prefix + body)
    argv = ["estimate", str(log), "--out", str(folder / "a.csv"), "--no-figure"]
    if config is not None:
        (folder / "est.yaml").write_text(yaml.safe_dump({"estimator": config}))
        argv += ["--config", str(folder / "est.yaml")]
    _assert_clean(*_invoke(argv))


@settings(HOSTILE, max_examples=10)
@given(
    rows=st.lists(
        st.lists(
            st.floats(allow_nan=True, allow_infinity=True) | st.sampled_from([1e308, -0.0]),
            min_size=7,
            max_size=7,
        ),
        max_size=50,
    )
)
def test_estimate_random_numbers(tmp_path_factory, rows):
    folder = _fresh(tmp_path_factory)
    log = folder / "log.csv"
    lines = [",".join(repr(v) for v in row) for row in rows]
    log.write_bytes(HEADER + "\n".join(lines).encode() + b"\n")
    _assert_clean(*_invoke(["estimate", str(log), "--out", str(folder / "a.csv"), "--no-figure"]))


# ------------------------------------------------------ memory: the files that used to explode


def _bomb(section: str) -> str:
    lines = [f"{section}:", '  l0: &l0 ["lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol"]']
    for i in range(1, 9):
        lines.append(f"  l{i}: &l{i} [" + ", ".join([f"*l{i - 1}"] * 9) + "]")
    return "\n".join(lines) + "\n"


MEMORY_LIMIT_BYTES = 3 * 2**30
"""Address-space limit of the subprocess (numpy, CasADi and Pinocchio map ~1 GB at import)."""


def _limit() -> None:  # pragma: no cover - runs in the child
    resource.setrlimit(resource.RLIMIT_AS, (MEMORY_LIMIT_BYTES, MEMORY_LIMIT_BYTES))


@pytest.mark.parametrize(
    "extra",
    [_bomb("expect"), _bomb("no_such_key"), "description: '" + "x" * 2_000_000 + "'\n"],
    ids=["bomb-expect", "bomb-unknown-key", "2MB"],
)
def test_hostile_files_in_bounded_memory(tmp_path, extra):
    path = tmp_path / "exp.yaml"
    path.write_text((EXPERIMENTS / "ccl_push.yaml").read_text() + extra)
    proc = subprocess.run(
        [sys.executable, "-m", "dancempc.cli", "run", str(path), "--out", str(tmp_path / "o")],
        capture_output=True,
        text=True,
        timeout=600,  # generous for a loaded machine; the loader refuses these at once
        preexec_fn=_limit,
    )
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert "Traceback" not in proc.stderr and "MemoryError" not in proc.stderr
    assert len(proc.stderr) < 2000  # a short message, not the expanded document
