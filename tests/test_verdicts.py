"""Each stage's verdict (ok / degraded / failed) from its report, the verdict lines of the summary, a full
disk turned into one line naming the stage and the path, warnings that follow a moved run directory, and
the frames table without priors / with the model's camera."""

from __future__ import annotations

import errno
import json
import math
from pathlib import Path

import numpy as np
import pytest
from rich.console import Console

from aerial_common.config import from_dict
from aerial_common.errors import ConfigError, OutOfSpaceError
from aerial_common.run.frames import (
    FrameRecord,
    read_frames_csv,
    read_frames_json,
    write_frames_csv,
    write_frames_json,
)
from aerial_common.run.layout import RunLayout
from recon import pipeline
from recon.config import ReconConfig
from recon.report import summary_renderable
from recon.verdicts import ChecksConfig, Verdict, judge

CHECKS = ChecksConfig()

# --------------------------------------------------------------------------- the verdicts, stage by stage

INGEST_OK = {
    "frames": 240,
    "has_priors": True,
    "agents": [{"agent": "a1", "images_read": 120, "undecodable": 0, "no_pose": 0, "frames": 120}] * 2,
}
KEYFRAMES_OK = {"frames": 244, "candidates": 240, "keyframes": 240, "kept_suspect": 0}
ENHANCE_OK = {"enabled": True, "written": 200, "skipped": 40, "keyframes": 240}
SFM_OK = {
    "frames": 240,
    "registered": 236,
    "unregistered": 4,
    "rejected_prior_disagreement": 0,
    "metric": True,
    "has_priors": True,
    "mean_reprojection_error_px": 0.57,
    "refined_minus_prior": {"position_m": {"median": 0.006}, "rotation_deg": {"median": 0.54}},
    "model_dir": "sfm/model",
}
DENSE_OK = {
    "enabled": True,
    "views": 236,
    "depth_maps": {"written": 200, "resumed": 36},
    "fused_points": 65019,
    "mesh_faces": 231947,
}


def level(stage: str, report: dict) -> Verdict:
    return judge(stage, report, CHECKS)


@pytest.mark.parametrize(
    ("stage", "report"),
    [
        ("ingest", INGEST_OK),
        ("keyframes", KEYFRAMES_OK),
        ("enhance", ENHANCE_OK),
        ("enhance", {"enabled": False, "written": 0, "skipped": 0}),
        ("sfm", SFM_OK),
        ("sfm", {**SFM_OK, "has_priors": False, "metric": False, "refined_minus_prior": {}}),
        ("dense", DENSE_OK),
        ("dense", {"enabled": False}),
        ("report", {}),
    ],
)
def test_ok(stage: str, report: dict) -> None:
    v = level(stage, report)
    assert v == Verdict("ok") and str(v) == "ok"


@pytest.mark.parametrize(
    ("stage", "report", "why"),
    [
        (
            "ingest",
            {**INGEST_OK, "agents": [{"agent": "a1", "images_read": 100, "undecodable": 10, "frames": 90}]},
            "10 of 100 (10 %) images undecodable",
        ),
        (
            "ingest",
            {**INGEST_OK, "agents": [{"agent": "a1", "images_read": 100, "no_pose": 30, "frames": 70}]},
            "30 of 100 (30 %) frames left out without a pose",
        ),
        (
            "ingest",
            {**INGEST_OK, "agents": [*INGEST_OK["agents"][:1], {"agent": "a2", "frames": 0}]},
            "no frames from agent(s) a2",
        ),
        ("keyframes", {**KEYFRAMES_OK, "kept_suspect": 100}, "100 of 240 (42 %) keyframes blurred"),
        ("sfm", {**SFM_OK, "registered": 150}, "150 of 240 (62 %) keyframes registered"),
        ("sfm", {**SFM_OK, "mean_reprojection_error_px": 2.5}, "mean reprojection error 2.50 px > 2 px"),
        ("sfm", {**SFM_OK, "rejected_prior_disagreement": 30}, "registrations rejected: far from their"),
        (
            "sfm",
            {**SFM_OK, "refined_minus_prior": {"rotation_deg": {"median": 89.7}}},
            "differ from the priors by 89.7° (median)",
        ),
        ("sfm", {**SFM_OK, "metric": False}, "not in the site frame"),
        ("dense", {**DENSE_OK, "depth_maps": {"written": 4}}, "depth maps for 4 of 236 (2 %) views"),
        ("dense", {**DENSE_OK, "mesh_faces": 120}, "mesh of 120 faces"),
        ("dense", {**DENSE_OK, "mesh_faces": 0}, "no mesh"),
    ],
)
def test_degraded(stage: str, report: dict, why: str) -> None:
    v = level(stage, report)
    assert v.level == "degraded" and why in str(v) and str(v).startswith("degraded: "), str(v)


