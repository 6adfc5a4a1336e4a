"""Revisit flights (`flightsim revisit`): review's waypoint file flown by the closed loop — the vehicle rests
on each waypoint during its hold and the frames logged there see the defect (true poses from the log) —
plus the planned reference, the routes around the tower, and the one-line errors for unusable files."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from aerial_common.frames import RigidTransform, Rotation
from flightsim.cli import app
from flightsim.mission import load_mission
from flightsim.planning.revisit import RevisitError, inside_structure, load_revisit, plan_revisit
from flightsim.world.defects import inject_defects
from flightsim.world.structure import build_turbine

ROOT = Path(__file__).resolve().parents[1]
runner = CliRunner()

# The tower mission's site; a small scene (its texture atlases) and brisk vertical legs keep the flight short.
CONFIG = f"""
extends = "{ROOT / "configs" / "tower.toml"}"
name = "revisit-test"
seed = 5
[planner]
takeoff_speed_mps = 1.5
landing_speed_mps = 1.5
[sim]
ground_init_s = 1.0
[scene]
tower_atlas_px = [1024, 256]
blade_atlas_px = [256, 64]
ground_tile_px = 128
[log]
camera_rate_hz = 2.0
[log.rates]
estimate_hz = 10.0
nav_state_hz = 2.0
imu_hz = 20.0
"""
STANDOFF_M = 7.0


def _config(tmp_path: Path) -> Path:
    p = tmp_path / "site.toml"
    p.write_text(CONFIG)
    return p


def _waypoint(defect_id: int, look_at: np.ndarray, normal: np.ndarray, hold_s: float = 2.0) -> dict:
    """As review exports it: at the defect's height, STANDOFF_M out along the horizontal normal."""
    n = np.array([normal[0], normal[1], 0.0])
    n /= np.linalg.norm(n)
    p = look_at + STANDOFF_M * n
    yaw = math.atan2(look_at[1] - p[1], look_at[0] - p[0])
    return {
        "defect_id": defect_id,
        "position_m": p.tolist(),
        "yaw_rad": yaw,
        "look_at_m": look_at.tolist(),
        "hold_s": hold_s,
        "latitude_deg": 65.6,  # extra keys are ignored
        "status": "ok",
    }


def _document(waypoints: list[dict]) -> dict:
    return {
        "format": "aerial-inspector revisit",
        "version": 1,
        "frame": "site",
        "standoff_m": STANDOFF_M,
        "georeference": None,
        "waypoints": waypoints,
    }


def _write(tmp_path: Path, doc: object, name: str = "revisit.json") -> Path:
    p = tmp_path / name
    p.write_text(json.dumps(doc))
    return p


def _true_defect_waypoints(cfg_path: Path, count: int) -> list[dict]:
    """Waypoints for the true defects nearest the first home (short flight), the way review places them."""
    cfg = load_mission(cfg_path)
    structure = build_turbine(cfg.structure)
    defect_rng, _ = np.random.default_rng([cfg.seed, 101]).spawn(2)  # as flight_log.build_world
    defects = inject_defects(structure, cfg.defects, defect_rng)
    home = np.array([*cfg.planner.homes[0], 0.0])
    wps = [_waypoint(k, np.array(d.position_m), np.array(d.normal)) for k, d in enumerate(defects)]
    wps = [w for w in wps if w["position_m"][2] >= 3.0]
    wps.sort(key=lambda w: float(np.linalg.norm(np.array(w["position_m"]) - home)))
    return wps[:count]


# ------------------------------------------------------------------------------------------ the flight
@pytest.mark.slow  # a whole revisit flight rendered and logged
def test_revisit_flight_holds_on_the_waypoints_and_its_frames_see_the_defects(tmp_path):
    from flightsim.sensors.camera import Camera
    from tests.fixtures.logcheck import check_log, read_messages

    cfg_path = _config(tmp_path)
    wps = _true_defect_waypoints(cfg_path, 2)
    wp_path = _write(tmp_path, _document(wps))
    out = tmp_path / "out"
    res = runner.invoke(app, ["revisit", str(cfg_path), str(wp_path), "-o", str(out), "--no-plots"])
    assert res.exit_code == 0, res.output
    m = json.loads((out / "metrics.json").read_text())
    agent = m["agents"][0]
    assert len(m["agents"]) == 1 and agent["landed"]
    report = m["revisit"]["waypoints"]
    assert [r["defect_id"] for r in report] == [w["defect_id"] for w in wps]
    for r in report:
        assert r["reached"]
        assert r["position_error_max_m"] < 0.25, r  # truth vs waypoint over the whole hold
        assert r["yaw_error_max_deg"] < 3.0, r
        assert r["frames"] >= 3 and r["frames_seeing_look_at"] == r["frames"], r

    # Independently of the report: the log's own true poses at the image stamps, the look-at points
    # projected through the logged camera model.
    cfg = load_mission(cfg_path)
    camera = Camera(cfg.camera)
    log = out / "mission.mcap"
    summary = check_log(log)
    truth = {t: msg for _, t, msg in read_messages(log, ["/truth/agent1/pose"])}
    stamps = [t for _, t, _ in read_messages(log, ["/agent1/camera/image"])]
    assert len(stamps) == sum(r["frames"] for r in report)  # frames only during the holds
    assert summary.stats_counts["/agent1/camera/image"] == len(stamps)
    looks = np.array([w["look_at_m"] for w in wps])
    centre = np.array([camera.width, camera.height]) / 2.0
    seen_by = np.zeros(len(wps), dtype=int)
    for t in stamps:
        p = truth[t].pose
        q = [p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w]
        body = RigidTransform(Rotation.from_quat(q), np.array([p.position.x, p.position.y, p.position.z]))
        uv, _, valid = camera.project(looks, camera.world_from_cam(body))
        near_centre = valid & (np.linalg.norm(uv - centre, axis=1) < 0.1 * camera.width)
        assert near_centre.sum() == 1  # each frame is of one waypoint's defect, near the image centre
        seen_by += near_centre
    assert np.all(seen_by >= 3), seen_by


