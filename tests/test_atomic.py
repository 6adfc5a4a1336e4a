"""aerial_common.run.atomic: a file is replaced whole or not at all, and no temporary is left behind."""

from __future__ import annotations

from pathlib import Path

import pytest

from aerial_common.run.atomic import UMASK, atomic_path, atomic_write_bytes


def test_a_failed_write_keeps_the_old_file_and_leaves_no_temporary(tmp_path: Path) -> None:
    target = tmp_path / "model.ply"
    target.write_bytes(b"old")
    with pytest.raises(RuntimeError), atomic_path(target, suffix=".tmp.ply") as tmp:
        assert tmp.parent == tmp_path and tmp.name.startswith(".model.ply.") and tmp.name.endswith(".tmp.ply")
        tmp.write_bytes(b"half")
        raise RuntimeError("writer died")
    assert target.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model.ply"]


def test_a_finished_write_replaces_the_file_with_plain_permissions(tmp_path: Path) -> None:
    target = tmp_path / "sub" / "a.bin"  # the folder is made
    with atomic_path(target) as tmp:
        tmp.write_bytes(b"new")
    assert target.read_bytes() == b"new"
    assert target.stat().st_mode & 0o777 == 0o666 & ~UMASK
    atomic_write_bytes(target, b"newer")
    assert target.read_bytes() == b"newer"
    assert sorted(p.name for p in target.parent.iterdir()) == ["a.bin"]


def test_removing_the_temporary_publishes_nothing(tmp_path: Path) -> None:
    target = tmp_path / "fused.ply"
    target.write_bytes(b"old")
    with atomic_path(target, suffix=".tmp.ply") as tmp:
        tmp.unlink()
    assert target.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fused.ply"]
