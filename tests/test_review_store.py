"""review.store: the SQLite defect store keeps every acknowledged change across a killed process, loses no
insert or edit when threads and processes write at once, detects edits that cross (optimistic concurrency),
refuses bad records and foreign or damaged files with a message naming the file."""

from __future__ import annotations

import os
import signal
import sqlite3
import subprocess
import sys
import textwrap
import threading
from pathlib import Path

import numpy as np
import pytest

from aerial_common.errors import InputFileError, UserError
from review.records import DefectRecord
from review.store import (
    SCHEMA_VERSION,
    ConflictError,
    DefectStore,
    InvalidDefectError,
    NotFoundError,
)

ROOT = Path(__file__).resolve().parents[1]


def rec(i: int = 0, **kw) -> DefectRecord:
    base = dict(
        category="crack",
        severity=3,
        position_m=(13.0 + 0.01 * i, 1.5, 10.0 + i),
        normal=(0.0, -2.0, 0.0),
        confidence="surface",
        note=f"defect {i}",
        inspector="A. Inspector",
        source_frame_id="agent1/000012",
        source_pixel=(320.5, 240.25),
    )
    base.update(kw)
    return DefectRecord(**base)


def run_child(code: str, *args: str) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.Popen(
        [sys.executable, "-c", textwrap.dedent(code), *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
        cwd=ROOT,
    )


def test_add_get_list_and_reopen(tmp_path: Path) -> None:
    path = tmp_path / "review" / "defects.sqlite"  # the parent folder is created
    with DefectStore(path) as s:
        assert s.list() == [] and s.revision() == 0
        a = s.add(rec(1))
        b = s.add(rec(2, category="erosion", severity=5, source_frame_id=None, source_pixel=None))
        assert (a.id, b.id) == (1, 2) and a.version == b.version == 1
        assert a.created_utc == a.updated_utc and a.created_utc.endswith("Z")
        assert a.normal == (0.0, -1.0, 0.0)  # stored normalised
        assert s.revision() == 2
        assert s._conn().execute("PRAGMA synchronous").fetchone()[0] == 2  # FULL: fsync on every commit
        assert s._conn().execute("PRAGMA busy_timeout").fetchone()[0] >= 5000
    with DefectStore(path) as s:
        assert s.list() == [a, b]
        assert s.get(1) == a and s.get(99) is None
        assert s.get(2).source_pixel is None and s.get(1).source_pixel == (320.5, 240.25)
        db = sqlite3.connect(path)
        assert db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
        assert db.execute("PRAGMA user_version").fetchone()[0] == SCHEMA_VERSION
        db.close()


def test_update_delete_and_history(tmp_path: Path) -> None:
    with DefectStore(tmp_path / "d.sqlite") as s:
        a = s.add(rec(1))
        b = s.update(a.id, a.version, severity=4, note="wider than yesterday", position_m=(1.0, 2.0, 3.0))
        assert b.version == 2 and b.severity == 4 and b.position_m == (1.0, 2.0, 3.0)
        assert b.created_utc == a.created_utc and b.updated_utc >= a.updated_utc
        assert s.get(a.id) == b
        s.delete(a.id, expected_version=2)
        assert s.get(a.id) is None and s.list() == []
        assert s.revision() == 3
        h = s.history(a.id)
        assert [e["action"] for e in h] == ["add", "update", "delete"]
        assert h[-1]["record"]["note"] == "wider than yesterday"  # a deleted defect is still recoverable
        c = s.add(rec(2))
        assert c.id == 2  # ids are never reused, so another tab's stale id cannot hit a new defect
        with pytest.raises(NotFoundError, match="no defect 42"):
            s.update(42, 1, severity=1)
        with pytest.raises(NotFoundError):
            s.delete(42)


def test_crossing_edits_are_detected_not_lost(tmp_path: Path) -> None:
    path = tmp_path / "d.sqlite"
    tab1, tab2 = DefectStore(path), DefectStore(path)
    d = tab1.add(rec(1))
    seen_by_tab2 = tab2.get(d.id)
    r0 = tab2.revision()
    tab1.update(d.id, d.version, note="tab 1 was here")
    assert tab2.revision() > r0  # what tab 2 polls to notice
    with pytest.raises(ConflictError, match="changed by another tab") as err:
        tab2.update(d.id, seen_by_tab2.version, note="tab 2 overwrites")
    assert isinstance(err.value, UserError)
    with pytest.raises(ConflictError):
        tab2.delete(d.id, expected_version=seen_by_tab2.version)
    assert tab2.get(d.id).note == "tab 1 was here"
    fresh = tab2.get(d.id)
    tab2.update(d.id, fresh.version, severity=5)  # after a reload the edit goes through
    tab1.delete(d.id)
    with pytest.raises(ConflictError, match="deleted by another tab"):
        tab2.update(d.id, fresh.version + 1, severity=1)
    tab1.close()
    tab2.close()


@pytest.mark.parametrize(
    ("changes", "match"),
    [
        ({"category": "dent"}, "unknown category"),
        ({"severity": 6}, "severity"),
        ({"confidence": "certain"}, "confidence"),
        ({"position_m": (0.0, float("nan"), 1.0)}, "not finite"),
        ({"normal": (0.0, 0.0, 0.0)}, "non-zero"),
        ({"note": "x" * 10_001}, "at most"),
        ({"inspector": "bob\x00"}, "control characters"),
        ({"inspector": 7}, "must be text"),
        ({"source_frame_id": None}, "without source_frame_id"),
        ({"version": 9}, "cannot change version"),
        ({"id": 3}, "cannot change id"),
    ],
)
def test_invalid_changes_are_refused_and_nothing_is_written(
    tmp_path: Path, changes: dict, match: str
) -> None:
    with DefectStore(tmp_path / "d.sqlite") as s:
        d = s.add(rec(1))
        rev = s.revision()
        with pytest.raises(InvalidDefectError, match=match) as err:
            s.update(d.id, d.version, **changes)
        assert isinstance(err.value, UserError)
        assert s.get(d.id) == d and s.revision() == rev


@pytest.mark.parametrize(
    ("fields", "match"),
    [
        ({"position_m": (float("inf"), 0.0, 1.0)}, "not finite"),
        ({"normal": (0.0, float("nan"), 1.0)}, "not finite"),
        ({"normal": (0.0, 0.0, 0.0)}, "non-zero"),
        ({"note": "bell\x07"}, "control characters"),
        ({"inspector": "two\nlines"}, "control characters"),
        ({"source_frame_id": None}, "without source_frame_id"),
    ],
)
def test_invalid_records_are_not_added(tmp_path: Path, fields: dict, match: str) -> None:
    with DefectStore(tmp_path / "d.sqlite") as s:
        with pytest.raises(InvalidDefectError, match=match):
            s.add(rec(1, **fields))
        assert s.list() == [] and s.revision() == 0
        assert s.add(rec(2, note="two\nlines\tand a tab")).note == "two\nlines\tand a tab"
        d = s.add(rec(3, severity=np.int64(4), position_m=np.array([1.0, 2.0, 3.0])))  # values from numpy
        assert s.get(d.id).severity == 4 and type(s.get(d.id).severity) is int


def test_damaged_foreign_and_newer_files_are_refused_naming_the_file(tmp_path: Path) -> None:
    junk = tmp_path / "junk.sqlite"
    junk.write_bytes(b"this is not a database, just text " * 200)
    with pytest.raises(InputFileError, match="junk.sqlite"):
        DefectStore(junk)
    assert junk.read_bytes().startswith(b"this is not")  # left as it was
    other = tmp_path / "other.sqlite"
    db = sqlite3.connect(other)
    db.execute("CREATE TABLE photos (id INTEGER)")
    db.commit()
    db.close()
    with pytest.raises(InputFileError, match="other.sqlite.*another program"):
        DefectStore(other)
    db = sqlite3.connect(other)
    assert db.execute("PRAGMA journal_mode").fetchone()[0] == "delete"  # not even its journal mode touched
    db.close()
    newer = tmp_path / "newer.sqlite"
    DefectStore(newer).close()
    db = sqlite3.connect(newer)
    db.execute(f"PRAGMA user_version = {SCHEMA_VERSION + 1}")
    db.close()
    with pytest.raises(InputFileError, match="newer"):
        DefectStore(newer)
    (tmp_path / "adir").mkdir()
    with pytest.raises(InputFileError, match="adir"):
        DefectStore(tmp_path / "adir")
    s = DefectStore(tmp_path / "ok.sqlite")
    s.close()
    with pytest.raises(UserError, match="closed"):
        s.list()


def test_acknowledged_adds_survive_sigkill(tmp_path: Path) -> None:
    path = tmp_path / "d.sqlite"
    child = run_child(
        """
        import sys
        from review.records import DefectRecord
        from review.store import DefectStore
        s = DefectStore(sys.argv[1])
        i = 0
        while True:
            d = s.add(DefectRecord("crack", 2, (1.0, 2.0, float(i)), (1.0, 0.0, 0.0), "surface", note=str(i)))
            print(d.id, flush=True)  # acknowledged: add() has returned
            i += 1
        """,
        str(path),
    )
    acked = []
    for _ in range(8):
        line = child.stdout.readline()
        if not line:  # the child died on its own: show why
            child.wait(timeout=30)
            pytest.fail(f"writer exited early: {child.stderr.read()}")
        acked.append(int(line))
    child.send_signal(signal.SIGKILL)  # no chance to close, checkpoint or flush anything
    child.wait(timeout=30)
    assert child.returncode == -signal.SIGKILL
    with DefectStore(path) as s:
        stored = {d.id: d for d in s.list()}
        assert set(acked) <= set(stored)
        assert all(stored[i].note == str(i - 1) for i in acked)
        assert s.revision() == len(stored)
        assert s._conn().execute("PRAGMA integrity_check").fetchone()[0] == "ok"


def test_threads_and_processes_writing_at_once_lose_nothing(tmp_path: Path) -> None:
    path = tmp_path / "d.sqlite"
    n_each = 15
    shared = DefectStore(path)
    other = DefectStore(path)  # a second server in the same process
    code = """
        import sys
        from review.records import DefectRecord
        from review.store import ConflictError, DefectStore
        s = DefectStore(sys.argv[1])
        tag, n = sys.argv[2], int(sys.argv[3])
        for i in range(n):
            d = DefectRecord("other", 1, (0.0, 0.0, float(i)), (0.0, 0.0, 1.0), "surface", note=f"{tag}-{i}")
            s.add(d)
            while True:  # read-modify-write of one shared defect, retried on conflict
                d = s.get(1)
                try:
                    s.update(1, d.version, note=d.note + f" {tag}-{i}")
                    break
                except ConflictError:
                    pass
        s.close()
        """
    counter = shared.add(rec(0, note="log:"))
    assert counter.id == 1
    procs = [run_child(code, str(path), f"p{k}", str(n_each)) for k in range(2)]
    errors: list[BaseException] = []

    def worker(store: DefectStore, tag: str) -> None:
        try:
            for i in range(n_each):
                store.add(rec(i, note=f"{tag}-{i}"))
                while True:
                    d = store.get(1)
                    try:
                        store.update(1, d.version, note=d.note + f" {tag}-{i}")
                        break
                    except ConflictError:
                        pass
        except BaseException as exc:  # surfaced in the main thread
            errors.append(exc)

    threads = [
        threading.Thread(target=worker, args=(s, f"t{k}")) for k, s in enumerate([shared] * 3 + [other])
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
    for p in procs:
        out, err = p.communicate(timeout=120)
        assert p.returncode == 0, err
    assert not errors, errors
    writers = [f"t{k}" for k in range(4)] + ["p0", "p1"]
    expected = {f"{w}-{i}" for w in writers for i in range(n_each)}
    defects = shared.list()
    assert {d.note for d in defects[1:]} == expected  # every insert is there, once
    assert len(defects) == 1 + len(expected) and len({d.id for d in defects}) == len(defects)
    log = defects[0].note.split()[1:]
    assert sorted(log) == sorted(expected)  # no edit of the shared defect was lost
    assert defects[0].version == 1 + len(expected)
    assert shared.revision() == other.revision() == 1 + 2 * len(expected)
    shared.close()
    other.close()
