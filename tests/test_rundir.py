import pytest

from dancempc.rundir import atomic_directory


def test_atomic_directory_complete_or_nothing(tmp_path):
    """A failure inside the block leaves no directory and no temporary folder."""
    final = tmp_path / "run"
    with pytest.raises(RuntimeError), atomic_directory(final) as tmp:
        (tmp / "timeseries.csv").write_text("t_s\n")
        raise RuntimeError("interrupted")
    assert list(tmp_path.iterdir()) == []
    with atomic_directory(final) as tmp:
        (tmp / "metrics.json").write_text("{}")
    assert sorted(p.name for p in final.iterdir()) == [".complete", "metrics.json"]


def test_existing_non_empty_directory_is_not_overwritten(tmp_path):
    """An existing non-empty output directory raises and is left untouched."""
    final = tmp_path / "run"
    final.mkdir()
    (final / "keep.txt").write_text("mine")
    with pytest.raises(FileExistsError), atomic_directory(final):
        pass
    assert (final / "keep.txt").read_text() == "mine"
