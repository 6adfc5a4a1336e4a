"""`recon run` and `recon info` through typer's CliRunner: the whole job end to end on a tiny rendered
mission scored against its ground truth, resuming, --from, a killed job, and one clean message with the
right exit code for each kind of bad input (nothing already computed lost, no traceback)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from aerial_common.frames import look_at
from aerial_common.run.frames import read_frames_csv, read_frames_json
from aerial_common.run.layout import STAGES, RunLayout
from recon import pipeline
from recon.cli import app
from recon.config import ReconConfig, load_recon_config
from tests.fixtures.ros2_log import write_ros2_log
from tests.fixtures.synthetic_scene import TOWER_XY_M, make_scene, pinhole_K
from tests.test_ingest import EXTRINSIC, H, K, W, body_pose, noise_jpeg, write_mission_log

runner = CliRunner()
# Logs of noise images: SfM registers nothing, so its verdict (and the dense stage's) is `failed` and
# `recon run` exits 3 after writing everything it could.
NOISE_EXIT = 3
FAST_TOML = """
[sfm]
sift_max_num_features = 1500
num_threads = 2
"""


@pytest.fixture(scope="module")
def fast_config(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("cfg") / "fast.toml"
    path.write_text(FAST_TOML)
    return path


def recon(*args: str | Path):
    result = runner.invoke(app, [str(a) for a in args])
    assert result.exception is None or isinstance(result.exception, SystemExit), result.exception
    assert "Traceback" not in result.output
    return result


def error_line(result) -> str:
    lines = [ln for ln in result.stderr.splitlines() if ln.startswith("error: ")]
    assert len(lines) == 1, result.output
    return lines[0]


@pytest.fixture(scope="module")
def noise_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A small two-agent contract log with noise images (SfM finds nothing in them, quickly)."""
    root = tmp_path_factory.mktemp("noise")
    return write_mission_log(root / "noise.mcap", agents=("agent1", "agent2")).paths[0]


# --------------------------------------------------------------------------- end to end


DURATION_S = 10.0
IMAGE_DT_S = 0.5
POSE_DT_S = 0.1
PRIOR_SIGMA_M = 0.3
# Frames 12-15 of each agent are featureless (the paper's white tower higher up): too long a stretch for the
# keyframe stage to replace them by sharper neighbours, so they go to SfM and cannot register.
WHITE_FRAMES = range(12, 16)


def _true_world_from_cam(agent_idx: int, t: float) -> np.ndarray:
    """Each agent flies half a helix turn around the synthetic tower, camera on the tower axis."""
    cx, cy = TOWER_XY_M
    s = t / DURATION_S
    a = np.pi * (agent_idx + s)
    z = 1.6 + 1.2 * (agent_idx + s)
    eye = np.array([cx + 6.0 * np.cos(a), cy + 6.0 * np.sin(a), z])
    return look_at(eye, (cx, cy, z - 0.8)).matrix()


def _white(frame) -> bool:
    return int(frame.frame_id.split("/")[1]) in WHITE_FRAMES


def _true_body(agent_idx: int, t: float) -> tuple[np.ndarray, np.ndarray]:
    m = _true_world_from_cam(agent_idx, t) @ EXTRINSIC.inverse().matrix()
    return m[:3, 3], m[:3, :3]


