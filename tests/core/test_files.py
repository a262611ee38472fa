"""The one atomic writer: the old file or the new one, never half of one; the mode a plain open() gives."""

from __future__ import annotations

import os
import stat

import pytest

from estimator.core import files
from estimator.core.files import atomic_write_text


def test_a_new_file_gets_the_mode_open_would_give_it(tmp_path):
    mask = os.umask(0o022)
    os.umask(mask)
    path = atomic_write_text(tmp_path / "calib.yaml", "x: 1\n")
    plain = tmp_path / "plain.txt"
    plain.write_text("x: 1\n")
    assert stat.S_IMODE(path.stat().st_mode) == stat.S_IMODE(plain.stat().st_mode) == files._FILE_MODE


def test_a_failed_write_keeps_the_old_file_and_leaves_no_temporary(tmp_path, monkeypatch):
    path = tmp_path / "state.yaml"
    atomic_write_text(path, "old\n")

    def fail(fd: int) -> None:
        raise OSError("disk full")

    monkeypatch.setattr(os, "fsync", fail)
    with pytest.raises(OSError, match="disk full"):
        atomic_write_text(path, "new\n")
    assert path.read_text() == "old\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["state.yaml"]


def test_the_folder_is_made_and_the_text_replaced_whole(tmp_path):
    path = tmp_path / "a" / "b" / "traj.tum"
    atomic_write_text(path, "1 2 3\n")
    atomic_write_text(path, "4 5 6\n")
    assert path.read_text() == "4 5 6\n"
    assert [p.name for p in path.parent.iterdir()] == ["traj.tum"]