@pytest.mark.parametrize(
    ("stage", "report", "why"),
    [
        ("ingest", {**INGEST_OK, "frames": 0}, "no usable frames"),
        ("keyframes", {**KEYFRAMES_OK, "keyframes": 1}, "1 keyframe(s): SfM needs at least 2"),
        ("enhance", {**ENHANCE_OK, "written": 10}, "50 of 240 (21 %) keyframes enhanced"),
        ("sfm", {**SFM_OK, "registered": 1}, "1 of 240 keyframes registered: no usable model"),
        ("sfm", {**SFM_OK, "model_dir": None, "registered": 0}, "no usable model"),
        ("sfm", {**SFM_OK, "registered": 14}, "14 of 240 (6 %) keyframes registered"),
        # The log: a figure of 1.6e87 px printed under a ✓; NaN is stored as null.
        ("sfm", {**SFM_OK, "mean_reprojection_error_px": 1.572e87}, "mean reprojection error implausible"),
        ("sfm", {**SFM_OK, "mean_reprojection_error_px": None}, "not a finite number"),
        ("sfm", {**SFM_OK, "mean_reprojection_error_px": math.inf}, "not a finite number"),
        ("dense", {**DENSE_OK, "views": 1}, "1 view(s) in the sparse model"),
        ("dense", {**DENSE_OK, "depth_maps": {"written": 0, "resumed": 0}}, "no depth map for 236 views"),
        ("dense", {**DENSE_OK, "fused_points": 0}, "fusion produced no point"),
    ],
)
def test_failed(stage: str, report: dict, why: str) -> None:
    v = level(stage, report)
    assert v.level == "failed" and why in str(v) and str(v).startswith("failed: "), str(v)


def test_thresholds_come_from_the_config() -> None:
    report = {**SFM_OK, "mean_reprojection_error_px": 1.5}
    assert level("sfm", report).level == "ok"
    strict = from_dict({"checks": {"sfm": {"degraded_reprojection_error_px": 1.0}}}, ReconConfig)
    assert judge("sfm", report, strict.checks).level == "degraded"
    with pytest.raises(ConfigError, match="failed_registered_fraction"):
        from_dict({"checks": {"sfm": {"failed_registered_fraction": 0.9}}}, ReconConfig)


def test_verdict_round_trips_through_the_report() -> None:
    v = Verdict("degraded", ("a", "b"))
    assert Verdict.from_dict(json.loads(json.dumps(v.to_dict()))) == v
    assert str(v) == "degraded: a; b"
    assert Verdict.from_dict({"level": "nonsense"}) is None and Verdict.from_dict(None) is None


# --------------------------------------------------------------------------- the summary


def _summary_report(reproj: float | None, plausible: bool) -> dict:
    return {
        "frames": {"total": 3, "by_status": {}, "by_agent": {"a1": {"registered": 2, "unregistered": 1}}},
        "keyframes": 3,
        "registered": 2,
        "points": 10,
        "mean_reprojection_error_px": reproj,
        "mean_reprojection_error_plausible": plausible,
        "has_priors": False,
        "metric": False,
        "unregistered_stretches": [
            {"agent": "a1", "t_start_s": 1.0, "t_end_s": 1.0, "frames": 1, "z_min_m": None, "z_max_m": None}
        ],
        "refined_minus_uwb": {"position_m": {"n": 0}, "rotation_deg": {"n": 0}},
        "verdicts": {"ingest": {"level": "ok", "reasons": []}, "sfm": {"level": "failed", "reasons": ["x"]}},
    }


def _text(renderable) -> str:
    con = Console(width=200, color_system=None)
    with con.capture() as cap:
        con.print(renderable)
    return cap.get()