# ------------------------------------------------------------------------------------- the reference
def test_reference_rests_on_each_waypoint_at_its_yaw_during_the_hold(tmp_path):
    cfg = load_mission(_config(tmp_path))
    structure = build_turbine(cfg.structure)
    axis = structure.axis_xy_m
    wps = []
    for k, (az, z) in enumerate([(-1.2, 10.0), (2.0, 16.0), (0.4, 6.0)]):  # around the tower
        look = np.array([axis[0] + 2.2 * math.cos(az), axis[1] + 2.2 * math.sin(az), z])
        wps.append(_waypoint(k, look, np.array([math.cos(az), math.sin(az), 0.0]), hold_s=4.0))
    path = _write(tmp_path, _document(wps))
    rp = plan_revisit(cfg, structure, load_revisit(path), path)
    ref = rp.agent.reference
    assert len(rp.holds) == 3
    for h, w in zip(rp.holds, wps):
        assert h.t_end_s - h.t_start_s == pytest.approx(w["hold_s"])
        s = ref.sample_many(np.linspace(h.t_start_s, h.t_end_s, 9))
        np.testing.assert_allclose(s.position_m, np.repeat([w["position_m"]], 9, axis=0), atol=1e-6)
        np.testing.assert_allclose(np.angle(np.exp(1j * (s.yaw_rad - w["yaw_rad"]))), 0.0, atol=1e-6)
        np.testing.assert_allclose(s.velocity_mps, 0.0, atol=1e-9)
    # Consecutive waypoints on opposite sides: the route goes round the tower, not through it.
    transit = cfg.planner.transit_clearance_ratio * cfg.planner.safety_distance_m
    assert rp.agent.min_clearance_m > min(transit, STANDOFF_M) - 0.3
    assert rp.agent.reference.sample(0.0).position_m[2] == pytest.approx(0.0)
    assert rp.agent.reference.sample(ref.duration_s).position_m[2] == pytest.approx(0.0)
    assert rp.agent.flight_time_s < cfg.planner.flight_time_budget_s


def test_inside_the_structure():
    structure = build_turbine(load_mission(ROOT / "configs" / "tower.toml").structure)
    axis = structure.axis_xy_m
    assert inside_structure(structure, [axis[0], axis[1], 10.0])
    assert inside_structure(structure, [axis[0] + 0.5, axis[1], 63.0])  # tower top inside the nacelle
    assert not inside_structure(structure, [axis[0] + 6.0, axis[1], 10.0])


# ---------------------------------------------------------------------------------------- bad files
def _good() -> dict:
    axis = (13.0, 1.5)
    look = np.array([axis[0], axis[1] - 2.2, 10.0])
    return _waypoint(4, look, np.array([0.0, -1.0, 0.0]))


@pytest.mark.parametrize(
    ("edit", "fragment"),
    [
        (lambda d: "{not json", "not JSON"),
        (lambda d: {**d, "format": "kml"}, "'format' is 'kml'"),
        (lambda d: {**d, "version": 9}, "'version' 9 is not supported"),
        (lambda d: {**d, "waypoints": []}, "'waypoints' must be a non-empty list"),
        (lambda d: _wp(d, hold_s=None), "waypoint 1 lacks 'hold_s'"),
        (lambda d: _wp(d, hold_s=-1.0), "waypoint 1 (defect 4): 'hold_s' = -1 must be in"),
        (lambda d: _wp(d, position_m=[1.0, 2.0]), "'position_m' must be [x, y, z]"),
        (lambda d: _wp(d, yaw_rad="north"), "'yaw_rad' must be a finite number"),
        (
            lambda d: _wp(d, position_m=[13.0, 1.5, 10.0], look_at_m=[13.0, -0.7, 10.0]),
            "inside the structure",
        ),
        (lambda d: _wp(d, position_m=[13.0, -1.2, 10.0]), "from the structure, closer than"),
        (lambda d: _wp(d, position_m=[13.0, -6.0, 1.0], look_at_m=[13.0, -0.7, 1.0]), "below revisit.min"),
        (lambda d: _wp(d, position_m=[13.0, -300.0, 10.0], look_at_m=[13.0, -299.0, 10.0]), "anchor(s) in"),
        (lambda d: _wp(d, yaw_rad=d["waypoints"][0]["yaw_rad"] + math.pi), "outside the camera's view"),
    ],
)
def test_unusable_waypoint_files_are_one_line_errors(tmp_path, edit, fragment):
    doc = edit(_document([_good()]))
    path = tmp_path / "wp.json"
    path.write_text(doc if isinstance(doc, str) else json.dumps(doc))
    out = tmp_path / "out"
    res = runner.invoke(app, ["revisit", str(_config(tmp_path)), str(path), "-o", str(out)])
    assert res.exit_code == 2, res.output
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith(f"error: {path}: "), res.output
    assert fragment in lines[0], lines[0]
    assert not (out / "mission.mcap").exists()


def _wp(doc: dict, **changes: object) -> dict:
    w = dict(doc["waypoints"][0])
    for k, v in changes.items():
        if v is None:
            w.pop(k)
        else:
            w[k] = v
    return {**doc, "waypoints": [w]}


def test_a_missing_file_is_a_revisit_error(tmp_path):
    with pytest.raises(RevisitError, match="no such file"):
        load_revisit(tmp_path / "absent.json")
