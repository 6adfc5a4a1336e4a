"""Atomic artifacts: every file the project writes (a run's artifacts, a flight's metrics and plots) is
written under a temporary name beside its final one and renamed, so a reader or a killed job sees either the
old file or the new one, never half of one. Temporary names start with "." and end in ".tmp" or the
caller's suffix.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path


def _read_umask() -> int:
    mask = os.umask(0)  # the only way to read it; done once, at import, before any thread starts
    os.umask(mask)
    return mask


UMASK = _read_umask()


@contextmanager
def atomic_path(path: Path, suffix: str = ".tmp") -> Iterator[Path]:
    """A fresh temporary file beside `path` for a writer that wants a path (savefig, Open3D, COLMAP).

    `suffix` keeps the extension for writers that pick the format from it (".tmp.png", ".tmp.ply"). On a
    clean exit the temporary replaces `path`; if the body removed it, nothing is published (and `path` is
    left as it was); on an exception it is removed. The file has the permissions a plain open() would give
    (mkstemp alone makes it 0600).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix, dir=path.parent)
    tmp = Path(name)
    try:
        try:
            os.fchmod(fd, 0o666 & ~UMASK)
        finally:
            os.close(fd)
        yield tmp
        if tmp.exists():
            os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write `data` to a temporary file beside `path`, flushed to disk, then rename."""
    with atomic_path(path) as tmp, tmp.open("wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


def atomic_write_text(path: Path, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


def replace_dir(tmp: Path, final: Path) -> None:
    """Move the finished directory `tmp` into place as `final`, replacing an older one (never half of one)."""
    old = final.with_name(f".{final.name}.old")
    shutil.rmtree(old, ignore_errors=True)
    if final.exists():
        os.replace(final, old)
    os.replace(tmp, final)
    shutil.rmtree(old, ignore_errors=True)
