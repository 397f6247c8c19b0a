"""Writes a reader can trust: a file or folder appears whole under its name or not at all.

A file is written beside its target under a hidden temporary name, flushed to disk and renamed over it; a folder is
built beside its target and swapped in. A kill, a full disk or a crash leaves the old content or none, never a
truncated file or a stale file beside new ones.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import BinaryIO

TMP_MARK = ".tmp-"  # in every temporary name: what a clean-up may delete


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def temp_sibling(path: Path) -> Path:
    """A hidden name beside ``path`` that keeps its suffix (np.savez appends .npz to a name without it)."""
    path = Path(path)
    return path.with_name(f".{path.stem}{TMP_MARK}{os.getpid()}{path.suffix}")


@contextmanager
def naming(path: Path, tmp: Path | None = None) -> Iterator[None]:
    """An OSError of the block that names no file (a full disk fails a write or a flush so), or names the temporary
    file ``tmp``, names ``path``: the command line then says which file could not be written and why, instead of a
    traceback or a hidden name."""
    try:
        yield
    except OSError as e:
        if not e.errno or (e.filename is not None and str(e.filename) != str(tmp)):
            raise
        raise OSError(e.errno, e.strerror or str(e), str(path)) from e


@contextmanager
def replacing(path: Path) -> Iterator[Path]:
    """Yield a temporary path to write ``path``'s new content to; on success it is fsynced and renamed over ``path``,
    on any error removed (``path`` keeps its old content)."""
    path = Path(path)
    tmp = temp_sibling(path)
    try:
        with naming(path, tmp):
            yield tmp
            with open(tmp, "rb+") as f:
                os.fsync(f.fileno())
            os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    _fsync_dir(path.parent)


def write_with(path: Path, write: Callable[[BinaryIO], object]) -> None:
    """``write(f)`` into a file object, put in place whole (``replacing``). Given a file object, libraries that take a
    name too (torch.save, pyarrow) report a full disk as the OSError it is, not as their own error."""
    with replacing(path) as tmp, open(tmp, "wb") as f:
        write(f)


def write_bytes(path: Path, data: bytes) -> None:
    with replacing(path) as tmp:
        tmp.write_bytes(data)


def write_text(path: Path, text: str) -> None:
    write_bytes(path, text.encode())


def write_json(path: Path, obj, **kw) -> None:
    write_text(path, json.dumps(obj, **kw))


def create_exclusive(path: Path, data: bytes) -> None:
    """Create ``path`` with ``data`` whole, or raise FileExistsError if it exists: written to a temporary file and
    hard-linked into place (a link never replaces a name), so neither a crash nor a full disk leaves a truncated
    ``path``, and two writers cannot both succeed."""
    path = Path(path)
    tmp = temp_sibling(path)
    try:
        with naming(path, tmp), open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.link(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    _fsync_dir(path.parent)


def building(final: Path) -> Path:
    """A fresh, empty folder beside ``final`` to build its new content in (a stale one of a killed run is removed)."""
    final = Path(final)
    tmp = final.with_name(f".{final.name}{TMP_MARK}build")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    return tmp


def swap_in(tmp: Path, final: Path) -> None:
    """Replace folder ``final`` (if any) by the finished folder ``tmp``. Between the two renames ``final`` is missing,
    never half old and half new."""
    tmp, final = Path(tmp), Path(final)
    old = final.with_name(f".{final.name}{TMP_MARK}old")
    shutil.rmtree(old, ignore_errors=True)
    if final.exists():
        final.rename(old)
    tmp.rename(final)
    _fsync_dir(final.parent)
    shutil.rmtree(old, ignore_errors=True)
