"""Atomic outputs: nothing half-written, the usual permissions on what is written."""

import os

import pytest

from tmd_bayes.errors import UsageError
from tmd_bayes.fileio import atomic_dir, atomic_path, check_output_path


def test_atomic_path_renames_on_success_with_umask_permissions(tmp_path):
    old = os.umask(0o022)
    try:
        target = tmp_path / "out.txt"
        with atomic_path(target) as tmp:
            tmp.write_text("x")
            assert not target.exists()
        assert target.read_text() == "x"
        assert (target.stat().st_mode & 0o777) == 0o644
        with atomic_dir(tmp_path / "rep") as d:
            (d / "a.txt").write_text("a")
        assert (tmp_path / "rep" / "a.txt").read_text() == "a"
        assert ((tmp_path / "rep").stat().st_mode & 0o777) == 0o755
    finally:
        os.umask(old)


def test_atomic_path_leaves_old_file_on_failure(tmp_path):
    target = tmp_path / "out.txt"
    target.write_text("old")
    with pytest.raises(RuntimeError):
        with atomic_path(target) as tmp:
            tmp.write_text("new, half")
            raise RuntimeError("boom")
    assert target.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["out.txt"]


def test_check_output_path_messages(tmp_path):
    with pytest.raises(UsageError, match="folder .*missing does not exist"):
        check_output_path(tmp_path / "missing" / "x.nc")
    with pytest.raises(UsageError, match="is a folder; give a file name"):
        check_output_path(tmp_path)
    assert check_output_path(tmp_path / "x.nc") == tmp_path / "x.nc"
