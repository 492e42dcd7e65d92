"""dancempc.docblock: generated README blocks are replaced whole, atomically, or not at all."""

from __future__ import annotations

import os

import pytest
from hypothesis import given
from hypothesis import strategies as st

from dancempc import config, metrics
from dancempc.docblock import replace_block

START, END = "<!-- x:start -->", "<!-- x:end -->"
text_st = st.text(
    st.characters(blacklist_categories=("Cs",), blacklist_characters="\r"), max_size=60
)


@given(head=text_st, old=text_st, body=text_st, tail=text_st)
def test_only_the_block_changes_and_a_second_write_is_a_no_op(
    tmp_path_factory, head, old, body, tail
):
    """Head and tail are kept character for character; the same body again changes nothing."""
    if START in head + old + tail or END in head + old + tail:
        return
    path = tmp_path_factory.mktemp("doc") / "README.md"
    path.write_text(f"{head}{START}\n{old}\n{END}{tail}")
    changed = replace_block(path, START, END, body)
    assert path.read_text() == f"{head}{START}\n{body}\n{END}{tail}"
    assert changed == (old != body)
    assert replace_block(path, START, END, body) is False
    assert sorted(p.name for p in path.parent.iterdir()) == ["README.md"]  # no temporary left


@pytest.mark.parametrize("text", ["no markers", f"{START} only the start", f"{END} then {START}"])
def test_missing_markers_raise_and_leave_the_file_alone(tmp_path, text):
    path = tmp_path / "README.md"
    path.write_text(text)
    with pytest.raises(ValueError, match="has no block between"):
        replace_block(path, START, END, "body")
    assert path.read_text() == text


def test_a_failed_write_leaves_the_file_and_no_temporary(tmp_path, monkeypatch):
    path = tmp_path / "README.md"
    path.write_text(f"a\n{START}\nold\n{END}\nb\n")
    os.chmod(path, 0o640)

    def fail(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", fail)
    with pytest.raises(OSError, match="disk full"):
        replace_block(path, START, END, "new")
    assert path.read_text() == f"a\n{START}\nold\n{END}\nb\n"
    assert [p.name for p in tmp_path.iterdir()] == ["README.md"]


def test_the_readme_generators_keep_the_files_mode(tmp_path):
    """The configuration reference and the metric table, into a copy of a stale README."""
    path = tmp_path / "README.md"
    path.write_text(
        f"x\n{config.README_START}\nstale\n{config.README_END}\n"
        f"{metrics.README_START}\nstale\n{metrics.README_END}\ny\n"
    )
    os.chmod(path, 0o604)
    assert config.update_readme(path) and metrics.update_readme(path)
    assert not config.update_readme(path) and not metrics.update_readme(path)
    text = path.read_text()
    assert "stale" not in text and "`force_rms_n`" in text and "`control.rate_hz`" in text
    assert path.stat().st_mode & 0o777 == 0o604
