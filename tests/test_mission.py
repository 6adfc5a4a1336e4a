"""Whole missions: the shipped configs, bad configuration through the CLI, a short closed-loop flight scored
against ground truth, determinism, the flight log written by `flightsim fly`, and the shipped sample."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from typer.testing import CliRunner

from aerial_common import logcontract as lc
from aerial_common.frames import RigidTransform, Rotation
from flightsim.cli import app
from flightsim.metrics import mission_metrics
from flightsim.mission import load_mission
from flightsim.simulate import simulate
from tests.fixtures.missions import ROOT, TINY_MISSION, write_tiny_mission

runner = CliRunner()


@pytest.mark.parametrize("name", ["tower", "blade", "blade-gnss", "sample"])
def test_shipped_configs_load(name):
    cfg = load_mission(ROOT / "configs" / f"{name}.toml")
    assert cfg.planner.camera_aperture_deg == pytest.approx(cfg.camera.vfov_deg)
    assert len(cfg.uwb.anchors_m) == 5


@pytest.mark.parametrize(
    ("extra", "fragment"),
    [
        ("[planner.bogus]\nx = 1\n", "unknown key 'planner.bogus'"),
        ("[planner]\nsafety_distance_m = 25.0\n", "must be below camera_max_range_m"),
        ('[wind]\npreset = "hurricane"\n', "'wind.preset' = 'hurricane' is not one of"),
        ("[planner]\nflight_time_budget_s = 40.0\n", "but the flight-time budget is 40 s"),
        ("[uwb]\nmax_range_m = 16.0\n", "UWB anchor(s) in reach"),
        ("[planner]\nspeed_mps = nan\n", "'planner.speed_mps' = nan is not a finite number"),
        ("[planner]\nsafety_distance_m = nan\n", "'planner.safety_distance_m' = nan is not a finite"),
    ],
)
def test_bad_configuration_is_one_line_and_exit_2(tmp_path, extra, fragment):
    # TOML forbids repeating a table or a key, so fold the extra table into the base text where it exists
    # and drop the base's own line for a key the extra sets.
    keys = {ln.split("=")[0].strip() for ln in extra.splitlines() if "=" in ln}
    text = "".join(
        ln for ln in TINY_MISSION.splitlines(keepends=True) if ln.split("=")[0].strip() not in keys
    )
    header = extra.split("\n", 1)[0]
    if header in text:
        text = text.replace(header + "\n", extra)
    else:
        text += extra
    cfg = tmp_path / "bad.toml"
    cfg.write_text(text)
    res = runner.invoke(app, ["fly", str(cfg), "-o", str(tmp_path / "out")])
    assert res.exit_code == 2, res.output
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: ") and str(cfg) in lines[0], res.output
    assert fragment in lines[0], lines[0]
    assert "Traceback" not in res.output
    assert not (tmp_path / "out" / "metrics.json").exists()


def test_short_mission_flies_on_the_estimate_and_lands(tiny_mission):
    cfg = load_mission(tiny_mission)
    cfg = dataclasses.replace(cfg, sim=dataclasses.replace(cfg.sim, nlos=False))
    result = simulate(cfg)
    m = mission_metrics(result)
    agent = m["agents"][0]
    assert agent["landed"]
    assert agent["tracking_rmse_m"] < 0.2
    assert agent["estimation_rmse_3d_m"] < 0.12
    assert agent["mpc_fallbacks"] == 0
    # The controller never saw truth: the tracking error is bounded by estimation + control error, and
    # the estimate's own reported uncertainty is consistent (diagonal NEES well below a diverged filter's).
    assert agent["position_nees_mean_diag"] < 12.0


def test_same_seed_same_flight_other_seed_differs(tiny_mission):
    cfg = load_mission(tiny_mission)
    a = simulate(cfg, max_sim_s=12.0).agents[0].track.arrays()
    b = simulate(cfg, max_sim_s=12.0).agents[0].track.arrays()
    c = simulate(dataclasses.replace(cfg, seed=4), max_sim_s=12.0).agents[0].track.arrays()
    np.testing.assert_array_equal(a["truth"], b["truth"])
    np.testing.assert_array_equal(a["estimate"], b["estimate"])
    assert not np.array_equal(a["estimate"], c["estimate"])


@pytest.mark.slow  # a whole flight rendered and logged
def test_fly_writes_a_log_that_reads_back(tmp_path, tiny_mission):
    from tests.fixtures.logcheck import check_log

    out = tmp_path / "out"
    res = runner.invoke(app, ["fly", str(tiny_mission), "-o", str(out), "--no-plots"])
    assert res.exit_code == 0, res.output
    m = json.loads((out / "metrics.json").read_text())
    summary = check_log(out / "mission.mcap")
    assert summary.stats_counts["/agent1/camera/image"] == m["log"]["frames"]["agent1"] > 20
    assert summary.ground_truth and summary.site.georeference is not None
    assert m["coverage"]["flown"]["n_frames"] == m["log"]["frames"]["agent1"]
    assert not list(out.glob("*.part"))
    # The structure truth: a part per face of the logged mesh, the white look's texture classes.
    truth = lc.StructureTruth.from_json(summary.attachments[lc.ATTACHMENT_STRUCTURE_TRUTH])
    assert truth.part_names[0] == "foundation" and set(truth.face_part) >= {0, 1}
    assert [b.texture for b in truth.texture_bands] == ["textured", "mixed", "white"]


def test_every_defect_of_the_sample_is_seen_by_two_frames(sample_log):
    """Ground truth of the shipped sample: each injected defect is in view (distance, incidence, GSD, not
    occluded) of at least two logged frames, computed from the true poses at the image stamps."""
    from flightsim.mission_coverage import defect_views
    from flightsim.sensors.camera import Camera
    from flightsim.world.defects import Defect
    from flightsim.world.structure import build_turbine
    from tests.fixtures.logcheck import check_log, read_messages

    cfg = load_mission(ROOT / "configs" / "sample.toml")
    summary = check_log(sample_log)
    # A log of contract 1 (the shipped sample) still reads; it has no structure truth.
    assert summary.recording["contract_version"] == "1"
    assert lc.ATTACHMENT_STRUCTURE_TRUTH not in summary.attachments
    defects = [Defect.from_dict(d) for d in json.loads(summary.attachments["ground_truth_defects.json"])]
    camera = Camera(cfg.camera)
    poses = []
    for agent in summary.agents:
        truth = {t: m for _, t, m in read_messages(sample_log, [f"/truth/{agent}/pose"])}
        for _, t, _img in read_messages(sample_log, [f"/{agent}/camera/image"]):
            p = truth[t].pose
            q = [p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w]
            body = RigidTransform(Rotation.from_quat(q), np.array([p.position.x, p.position.y, p.position.z]))
            poses.append(camera.world_from_cam(body).matrix())
    views = defect_views(build_turbine(cfg.structure), camera, np.array(poses), defects, cfg.coverage)
    assert len(views) == len(defects) > 0
    assert min(views.values()) >= 2, views


@pytest.mark.slow  # two whole flights rendered and logged
def test_fly_log_is_byte_identical_for_a_seed(tmp_path):
    import hashlib

    cfg = write_tiny_mission(tmp_path, "[sim]\nground_init_s = 1.0\n")
    digests = []
    for k in range(2):
        out = tmp_path / f"out{k}"
        res = runner.invoke(app, ["fly", str(cfg), "-o", str(out), "--no-plots"])
        assert res.exit_code == 0, res.output
        digests.append(hashlib.sha256((out / "mission.mcap").read_bytes()).hexdigest())
    assert digests[0] == digests[1]
