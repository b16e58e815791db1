"""Atomic outputs: write under a temporary name in the same directory, then rename.

A later stage (or Snakemake) must never take a half-written file or directory for a
finished one, so every stage writes through these helpers. ``os.replace`` is atomic
on POSIX when source and target are on the same filesystem, which holds because the
temporary lives next to the target.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TypeVar

_T = TypeVar("_T")


def _umask() -> int:
    """The process umask (read by setting and restoring it; there is no getter)."""
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _in_folder_of(target: Path, make: Callable[..., _T]) -> _T:
    """``make`` (``mkstemp``/``mkdtemp``) a temporary beside ``target``.

    A failure names the folder, not the temporary: its random hidden name (``.x.k68v.tmp``)
    means nothing to a user who cannot write there (EACCES as a cluster user, EROFS).
    """
    try:
        return make(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    except OSError as err:
        raise type(err)(err.errno, err.strerror, str(target.parent)) from err


@contextlib.contextmanager
def atomic_path(target: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a temporary file path next to ``target``; rename it onto ``target`` on success.

    On any exception the temporary file is removed and ``target`` is left untouched.
    """
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = _in_folder_of(target, tempfile.mkstemp)
    os.close(fd)
    # mkstemp makes the file 0600; the finished file gets the mode a plain open() would
    # give it, so other users (a container's non-root user, a cluster's group) can read it.
    os.chmod(tmp_name, 0o666 & ~_umask())
    tmp = Path(tmp_name)
    try:
        yield tmp
        os.replace(tmp, target)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


@contextlib.contextmanager
def atomic_dir(target: str | os.PathLike[str], *, overwrite: bool = False) -> Iterator[Path]:
    """Yield a temporary directory next to ``target``; rename it onto ``target`` on success.

    With ``overwrite`` an existing ``target`` is replaced only after the new one is
    complete. On any exception the temporary directory is removed.
    """
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(_in_folder_of(target, tempfile.mkdtemp))
    os.chmod(tmp, 0o777 & ~_umask())  # mkdtemp's 0700 would hide the result from others
    try:
        yield tmp
        if target.exists():
            if not overwrite:
                raise FileExistsError(f"{target}: already exists")
            old = target.with_name(f".{target.name}.old")
            shutil.rmtree(old, ignore_errors=True)
            os.replace(target, old)
            os.replace(tmp, target)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, target)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def write_text(target: str | os.PathLike[str], text: str) -> None:
    """Write ``text`` to ``target`` atomically."""
    with atomic_path(target) as tmp:
        tmp.write_text(text)
