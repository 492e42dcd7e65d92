"""The disk cache of the QP forms (dancempc.correctors.formcache).

A form loaded from the cache must be the form the build makes, to the bit: the same constant
data, and the same q, l, u, A for any parameters (hypothesis), through the same views and the
same CasADi function. The key must change with every input of the build, a broken or unwritable
cache must cost only time, and the MPC's closed loop must not depend on where its forms came from.
"""

from __future__ import annotations

import logging
from pathlib import Path

import hypothesis.strategies as st
import numpy as np
import pytest
from hypothesis import given, settings

from dancempc.correctors import formcache
from dancempc.correctors.qp import MpcQp, _QpForm
from dancempc.robot.drive import Drive
from tests.conftest import experiment

FORMS = ("sparse", "dense", "dense_soft", "velocity_hard")


def _qp(heading: str = "plan", **mpc: object) -> MpcQp:
    config = experiment("ccl_push")
    mpc_config = config.corrector.mpc.model_copy(update={"horizon": 6, **mpc})
    return MpcQp(mpc_config, Drive(config.drive), config.dt_s, heading)


def _entries(directory: Path) -> list[Path]:
    return sorted((directory / "qp").glob("*.npz")) if (directory / "qp").is_dir() else []


@pytest.fixture
def cache_dir(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    monkeypatch.setenv("DANCEMPC_JIT_DIR", str(tmp_path))
    monkeypatch.delenv(formcache.CACHE_ENV, raising=False)
    return tmp_path


def _assert_same_data(a: _QpForm, b: _QpForm) -> None:
    assert (a.name, a.n, a.m, a.A_varies, a.keys) == (b.name, b.n, b.m, b.A_varies, b.keys)
    assert a.H.format == b.H.format and (a.H != b.H).nnz == 0
    for name in ("q", "l", "u", "A_nz", "lbz", "ubz", "soft", "eq", "row_stage", "row_shift"):
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and np.array_equal(x, y), name  # tolerance 0
    assert np.array_equal(a.A_dense(), b.A_dense())


@pytest.mark.parametrize("heading", ["frozen", "plan"])
@pytest.mark.parametrize("name", FORMS)
def test_a_loaded_form_is_the_built_form(cache_dir: Path, name: str, heading: str) -> None:
    built = getattr(_qp(heading), name)
    assert len(_entries(cache_dir)) == 1  # stored on the first build
    loaded = getattr(_qp(heading), name)
    assert loaded is not built
    _assert_same_data(built, loaded)
    # outputs that were views of the stacked affine output still are (one matvec writes them)
    for key in ("q", "l", "u", "A_nz"):
        assert (getattr(built, key).base is built._aff_out) == (
            getattr(loaded, key).base is loaded._aff_out
        ), key
    assert (built._buffered_fun is None) == (loaded._buffered_fun is None)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), name=st.sampled_from(FORMS))
def test_a_loaded_form_evaluates_as_the_built_one(seed: int, name: str) -> None:
    """Any parameters, the plan heading (its A varies: the CasADi-function path too)."""
    with pytest.MonkeyPatch.context() as mp, _tmpdir() as tmp:
        mp.setenv("DANCEMPC_JIT_DIR", tmp)
        built = getattr(_qp("plan"), name)
        loaded = getattr(_qp("plan"), name)
        rng = np.random.default_rng(seed)
        r = rng.normal(scale=2.0, size=built.r.size)
        built.evaluate(r)
        loaded.evaluate(r)
        _assert_same_data(built, loaded)  # tolerance 0: the same arithmetic
        z = rng.normal(size=built.n)
        assert np.array_equal(built.inputs(z), loaded.inputs(z))
        assert np.array_equal(built.shift(z), loaded.shift(z))


def _tmpdir():  # type: ignore[no-untyped-def]
    import tempfile

    return tempfile.TemporaryDirectory()


def test_every_input_of_the_build_is_in_the_key(cache_dir: Path) -> None:
    config = experiment("ccl_push")
    mpc = config.corrector.mpc.model_copy(update={"horizon": 6})
    wider = config.drive.model_copy(update={"wheel_radius_m": config.drive.wheel_radius_m * 1.1})
    built = [
        _qp().sparse,
        _qp().sparse,  # the same configuration: the same entry
        _qp(w_position=mpc.w_position * 1.5).sparse,  # a weight
        _qp(horizon=7).sparse,  # the horizon
        _qp("frozen").sparse,  # the heading mode
        _qp().dense,  # another form of the same QP
        MpcQp(mpc, Drive(wider), config.dt_s, "plan").sparse,  # the drive
        MpcQp(mpc, Drive(config.drive), config.dt_s * 2, "plan").sparse,  # the period
    ]
    assert len(_entries(cache_dir)) == len(built) - 1
    assert built[3].n != built[0].n  # (the horizon did change the problem)


def test_a_broken_entry_is_rebuilt(cache_dir: Path, caplog: pytest.LogCaptureFixture) -> None:
    reference = _qp().sparse
    (entry,) = _entries(cache_dir)
    entry.write_bytes(entry.read_bytes()[:100])  # truncated
    with caplog.at_level(logging.WARNING, logger="dancempc.correctors.formcache"):
        rebuilt = _qp().sparse
    assert "unreadable" in caplog.text
    _assert_same_data(reference, rebuilt)
    _assert_same_data(reference, _qp().sparse)  # and the entry is whole again
    assert not list((cache_dir / "qp").glob(".*"))  # no temp file left behind


def test_an_unwritable_cache_costs_only_time(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("in the way")
    monkeypatch.setenv("DANCEMPC_JIT_DIR", str(blocker))
    with caplog.at_level(logging.INFO, logger="dancempc.correctors.formcache"):
        form = _qp().sparse
    assert "not writable" in caplog.text
    assert form.n > 0 and blocker.read_text() == "in the way"


def test_the_cache_can_be_turned_off(cache_dir: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(formcache.CACHE_ENV, "0")
    assert _qp().sparse.n > 0
    assert _entries(cache_dir) == []


def test_an_attribute_it_cannot_store_is_an_error() -> None:
    form = _qp().velocity_hard
    form.extra = object()  # type: ignore[attr-defined]
    with pytest.raises(TypeError, match="extra"):
        formcache.form_to_arrays(form)


def test_the_closed_loop_does_not_depend_on_the_cache(
    cache_dir: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Forms built (cache off), stored (cold) and loaded (warm): the same run, to the bit."""
    from dancempc import simulate

    config = experiment("ccl_push", **{"corrector.mode": "mpc"})
    runs = []
    for value in ("0", "1", "1"):
        monkeypatch.setenv(formcache.CACHE_ENV, value)
        runs.append(simulate.run(config).data)
    assert _entries(cache_dir)
    for data in runs[1:]:
        for key in ("vx_cmd_mps", "vy_cmd_mps", "omega_cmd_radps", "x_m", "y_m"):
            assert np.array_equal(np.asarray(runs[0][key]), np.asarray(data[key])), key
