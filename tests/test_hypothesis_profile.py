"""The deterministic hypothesis profile draws the same examples whatever ran before."""

from __future__ import annotations

import importlib
import os
import sys

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st


def _draws() -> list[tuple[float, int]]:
    """The examples one derandomized test draws (the same function each call)."""
    seen: list[tuple[float, int]] = []

    @settings(max_examples=200, derandomize=True, database=None, deadline=None)
    @given(x=st.floats(min_value=0.0, max_value=100.0), n=st.integers(0, 1000))
    def probe(x: float, n: int) -> None:
        seen.append((x, n))

    probe()
    return seen


@pytest.mark.skipif(
    os.environ.get("HYPOTHESIS_PROFILE", "deterministic") != "deterministic",
    reason="only the deterministic profile promises order-independent draws",
)
def test_draws_do_not_depend_on_the_modules_imported_before(tmp_path, monkeypatch):
    """Importing a local module full of constants in range (0.125 ... 99.125, 7 ... 993)
    between two runs of the same derandomized test leaves its examples unchanged: hypothesis
    would otherwise mix the constants of every local module then imported into its draws, so a
    test drew differently alone and in the full suite (issue 19)."""
    before = _draws()
    name = "h19_many_constants"
    floats = ", ".join(f"{k}.125" for k in range(100))
    ints = ", ".join(str(7 + 11 * k) for k in range(90))
    (tmp_path / f"{name}.py").write_text(f"FLOATS = [{floats}]\nINTS = [{ints}]\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    try:
        importlib.import_module(name)
        after = _draws()
    finally:
        sys.modules.pop(name, None)
    assert after == before