def test_summary_ends_with_the_verdict_lines_and_prints_no_absurd_figure() -> None:
    text = _text(summary_renderable(_summary_report(1.572e87, False)))
    assert text.rstrip().splitlines()[-2:] == ["✓ ingest: ok", "✗ sfm: failed: x"]
    assert "e+87" not in text and "1572" not in text and "not a plausible figure" in text
    # Without priors nothing keeps a UWB pose.
    assert "UWB" not in text and "(no pose)" in text and " z " not in text
    given = {"sfm": Verdict("degraded", ("y",)), "report": Verdict("ok")}
    lines = _text(summary_renderable(_summary_report(0.5, True), verdicts=given)).rstrip().splitlines()
    assert lines[-2:] == ["! sfm: degraded: y", "✓ report: ok"]
    assert "mean reprojection error 0.500 px" in "\n".join(lines)


# --------------------------------------------------------------------------- a full disk


def _frame(i: int, **kw) -> FrameRecord:
    pose = np.eye(4)
    pose[:3, 3] = (i, 0.0, 1.0)
    kw.setdefault("K", np.array([[50.0, 0, 32], [0, 50.0, 24], [0, 0, 1]]))
    return FrameRecord(
        frame_id=f"agent1/{i:06d}", agent="agent1", t_s=float(i), image_path=f"agent1/{i:06d}.jpg",
        width=64, height=48, dist=np.zeros(4), world_from_cam_prior=pose, **kw,
    )  # fmt: skip


def test_out_of_space_names_the_stage_the_file_and_the_free_space(tmp_path: Path) -> None:
    layout = RunLayout(tmp_path / "run")
    (layout.sfm_dir).mkdir(parents=True)
    (layout.sfm_dir / "database.db").write_bytes(b"x" * 2000)
    target = layout.dense_workspace / "stereo" / "a.bin"

    def enospc() -> None:
        raise OSError(errno.ENOSPC, "No space left on device", str(target))

    with pytest.raises(OutOfSpaceError) as err:
        with pipeline._space_checked("dense", layout, layout.dense_dir):
            enospc()
    msg = str(err.value)
    assert msg.startswith(f"{target}: no space left on the device during the dense stage (")
    assert "MB free there" in msg and "\n" not in msg and err.value.exit_code == 4

    # COLMAP's SQLite error names no file: the database is the one it writes.
    with pytest.raises(OutOfSpaceError) as err:
        with pipeline._space_checked("sfm", layout, layout.sfm_dir):
            raise RuntimeError("[database_sqlite.cc:1362] SQLite error: database or disk is full")
    assert str(err.value).startswith(f"{layout.database}: no space left on the device during the sfm stage")
    assert "the stage had written 0.0 MB" in str(err.value)

    # A worker's error re-raised by the pool (no file named, chained): the stage's directory is named.
    with pytest.raises(OutOfSpaceError, match=f"^{layout.dense_dir}: no space left"):
        with pipeline._space_checked("dense", layout, layout.dense_dir):
            try:
                raise OSError(errno.ENOSPC, "No space left on device")
            except OSError as exc:
                raise RuntimeError("worker failed") from exc
    # Other errors pass through untouched.
    with pytest.raises(OSError, match="Permission"):
        with pipeline._space_checked("dense", layout, layout.dense_dir):
            raise OSError(errno.EACCES, "Permission denied", "x")


def test_full_disk_in_a_stage_prints_no_done_mark_and_the_rerun_resumes(tmp_path: Path, monkeypatch) -> None:
    """A stage that runs out of space: no ✓ for it, one error line, exit 4; the rerun resumes there."""
    from typer.testing import CliRunner

    from recon.cli import app
    from tests.test_ingest import write_mission_log

    log = write_mission_log(tmp_path / "m.mcap", truth=False).paths[0]
    out = tmp_path / "run"
    real_write = pipeline.write_frames_json

    def full(path, frames):
        if "sfm" in str(path):
            raise OSError(errno.ENOSPC, "No space left on device")
        real_write(path, frames)

    def fake_sfm(frames, image_dir, work_dir, cfg, log_path):
        raise RuntimeError("[database_sqlite.cc:1362] SQLite error: database or disk is full")

    monkeypatch.setattr(pipeline, "run_sfm", fake_sfm)
    cfg = tmp_path / "fast.toml"
    cfg.write_text("[sfm]\nsift_max_num_features = 500\n[dense]\nenabled = false\n")
    r = CliRunner().invoke(app, ["run", str(log), "-o", str(out), "--config", str(cfg)])
    assert r.exit_code == 4, r.output
    assert "Traceback" not in r.output
    errors = [ln for ln in r.stderr.splitlines() if ln.startswith("error: ")]
    assert errors == [errors[0]] and "during the sfm stage" in errors[0] and "database.db" in errors[0]
    assert "✓ keyframes" in r.stderr and "✓ sfm" not in r.stderr
    layout = RunLayout(out)
    assert layout.read_stage_report("enhance") is not None and layout.read_stage_report("sfm") is None

    monkeypatch.undo()
    monkeypatch.setattr(pipeline, "write_frames_json", full)
    r = CliRunner().invoke(app, ["run", str(log), "-o", str(out), "--config", str(cfg)])
    assert r.exit_code == 4 and "during the sfm stage" in r.stderr and "✓ sfm" not in r.stderr
    assert f"{layout.sfm_dir}: no space" in r.stderr

    monkeypatch.undo()
    r = CliRunner().invoke(app, ["run", str(log), "-o", str(out), "--config", str(cfg)])
    assert "ingest, keyframes, enhance already done" in r.stderr
    assert layout.read_stage_report("report") is not None


