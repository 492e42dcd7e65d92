from pathlib import Path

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


@pytest.mark.parametrize("where", ["mkdir", "umask"])
def test_an_interrupt_just_after_the_folder_is_made_leaves_nothing(tmp_path, monkeypatch, where):
    """Ctrl-C (or SIGTERM, raised the same way) arriving right after the temporary folder
    exists, before the block runs: no folder is left behind (deterministic: the interrupt is
    raised by a patched step, not timed)."""
    import dancempc.rundir as rundir

    final = tmp_path / "run"
    real_mkdir = Path.mkdir

    def mkdir_then_interrupt(self, *args, **kwargs):
        real_mkdir(self, *args, **kwargs)
        if ".tmp-dancempc-" in self.name:  # the temporary folder, not its parents
            raise KeyboardInterrupt

    def interrupt(path):
        raise KeyboardInterrupt

    if where == "mkdir":
        monkeypatch.setattr(Path, "mkdir", mkdir_then_interrupt)
    else:
        monkeypatch.setattr(rundir, "respect_umask", interrupt)
    with pytest.raises(KeyboardInterrupt), atomic_directory(final):
        pytest.fail("the block must not run")
    assert list(tmp_path.iterdir()) == []
