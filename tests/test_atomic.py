"""Atomic outputs: nothing appears before success, nothing is left after failure, and the
finished file or directory has the mode a plain open()/mkdir() would give it."""

from __future__ import annotations

import os
import stat
from pathlib import Path

import pytest

from slamperf.atomic import atomic_dir, atomic_path, write_text


def _mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


@pytest.fixture
def umask_027():
    old = os.umask(0o027)
    yield 0o027
    os.umask(old)


def test_file_gets_the_umask_mode_not_mkstemps_0600(tmp_path: Path, umask_027: int) -> None:
    target = tmp_path / "out.txt"
    write_text(target, "x")
    plain = tmp_path / "plain.txt"
    plain.write_text("x")
    assert _mode(target) == _mode(plain) == 0o640


def test_dir_gets_the_umask_mode_not_mkdtemps_0700(tmp_path: Path, umask_027: int) -> None:
    with atomic_dir(tmp_path / "run") as tmp:
        (tmp / "a").write_text("1")
    plain = tmp_path / "plain"
    plain.mkdir()
    assert _mode(tmp_path / "run") == _mode(plain) == 0o750


def test_failure_leaves_neither_target_nor_temporary(tmp_path: Path) -> None:
    target = tmp_path / "out.txt"
    with pytest.raises(RuntimeError), atomic_path(target) as tmp:
        tmp.write_text("half")
        raise RuntimeError("crash")
    with pytest.raises(RuntimeError), atomic_dir(tmp_path / "run") as tmp:
        (tmp / "a").write_text("half")
        raise RuntimeError("crash")
    assert list(tmp_path.iterdir()) == []


def test_dir_without_overwrite_keeps_the_existing_one(tmp_path: Path) -> None:
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "old").write_text("kept")
    with pytest.raises(FileExistsError), atomic_dir(tmp_path / "run") as tmp:
        (tmp / "new").write_text("x")
    assert [p.name for p in (tmp_path / "run").iterdir()] == ["old"]
    assert [p.name for p in tmp_path.iterdir()] == ["run"]