# --------------------------------------------------------------------------- warnings follow the run


def test_stored_warnings_name_the_run_directory_where_it_is_now(tmp_path: Path) -> None:
    root = tmp_path / "old"
    stored = pipeline._store_paths(f"{root}/sfm/model: 2 views; {root}: 3 keyframes; /elsewhere/x.mcap", root)
    assert str(root) not in stored and "/elsewhere/x.mcap" in stored
    result = pipeline.StageResult("sfm", False, {"warnings": [stored]}, tmp_path / "new")
    assert result.warnings == [f"{tmp_path / 'new'}/sfm/model: 2 views; {tmp_path / 'new'}: 3 keyframes; "
                               "/elsewhere/x.mcap"]  # fmt: skip


# --------------------------------------------------------------------------- the frames table


def test_frames_table_leaves_a_missing_prior_empty_and_writes_the_model_camera(tmp_path: Path) -> None:
    refined = np.eye(4)
    refined[:3, 3] = (0.5, 0.2, 0.1)
    frames = [
        _frame(0, has_prior=False, K=None, status="registered", world_from_cam_refined=refined,
               sfm_camera_model="SIMPLE_RADIAL", sfm_camera_params=(61.5, 32.0, 24.0, -0.01)),
        _frame(1, has_prior=False, K=None, status="unregistered"),
        _frame(2, status="registered", world_from_cam_refined=refined, sfm_camera_model="PINHOLE",
               sfm_camera_params=(50.0, 50.0, 32.5, 24.5)),
    ]  # fmt: skip
    write_frames_csv(tmp_path / "f.csv", frames)
    rows = (tmp_path / "f.csv").read_text().splitlines()
    header = rows[0].split(",")
    first = dict(zip(header, rows[1].split(",")))
    assert all(first[c] == "" for c in header if c.startswith("prior_"))
    assert first["refined_x_m"] == "0.5" and first["sfm_camera_model"] == "SIMPLE_RADIAL"
    assert first["sfm_camera_params"] == "61.5 32.0 24.0 -0.01"
    third = dict(zip(header, rows[3].split(",")))
    assert third["prior_x_m"] == "2.0" and third["sfm_camera_model"] == "PINHOLE"
    write_frames_json(tmp_path / "f.json", frames)
    assert json.loads((tmp_path / "f.json").read_text())["frames"][0]["world_from_cam_prior"] is None
    for back in (read_frames_csv(tmp_path / "f.csv"), read_frames_json(tmp_path / "f.json")):
        assert back == frames
        assert [f.has_prior for f in back] == [False, False, True]
        np.testing.assert_array_equal(back[0].sfm_camera_params, [61.5, 32.0, 24.0, -0.01])
    with pytest.raises(ValueError, match="go together"):
        _frame(3, sfm_camera_model="PINHOLE")


def test_a_frames_csv_without_the_camera_columns_still_reads(tmp_path: Path) -> None:
    write_frames_csv(tmp_path / "f.csv", [_frame(0)])
    lines = (tmp_path / "f.csv").read_text().splitlines()
    cut = [",".join(ln.split(",")[:-2]) for ln in lines]
    (tmp_path / "old.csv").write_text("\n".join(cut) + "\n")
    assert read_frames_csv(tmp_path / "old.csv") == [_frame(0)]