@pytest.fixture(scope="module")
def rendered_mission(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    """Two agents, one log each (split_per_agent), JPEG frames rendered from the true camera poses,
    estimator poses = truth + 0.3 m noise per axis."""
    import cv2

    root = tmp_path_factory.mktemp("rendered")
    rng = np.random.default_rng(11)
    scene = make_scene(rng)
    k_render = pinhole_K(320, 240)
    times = [IMAGE_DT_S * (k + 0.5) for k in range(int(DURATION_S / IMAGE_DT_S))]
    jpegs = {}
    for i, a in enumerate(("agent1", "agent2")):
        frames = []
        for k, t in enumerate(times):
            if k in WHITE_FRAMES:
                rgb = np.full((240, 320, 3), 250, np.uint8)
            else:
                rgb = scene.render(_true_world_from_cam(i, t), k_render, 320, 240, supersample=2)
            ok, buf = cv2.imencode(
                ".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 92]
            )
            frames.append(buf.tobytes())
        jpegs[a] = frames
    n_pose = int(DURATION_S / POSE_DT_S) + 2
    noise = rng.normal(0.0, PRIOR_SIGMA_M, (2, n_pose, 3))

    def estimate(i: int, t: float) -> tuple[np.ndarray, np.ndarray]:
        p, r = _true_body(i, t)
        return p + noise[i, int(round(t / POSE_DT_S))], r

    cov6 = np.diag([PRIOR_SIGMA_M**2] * 3 + [0.02**2] * 3)
    log = write_mission_log(
        root / "tower.mcap", agents=("agent1", "agent2"), duration_s=DURATION_S, image_dt_s=IMAGE_DT_S,
        pose_dt_s=POSE_DT_S, jpegs=jpegs, pose_of=estimate, truth_of=_true_body, cov6=cov6,
        split_per_agent=True, seed=1, camera=(k_render, np.zeros(5), 320, 240),
    )  # fmt: skip
    return log.paths


@pytest.fixture(scope="module")
def e2e(rendered_mission: list[Path], fast_config: Path, tmp_path_factory: pytest.TempPathFactory):
    out = tmp_path_factory.mktemp("e2e") / "run"
    result = recon("run", *rendered_mission, "-o", out, "--config", fast_config)
    return out, result


@pytest.mark.slow
def test_end_to_end_registers_and_beats_the_uwb_priors(e2e) -> None:
    out, result = e2e
    assert result.exit_code == 0, result.output
    layout = RunLayout(out)
    report = json.loads(layout.report_json.read_text())
    frames = read_frames_json(layout.frames_json)
    textured = [f for f in frames if f.status in ("registered", "unregistered") and not _white(f)]
    assert len(textured) >= 14 and sum(f.status == "registered" for f in textured) >= 0.9 * len(textured)
    assert report["registered"] == sum(f.status == "registered" for f in frames)
    assert report["metric"] and report["georegistration"] == "pose_priors"
    assert report["mean_reprojection_error_px"] < 1.0
    tr = report["truth"]
    # Priors are 0.3 m per axis; the refined camera centres are markedly closer to the truth.
    assert tr["refined"]["centre_median_m"] < 0.5 * tr["uwb_same_frames"]["centre_median_m"]
    assert tr["refined"]["centre_rmse_m"] < 0.5 * tr["uwb_same_frames"]["centre_rmse_m"]
    assert "against ground truth" in result.stdout and "registered" in result.stdout


@pytest.mark.slow
def test_end_to_end_white_frames_keep_their_uwb_poses(e2e) -> None:
    out, result = e2e
    frames = read_frames_json(RunLayout(out).frames_json)
    ingest_frames = {f.frame_id: f for f in read_frames_json(RunLayout(out).ingest_frames)}
    white = [f for f in frames if _white(f)]
    sent = [f for f in white if f.status in ("registered", "unregistered")]
    assert {f.agent for f in sent} == {"agent1", "agent2"}  # each agent's white stretch reached SfM
    for f in white:
        assert f.status != "registered" and f.world_from_cam_refined is None
        np.testing.assert_array_equal(f.world_from_cam, ingest_frames[f.frame_id].world_from_cam_prior)
    stretches = json.loads(RunLayout(out).report_json.read_text())["unregistered_stretches"]
    assert {s["agent"] for s in stretches} == {"agent1", "agent2"}
    for s in stretches:  # where along the flight: within the white stretch
        assert IMAGE_DT_S * (WHITE_FRAMES[0] + 0.5) - 1e-6 <= s["t_start_s"] <= s["t_end_s"]
        assert s["t_end_s"] <= IMAGE_DT_S * (WHITE_FRAMES[-1] + 0.5) + 1e-6
    assert "keep their UWB poses" in result.output


@pytest.mark.slow
def test_end_to_end_outputs(e2e) -> None:
    out, _ = e2e
    layout = RunLayout(out)
    assert {p.name for p in layout.model_dir.iterdir()} >= {"cameras.bin", "images.bin", "points3D.bin"}
    assert layout.points_ply.read_bytes().startswith(b"ply")
    csv_frames = read_frames_csv(layout.frames_csv)
    assert len(csv_frames) == 40 and {f.agent for f in csv_frames} == {"agent1", "agent2"}
    assert any(f.world_from_cam_refined is not None for f in csv_frames)
    assert layout.colmap_log.stat().st_size > 0
    for name in ("centres", "errors"):
        assert layout.plot(name).read_bytes().startswith(b"\x89PNG")
    assert "registered" in layout.summary_txt.read_text()
    resolved = json.loads(layout.config.read_text())
    assert resolved["config"]["sfm"]["sift_max_num_features"] == 1500
    manifest = json.loads(layout.manifest.read_text())
    assert sorted(Path(i["path"]).name for i in manifest["inputs"]) == [
        "tower_agent1.mcap",
        "tower_agent2.mcap",
    ]
    assert not list(out.rglob("*.tmp")) and not layout.images_tmp_dir.exists()


@pytest.mark.slow
def test_end_to_end_rerun_resumes_and_from_redoes(e2e, rendered_mission, fast_config) -> None:
    out, _ = e2e
    layout = RunLayout(out)
    before = layout.frames_json.read_bytes()
    again = recon("run", *rendered_mission, "-o", out, "--config", fast_config)
    assert (
        again.exit_code == 0 and "ingest, keyframes, enhance, sfm, dense, report already done" in again.output
    )
    assert layout.frames_json.read_bytes() == before
    key = json.loads(layout.stage_report("sfm").read_text())["key"]
    redo = recon("run", *rendered_mission, "-o", out, "--config", fast_config, "--from", "report")
    assert redo.exit_code == 0 and "ingest, keyframes, enhance, sfm, dense already done" in redo.output
    assert json.loads(layout.stage_report("sfm").read_text())["key"] == key


# --------------------------------------------------------------------------- verdicts

BLANK_FROM = 8  # frames 8-15 of the one agent are blank: half the keyframes cannot register


@pytest.fixture(scope="module")
def half_blank_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One agent, 16 frames along the helix of `rendered_mission`, the second half blank."""
    import cv2

    rng = np.random.default_rng(5)
    scene = make_scene(rng)
    k_render = pinhole_K(320, 240)
    times = [0.5 * (k + 0.5) for k in range(16)]
    frames = []
    for k, t in enumerate(times):
        rgb = np.full((240, 320, 3), 250, np.uint8)
        if k < BLANK_FROM:
            pose = _true_world_from_cam(0, t * DURATION_S / 8.0)
            rgb = scene.render(pose, k_render, 320, 240, supersample=2)
        frames.append(cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))[1].tobytes())

    def body(i: int, t: float) -> tuple[np.ndarray, np.ndarray]:
        return _true_body(i, t * DURATION_S / 8.0)

    path = tmp_path_factory.mktemp("half_blank") / "half.mcap"
    log = write_mission_log(
        path, duration_s=8.0, image_dt_s=0.5, jpegs={"agent1": frames}, pose_of=body, truth_of=body,
        seed=2, camera=(k_render, np.zeros(5), 320, 240),
    )  # fmt: skip
    return log.paths[0]


def verdict_lines(result) -> dict[str, str]:
    """stage -> its verdict line of the summary (the last lines of stdout)."""
    out = {}
    for ln in result.stdout.splitlines():
        mark, _, rest = ln.partition(" ")
        stage, sep, verdict = rest.partition(": ")
        if mark in ("✓", "!", "✗") and sep and stage in STAGES:
            out[stage] = f"{mark} {verdict}"
    return out


def test_half_blank_log_degrades_sfm_and_exits_0(half_blank_log: Path, tmp_path: Path) -> None:
    cfg = tmp_path / "nodense.toml"
    cfg.write_text(FAST_TOML + "\n[dense]\nenabled = false\n")
    r = recon("run", half_blank_log, "-o", tmp_path / "run", "--config", cfg)
    assert r.exit_code == 0, r.output
    lines = verdict_lines(r)
    assert list(lines) == list(STAGES)
    assert lines["sfm"].startswith("! degraded: ") and "keyframes registered" in lines["sfm"]
    assert lines["ingest"] == lines["enhance"] == lines["dense"] == lines["report"] == "✓ ok"
    # The per-stage mark on stderr follows the verdict: no ✓ over the degraded stage.
    assert "✓ sfm" not in r.stderr and "! sfm (" in r.stderr and "✓ ingest (" in r.stderr
    report = json.loads(RunLayout(tmp_path / "run").stage_report("sfm").read_text())
    assert report["verdict"]["level"] == "degraded"
    assert 0.2 <= report["registered"] / report["frames"] < 0.8
    # The summary's verdict lines are its last lines.
    assert r.stdout.rstrip().splitlines()[-1].startswith("✓ report: ok")


def test_noise_log_fails_sfm_and_dense_and_exits_3(
    noise_log: Path, fast_config: Path, tmp_path: Path
) -> None:
    r = recon("run", noise_log, "-o", tmp_path / "run", "--config", fast_config)
    assert r.exit_code == 3, r.output
    lines = verdict_lines(r)
    assert lines["sfm"].startswith("✗ failed: ") and "no usable model" in lines["sfm"]
    assert lines["dense"].startswith("✗ failed: ") and lines["ingest"] == "✓ ok"
    assert "✓ sfm" not in r.stderr and "✗ sfm (" in r.stderr
    assert error_line(r) == f"error: {tmp_path / 'run'}: stage(s) failed: sfm, dense (outputs kept)"
    assert RunLayout(tmp_path / "run").read_stage_report("report") is not None  # everything written


def test_copied_run_reports_its_own_path(noise_log: Path, fast_config: Path, tmp_path: Path) -> None:
    import shutil

    recon("run", noise_log, "-o", tmp_path / "old", "--config", fast_config)
    shutil.copytree(tmp_path / "old", tmp_path / "new")
    r = recon("run", noise_log, "-o", tmp_path / "new", "--config", fast_config)
    warnings = [ln for ln in r.stderr.splitlines() if ln.startswith("warning:")]
    assert warnings and not any(str(tmp_path / "old") in w for w in warnings)
    assert any(str(tmp_path / "new") in w for w in warnings)


# --------------------------------------------------------------------------- resuming (fast)


def test_killed_job_resumes_without_losing_work(
    noise_log: Path, fast_config: Path, tmp_path: Path, monkeypatch
) -> None:
    out = tmp_path / "run"

    def killed(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(pipeline, "run_sfm", killed)
    r = recon("run", noise_log, "-o", out, "--config", fast_config)
    assert r.exit_code == 130 and "interrupted" in r.stderr
    layout = RunLayout(out)
    done = {s: layout.read_stage_report(s) is not None for s in STAGES}
    assert done == {
        "ingest": True, "keyframes": True, "enhance": True, "sfm": False, "dense": False, "report": False
    }  # fmt: skip
    assert len(read_frames_json(layout.frames_json)) == 16  # the frames table of the last finished stage
    assert not list(out.rglob("*.tmp"))
    monkeypatch.undo()
    r = recon("run", noise_log, "-o", out, "--config", fast_config)
    assert r.exit_code == NOISE_EXIT and "ingest, keyframes, enhance already done" in r.output
    assert layout.read_stage_report("report") is not None


def test_changed_setting_reruns_only_what_it_affects(
    noise_log: Path, fast_config: Path, tmp_path: Path
) -> None:
    out = tmp_path / "run"
    assert recon("run", noise_log, "-o", out, "--config", fast_config).exit_code == NOISE_EXIT
    cfg2 = tmp_path / "clahe.toml"
    cfg2.write_text(FAST_TOML + "\n[enhance]\nclip_limit = 3.0\n")
    r = recon("run", noise_log, "-o", out, "--config", cfg2)
    assert r.exit_code == NOISE_EXIT and "ingest, keyframes already done" in r.output


def test_from_dense_asks_the_dense_stage_to_recompute(
    noise_log: Path, fast_config: Path, tmp_path: Path, monkeypatch
) -> None:
    """`--from dense` redoes the depth maps (docs/run-layout.md): the stage is called with fresh=True; a
    plain resume after a kill is not (its maps are kept)."""
    out = tmp_path / "run"
    assert recon("run", noise_log, "-o", out, "--config", fast_config).exit_code == NOISE_EXIT
    calls: list[bool] = []
    original = pipeline.run_dense

    def recording(*args, fresh: bool = False, **kwargs):
        calls.append(fresh)
        return original(*args, fresh=fresh, **kwargs)

    monkeypatch.setattr(pipeline, "run_dense", recording)
    assert (
        recon("run", noise_log, "-o", out, "--config", fast_config, "--from", "dense").exit_code == NOISE_EXIT
    )
    assert calls == [True]
    RunLayout(out).invalidate("dense")  # as a killed dense stage leaves it: no report
    assert recon("run", noise_log, "-o", out, "--config", fast_config).exit_code == NOISE_EXIT
    assert calls == [True, False]


# --------------------------------------------------------------------------- bad input


def test_not_an_mcap_file(tmp_path: Path) -> None:
    bad = tmp_path / "photo.mcap"
    bad.write_bytes(b"\xff\xd8\xff\xe0 not a log")
    r = recon("run", bad, "-o", tmp_path / "run")
    assert r.exit_code == 2
    assert error_line(r) == f"error: {bad}: not an MCAP file (it does not start with the MCAP magic bytes)"
    assert not (tmp_path / "run").exists()  # nothing written for a run that cannot start
    assert recon("info", bad).exit_code == 2


def test_missing_file(tmp_path: Path) -> None:
    r = recon("run", tmp_path / "nope.mcap", "-o", tmp_path / "run")
    assert r.exit_code == 2 and error_line(r) == f"error: {tmp_path / 'nope.mcap'}: no such file"


def test_truncated_log_completes_with_a_warning(fast_config: Path, tmp_path: Path) -> None:
    log = write_mission_log(tmp_path / "m.mcap", duration_s=4.0, chunk_size_bytes=4096, truth=False)
    data = log.paths[0].read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(0.7 * len(data))])
    r = recon("run", cut, "-o", tmp_path / "run", "--config", fast_config)
    assert r.exit_code == NOISE_EXIT, r.output
    assert any(
        ln.startswith(f"warning: {cut}: read ") and "log is truncated" in ln for ln in r.stderr.splitlines()
    )


def test_no_image_topic(tmp_path: Path) -> None:
    from flightsim.interfaces import NavEstimate
    from flightsim.log.writer import McapLogWriter
    from tests.test_ingest import SITE

    path = tmp_path / "poses.mcap"
    with McapLogWriter(path, site=SITE, agents=["agent1"]) as log:
        p, r = body_pose(0, 0.0)
        log.estimate("agent1", NavEstimate(0.0, p, np.zeros(3), r, np.zeros(3), np.zeros(3), np.eye(15)))
    r = recon("run", path, "-o", tmp_path / "run")
    assert r.exit_code == 2
    line = error_line(r)
    assert line.startswith(f"error: {path}: no image topic") and "/agent1/pose (geometry_msgs/msg/" in line
    assert not (tmp_path / "run").exists()  # refused before a run directory was made


def test_no_pose_topic_runs_and_says_not_metric(fast_config: Path, tmp_path: Path) -> None:
    log = write_mission_log(tmp_path / "m.mcap", poses=False, truth=False, extrinsic=False)
    r = recon("run", log.paths[0], "-o", tmp_path / "run", "--config", fast_config)
    assert r.exit_code == NOISE_EXIT, r.output
    assert "not metric" in r.stderr and "not metric" in r.stdout
    # Without poses nothing keeps a UWB pose, and the camera mount does not matter.
    assert "UWB" not in r.output and "tilted" not in r.output and "no frame gets a pose" in r.stderr
    assert "mean reprojection error –" in r.stdout  # no points: no figure
    rows = (tmp_path / "run" / "frames.csv").read_text().splitlines()
    header = rows[0].split(",")
    for row in rows[1:]:
        assert all(v == "" for c, v in zip(header, row.split(",")) if c.startswith("prior_"))
    kf = read_frames_json(RunLayout(tmp_path / "run").keyframes_frames)
    assert all(f.status == "keyframe" for f in kf)  # nothing to select by without poses


def test_no_calibration_says_self_calibration(fast_config: Path, tmp_path: Path) -> None:
    log = write_mission_log(tmp_path / "m.mcap", calibration=False, truth=False)
    r = recon("run", log.paths[0], "-o", tmp_path / "run", "--config", fast_config)
    assert r.exit_code == NOISE_EXIT and "no camera calibration; SfM self-calibrates" in r.stderr


def test_undecodable_images_are_counted(fast_config: Path, tmp_path: Path) -> None:
    log = write_mission_log(tmp_path / "m.mcap", bad_images={2: b"\xff\xd8broken"}, truth=False)
    r = recon("run", log.paths[0], "-o", tmp_path / "run", "--config", fast_config)
    assert r.exit_code == NOISE_EXIT and "1 of 8 images undecodable, skipped" in r.stderr
    # The reason names the message (its stamp), never a Python object's repr.
    assert "BytesIO" not in r.stderr and "skipped (image stamped " in r.stderr


def test_output_directory_of_another_run(noise_log: Path, fast_config: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    assert recon("run", noise_log, "-o", out, "--config", fast_config).exit_code == NOISE_EXIT
    other = write_mission_log(tmp_path / "other.mcap", seed=5, truth=False).paths[0]
    snapshot = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    r = recon("run", other, "-o", out, "--config", fast_config)
    assert r.exit_code == 2
    assert error_line(r).startswith(f"error: {out}: holds a run made from other logs (noise.mcap)")
    assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == snapshot  # nothing overwritten
    r = recon("run", other, "-o", out, "--config", fast_config, "--force")
    assert r.exit_code == NOISE_EXIT
    manifest = json.loads(RunLayout(out).manifest.read_text())
    assert [Path(i["path"]).name for i in manifest["inputs"]] == ["other.mcap"]


def test_foreign_directory_is_refused(noise_log: Path, tmp_path: Path) -> None:
    (tmp_path / "notes.txt").write_text("mine")
    r = recon("run", noise_log, "-o", tmp_path)
    assert r.exit_code == 2 and "is not a recon run" in error_line(r)


def test_bad_config_key(noise_log: Path, tmp_path: Path) -> None:
    cfg = tmp_path / "bad.toml"
    cfg.write_text("[sfm]\nnum_thread = 2\n")
    r = recon("run", noise_log, "-o", tmp_path / "run", "--config", cfg)
    assert r.exit_code == 2 and error_line(r).startswith(f"error: {cfg}: unknown key 'sfm.num_thread'")


@pytest.mark.parametrize("how", ["option", "config"])
def test_non_finite_time_offset_is_refused_before_any_work(noise_log: Path, tmp_path: Path, how: str) -> None:
    out = tmp_path / "run"
    if how == "option":
        r = recon("run", noise_log, "-o", out, "--time-offset", "nan")
        assert error_line(r) == "error: --time-offset nan is not a finite number"
    else:
        cfg = tmp_path / "nan.toml"
        cfg.write_text("[ingest]\ntime_offset_s = nan\n")
        r = recon("run", noise_log, "-o", out, "--config", cfg)
        assert error_line(r) == f"error: {cfg}: 'ingest.time_offset_s' = nan is not a finite number"
    assert r.exit_code == 2 and not out.exists()


def test_unknown_topic_option(noise_log: Path, tmp_path: Path) -> None:
    r = recon("run", noise_log, "-o", tmp_path / "run", "--image-topic", "/cam/nope")
    assert r.exit_code == 2 and "no image topic named /cam/nope" in error_line(r)


# --------------------------------------------------------------------------- ROS 2 and info


@pytest.fixture(scope="module")
def ros2_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(21)
    t0 = 1_700_000_000 * 10**9
    imgs = [(t0 + int((0.25 * k + 0.1) * 1e9), noise_jpeg(rng)) for k in range(6)]
    poses = []
    for k in range(20):
        p, r = body_pose(0, 0.1 * k)
        poses.append((t0 + int(0.1 * k * 1e9), p, Rotation.from_matrix(r).as_quat(), np.eye(6) * 0.01))
    path = tmp_path_factory.mktemp("ros2") / "ros2.mcap"
    cam = {"K": K, "D": np.zeros(5), "width": W, "height": H}
    return write_ros2_log(
        path, images=imgs, poses=poses, body_from_cam=EXTRINSIC, pose_kind="odometry", **cam
    )


def test_ros2_log_runs(ros2_log: Path, fast_config: Path, tmp_path: Path) -> None:
    topics = ("--image-topic", "/drone1/camera/image_raw/compressed", "--pose-topic", "/drone1/odom")
    r = recon(
        "run", ros2_log, "-o", tmp_path / "run", "--config", fast_config, *topics, "--time-offset", "0.02"
    )
    assert r.exit_code == NOISE_EXIT, r.output
    layout = RunLayout(tmp_path / "run")
    frames = read_frames_json(layout.frames_json)
    assert len(frames) == 6 and {f.agent for f in frames} == {"drone1"}
    ingest_cfg = json.loads(layout.config.read_text())["config"]["ingest"]
    assert ingest_cfg["time_offset_s"] == 0.02 and ingest_cfg["pose_topics"] == ["/drone1/odom"]
    # The pose is looked up 20 ms after each image stamp: 0.8 m/s x 0.02 s along the flight line.
    p_expected = body_pose(0, frames[0].t_s + 0.02)[0]
    assert frames[0].t_s == pytest.approx(0.1)  # seconds since the log's first message (no site record)
    centre_body = frames[0].world_from_cam_prior @ EXTRINSIC.inverse().matrix()
    np.testing.assert_allclose(centre_body[:3, 3], p_expected, atol=1e-9)


def test_info_shows_topics_and_picks(ros2_log: Path, noise_log: Path) -> None:
    r = recon("info", ros2_log)
    assert r.exit_code == 0, r.output
    out = r.stdout
    assert "/drone1/camera/image_raw/compressed" in out and "sensor_msgs/msg/CompressedImage" in out
    assert "/drone1/odom (nav_msgs/msg/Odometry)" in out and "pose prior of drone1" in out
    assert "body→camera extrinsics" in out and "read from the index" in out
    # What the poses describe, from the first messages and the transform tree.
    semantics = "drone1: poses of the body (drone1/base_link), ENU/FLU; mount: /tf_static drone1/base_link"
    assert semantics in " ".join(out.split())
    r = recon("info", noise_log)
    assert r.exit_code == 0 and "ground truth: yes" in r.stdout and "/truth/agent2/pose" in r.stdout


def test_default_config_file_matches_the_defaults() -> None:
    path = Path(__file__).resolve().parents[1] / "configs" / "recon.toml"
    assert load_recon_config(path) == ReconConfig() == load_recon_config(None)
