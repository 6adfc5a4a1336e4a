"""review.export / review.revisit / review.report_html on a tiny run built in tmp_path.

The run: a tower-like cylinder (radius 2 m, axis at site (13, 1.5), 30 m tall) as the approximate structure
model, three cameras 7 m out along three defects' normals looking at them (registered, 320x240 images with a
red mark painted where the defect projects), site.json with or without a georeference, and the defects in
the real SQLite store. Every format is exported and parsed back.
"""

from __future__ import annotations

import base64
import csv
import html.parser
import io
import json
import math
import os
import zipfile
from pathlib import Path

import numpy as np
import pytest
import trimesh
from PIL import Image

from aerial_common.errors import InputFileError, UserError
from aerial_common.frames import look_at
from aerial_common.logcontract import Georeference
from aerial_common.run.frames import FrameRecord
from aerial_common.run.layout import InputLog, RunLayout
from review import export as ex
from review import formats
from review.export import export_bytes, export_defects, export_path, export_revisit
from review.geo import site_to_wgs84
from review.records import DefectRecord
from review.revisit import (
    DefectTarget,
    RevisitConfig,
    StructureModel,
    choose_standoff,
    path_length_m,
    place_waypoint,
    plan_revisit,
    tour_order,
)
from review.store import DefectStore

AXIS_XY = np.array([13.0, 1.5])
RADIUS_M = 2.0
W, H = 320, 240
K = np.array([[220.0, 0.0, 159.5], [0.0, 220.0, 119.5], [0.0, 0.0, 1.0]])
GEO = Georeference(latitude_deg=64.6185, longitude_deg=21.215, height_m=40.0, heading_deg=90.0)
NASTY_NOTE = "<script>alert(1)</script> & \"quoted\" 'single'\nsecond line"
NASTY_INSPECTOR = 'O\'Brien "QA" <b>bold</b>'


def _on_tower(angle_rad: float, z_m: float) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    n = (math.cos(angle_rad), math.sin(angle_rad), 0.0)
    p = (AXIS_XY[0] + RADIUS_M * n[0], AXIS_XY[1] + RADIUS_M * n[1], z_m)
    return p, n


DEFECTS = [_on_tower(0.0, 10.0), _on_tower(math.pi / 2, 12.0), _on_tower(math.pi, 20.0)]


def _tower(height_m: float = 30.0) -> trimesh.Trimesh:
    cyl = trimesh.creation.cylinder(radius=RADIUS_M, height=height_m, sections=96)
    cyl.apply_translation([AXIS_XY[0], AXIS_XY[1], height_m / 2.0])
    return cyl


def _project(world_from_cam: np.ndarray, p: np.ndarray) -> tuple[float, float]:
    pc = np.linalg.inv(world_from_cam) @ np.append(p, 1.0)
    uv = K @ (pc[:3] / pc[2])
    return float(uv[0]), float(uv[1])


def make_run(root: Path, *, georef: bool = True, defects: bool = True, note: str = NASTY_NOTE) -> RunLayout:
    layout = RunLayout(root)
    layout.claim([InputLog("mission.mcap", 1, "test:run")], force=False)
    layout.structure_ply.parent.mkdir(parents=True, exist_ok=True)
    _tower().export(layout.structure_ply)
    site = {
        "present": True,
        "mission": "tower-test",
        "start_time_utc": "2026-06-01T10:00:00Z",
        "anchors_m": {"0": [0.0, 0.0, 0.0], "1": [26.1, 0.0, 0.0]},
        "anchor_names": {"0": "A1", "1": "A2"},
        "georeference": GEO.__dict__.copy() if georef else None,
        "frame": "site",
    }
    layout.write_json(layout.site_json, site)
    frames = []
    for i, (p, n) in enumerate(DEFECTS):
        eye = np.array(p) + 7.0 * np.array(n)
        pose = look_at(eye, p).matrix()
        rel = f"agent1/{i:06d}.jpg"
        img = np.full((H, W, 3), 60, np.uint8)
        img[:, :, 1] = np.linspace(40, 200, W, dtype=np.uint8)[None, :]
        u, v = _project(pose, np.array(p))
        iu, iv = int(round(u)), int(round(v))
        img[iv - 6 : iv + 7, iu - 6 : iu + 7] = (230, 20, 20)  # the "defect", red
        path = layout.images_dir / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        Image.fromarray(img).save(path, quality=95)
        frames.append(
            FrameRecord(
                frame_id=f"agent1/{i:06d}",
                agent="agent1",
                t_s=float(i),
                image_path=rel,
                width=W,
                height=H,
                K=K,
                dist=[0.0, 0.0, 0.0, 0.0],
                world_from_cam_prior=pose,
                status="registered",
                world_from_cam_refined=pose,
            )
        )
    layout.publish_frames(frames)
    if defects:
        with DefectStore(layout.defects_db) as store:
            cats = ("crack", "erosion", "corrosion")
            for k, (p, n) in enumerate(DEFECTS):
                store.add(
                    DefectRecord(
                        category=cats[k],
                        severity=k + 2,
                        position_m=p,
                        normal=n,
                        confidence="approximate",
                        note=note if k == 0 else f"defect {k}",
                        inspector=NASTY_INSPECTOR if k == 0 else "inspector",
                        source_frame_id=frames[k].frame_id,
                        source_pixel=(159.5, 119.5),
                    )
                )
    return layout


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> RunLayout:
    return make_run(tmp_path_factory.mktemp("export") / "run")


@pytest.fixture(scope="module")
def run_nogeo(tmp_path_factory: pytest.TempPathFactory) -> RunLayout:
    return make_run(tmp_path_factory.mktemp("export_nogeo") / "run", georef=False)


def _no_temp_files(layout: RunLayout) -> None:
    assert not [p.name for p in layout.exports_dir.iterdir() if p.name.startswith(".")]


# --------------------------------------------------------------------------- json


def test_json_has_every_field_and_the_views(run: RunLayout) -> None:
    path = export_defects(run, "json")
    assert path == run.exports_dir / "defects.json"
    doc = json.loads(path.read_text(encoding="utf-8"))
    assert doc["format"] == "aerial-inspector defects" and doc["version"] == 1
    assert doc["frame"]["name"] == "site" and doc["frame"]["anchor_names"]["0"] == "A1"
    assert doc["georeference"] == GEO.__dict__
    assert doc["run"]["name"] == "run" and doc["run"]["mission"] == "tower-test"
    assert len(doc["defects"]) == 3
    expected_wgs = site_to_wgs84(np.array([p for p, _ in DEFECTS]), GEO)
    for k, d in enumerate(doc["defects"]):
        p, n = DEFECTS[k]
        assert d["id"] == k + 1 and d["position_m"] == pytest.approx(p) and d["normal"] == pytest.approx(n)
        assert d["confidence"] == "approximate"
        for key in ("category", "severity", "note", "inspector", "created_utc"):
            assert key in d
        lat, lon, h = expected_wgs[k]
        assert d["wgs84"] == pytest.approx({"latitude_deg": lat, "longitude_deg": lon, "height_m": h})
        # Frame k looks at defect k head-on from 7 m: it sees it at the image centre.
        own = {o["frame_id"]: o for o in d["observations"]}[f"agent1/{k:06d}"]
        assert (own["u_px"], own["v_px"]) == pytest.approx((159.5, 119.5), abs=0.05)
        assert own["distance_m"] == pytest.approx(7.0, abs=1e-6)
        assert d["best_view"]["frame_id"] == f"agent1/{k:06d}"
        crop = Image.open(io.BytesIO(base64.b64decode(d["crop"]["data_base64"])))
        assert crop.format == "JPEG" and crop.size == (ex.CROP_SIZE_PX, ex.CROP_SIZE_PX)
        r, g, b = np.asarray(crop.convert("RGB"))[80, 80].astype(int)
        assert r > 180 and g < 80 and b < 80  # the red mark sits at the crop's centre
    # The other two defects face away from (or are hidden by the tower from) frame 0.
    assert [o["frame_id"] for o in doc["defects"][0]["observations"]] == ["agent1/000000"]
    assert doc["defects"][0]["note"] == NASTY_NOTE
    _no_temp_files(run)


# --------------------------------------------------------------------------- csv


def test_csv_rows_frames_column_and_crop_files(run: RunLayout) -> None:
    path = export_defects(run, "csv", "round2")
    assert path.name == "round2.csv"
    with path.open(newline="", encoding="utf-8") as f:
        rows = list(csv.DictReader(f))
    assert [int(r["id"]) for r in rows] == [1, 2, 3]
    assert set(formats.CSV_COLUMNS) == set(rows[0])
    for k, r in enumerate(rows):
        p, n = DEFECTS[k]
        assert [float(r[c]) for c in ("x_m", "y_m", "z_m")] == pytest.approx(p)
        assert [float(r[c]) for c in ("normal_x", "normal_y", "normal_z")] == pytest.approx(n, abs=1e-12)
        lat, lon, h = site_to_wgs84(np.array(p), GEO)[0]
        assert (float(r["latitude_deg"]), float(r["longitude_deg"])) == pytest.approx((lat, lon), abs=1e-12)
        assert float(r["height_m"]) == pytest.approx(h)
        frames = formats.parse_frames_column(r["frames"])
        assert (f"agent1/{k:06d}", 159.5, 119.5) in frames and int(r["n_frames"]) == len(frames)
        crop = path.parent / r["crop_path"]
        assert crop.is_file() and crop.parent.name == "round2_crops"
        assert Image.open(crop).size == (ex.CROP_SIZE_PX, ex.CROP_SIZE_PX)
    assert rows[0]["note"] == NASTY_NOTE  # quotes and newlines survive the csv module's quoting
    assert rows[0]["inspector"] == NASTY_INSPECTOR
    _no_temp_files(run)


def test_csv_neutralises_spreadsheet_formulas(tmp_path: Path) -> None:
    layout = make_run(tmp_path / "run", note='=HYPERLINK("http://x")')
    text = export_defects(layout, "csv").read_text(encoding="utf-8")
    row = next(csv.DictReader(io.StringIO(text)))
    assert row["note"] == '\'=HYPERLINK("http://x")'


# --------------------------------------------------------------------------- geojson


def test_geojson_is_rfc7946(run: RunLayout) -> None:
    doc = json.loads(export_defects(run, "geojson").read_text(encoding="utf-8"))
    assert doc["type"] == "FeatureCollection" and "crs" not in doc
    assert len(doc["features"]) == 3
    for k, f in enumerate(doc["features"]):
        assert f["type"] == "Feature" and "crs" not in f
        assert f["geometry"]["type"] == "Point"
        lon, lat, h = f["geometry"]["coordinates"]  # RFC 7946: longitude first
        exp_lat, exp_lon, exp_h = site_to_wgs84(np.array(DEFECTS[k][0]), GEO)[0]
        assert (lon, lat, h) == pytest.approx((exp_lon, exp_lat, exp_h), abs=1e-12)
        assert -180 <= lon <= 180 and -90 <= lat <= 90 and abs(lon - 21.215) < 0.01 and abs(lat - 64.6) < 0.1
        props = f["properties"]
        assert props["id"] == f["id"] == k + 1
        assert props["site_position_m"] == pytest.approx(DEFECTS[k][0])
        own = {o["frame_id"]: o for o in props["frames"]}[f"agent1/{k:06d}"]
        assert (own["u_px"], own["v_px"]) == pytest.approx((159.5, 119.5), abs=0.05)


def test_geojson_without_georeference_is_refused_in_one_line(run_nogeo: RunLayout) -> None:
    with pytest.raises(UserError) as err:
        export_defects(run_nogeo, "geojson")
    msg = str(err.value)
    assert "RFC 7946" in msg and "no georeference" in msg and "[georeference]" in msg and "\n" not in msg
    assert not (run_nogeo.exports_dir / "defects.geojson").exists()
    with pytest.raises(UserError, match="RFC 7946"):
        export_bytes(run_nogeo, "geojson")


def test_config_georeference_overrides_a_run_without_one(run_nogeo: RunLayout) -> None:
    g = Georeference(10.0, 20.0, 5.0, 0.0)
    doc = json.loads(export_defects(run_nogeo, "geojson", "cfg", georef=g).read_text(encoding="utf-8"))
    lon, lat, _ = doc["features"][0]["geometry"]["coordinates"]
    exp = site_to_wgs84(np.array(DEFECTS[0][0]), g)[0]
    assert (lat, lon) == pytest.approx((exp[0], exp[1]), abs=1e-12)
    # Without a georeference the other formats still work, with site coordinates only.
    j = json.loads(export_defects(run_nogeo, "json").read_text(encoding="utf-8"))
    assert j["georeference"] is None and j["defects"][0]["wgs84"] is None


# --------------------------------------------------------------------------- html


class _Tags(html.parser.HTMLParser):
    def __init__(self) -> None:
        super().__init__()
        self.tags: list[tuple[str, dict[str, str | None]]] = []
        self.text: list[str] = []

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        self.tags.append((tag, dict(attrs)))

    def handle_data(self, data: str) -> None:
        self.text.append(data)


def test_html_report_is_self_contained_and_escaped(run: RunLayout) -> None:
    text = export_defects(run, "html").read_text(encoding="utf-8")
    assert "<script" not in text.lower() and "alert(1)</script>" not in text
    assert "&lt;script&gt;alert(1)&lt;/script&gt;" in text
    assert "O&#x27;Brien &quot;QA&quot; &lt;b&gt;bold&lt;/b&gt;" in text
    p = _Tags()
    p.feed(text)
    tags = [t for t, _ in p.tags]
    assert "script" not in tags and "b" not in tags
    assert NASTY_NOTE in "".join(p.text) and NASTY_INSPECTOR in "".join(p.text)  # shown verbatim
    imgs = [a for t, a in p.tags if t == "img"]
    assert len(imgs) == 3 and all(str(a["src"]).startswith("data:image/jpeg;base64,") for a in imgs)
    assert not [a for t, a in p.tags if t in ("link", "iframe", "object")]
    assert "http://" not in text and "https://" not in text  # nothing loaded from outside
    assert "@media print" in text and "Content-Security-Policy" in text
    assert "run" in text and "2026-06-01T10:00:00Z" in text  # the run's name and date
    assert sum(1 for t, a in p.tags if t == "section" and str(a.get("id", "")).startswith("defect-")) == 3
    assert "64.618" in text  # WGS84 shown


# --------------------------------------------------------------------------- empty run


@pytest.mark.parametrize("fmt", ex.FORMATS)
def test_no_defects_gives_valid_empty_files(tmp_path: Path, fmt: str) -> None:
    layout = make_run(tmp_path / "run", defects=False)
    path = export_defects(layout, fmt)
    text = path.read_text(encoding="utf-8")
    assert not layout.defects_db.exists()  # an export does not create the inspectors' database
    if fmt == "csv":
        assert list(csv.DictReader(io.StringIO(text))) == [] and text.startswith("id,category")
    elif fmt == "json":
        assert json.loads(text)["defects"] == []
    elif fmt == "geojson":
        assert json.loads(text) == {**json.loads(text), "type": "FeatureCollection", "features": []}
    else:
        assert "No defects have been recorded" in text and text.rstrip().endswith("</html>")


# --------------------------------------------------------------------------- names and paths


@pytest.mark.parametrize(
    "name",
    ["../../etc/x", "/abs/x", "/etc/passwd", "a/b.csv", "..", ".hidden", "x\\y", "", "a b", "..csv", "c:x"],
)
def test_escaping_names_are_refused(run: RunLayout, name: str) -> None:
    with pytest.raises(UserError, match="plain file name"):
        export_defects(run, "json", name)


def test_symlinked_exports_dir_is_refused(tmp_path: Path) -> None:
    layout = make_run(tmp_path / "run", defects=False)
    outside = tmp_path / "outside"
    outside.mkdir()
    os.symlink(outside, layout.exports_dir)
    for fmt in ex.FORMATS:
        with pytest.raises(UserError, match="symbolic link"):
            export_defects(layout, fmt)
    with pytest.raises(UserError, match="symbolic link"):
        export_revisit(layout)
    assert list(outside.iterdir()) == []


def test_symlinked_target_file_is_refused(tmp_path: Path) -> None:
    layout = make_run(tmp_path / "run", defects=False)
    layout.exports_dir.mkdir()
    victim = tmp_path / "victim.txt"
    victim.write_text("keep")
    os.symlink(victim, layout.exports_dir / "defects.json")
    with pytest.raises(UserError, match="symbolic link"):
        export_defects(layout, "json")
    assert victim.read_text() == "keep"


def test_plain_names_are_accepted_and_get_the_suffix(run: RunLayout) -> None:
    assert export_path(run, "ok-name_1.json").parent == run.exports_dir.resolve()
    assert export_defects(run, "html", "Report_2026-06").name == "Report_2026-06.html"


def test_a_directory_that_is_not_a_run_is_refused_and_left_alone(tmp_path: Path) -> None:
    calls = (lambda lay: export_defects(lay, "json"), lambda lay: export_bytes(lay, "html"), export_revisit)
    for call in calls:
        with pytest.raises(InputFileError, match="not a recon run"):
            call(RunLayout(tmp_path / "typo"))
    assert not (tmp_path / "typo").exists()


def test_export_config_section() -> None:
    from aerial_common.config import from_dict

    section = {"georeference": {"latitude_deg": 64.6, "longitude_deg": 21.2}}
    cfg = from_dict(section, ex.ExportConfig, source="t")
    assert cfg.georef() == Georeference(64.6, 21.2, 0.0, 90.0)
    assert from_dict({}, ex.ExportConfig, source="t").georef() is None


def test_unknown_format(run: RunLayout) -> None:
    with pytest.raises(UserError, match="unknown export format 'pdf'"):
        export_defects(run, "pdf")
    with pytest.raises(UserError, match="unknown export format"):
        export_bytes(run, "pdf")


# --------------------------------------------------------------------------- downloads


def test_export_bytes_for_the_viewer(run: RunLayout) -> None:
    before = sorted(p.name for p in run.exports_dir.iterdir()) if run.exports_dir.exists() else []
    name, blob = export_bytes(run, "json")
    assert name == "run-defects.json" and len(json.loads(blob)["defects"]) == 3
    name, blob = export_bytes(run, "csv")
    assert name.endswith(".zip")
    with zipfile.ZipFile(io.BytesIO(blob)) as z:
        names = z.namelist()
        table = next(n for n in names if n.endswith(".csv"))
        rows = list(csv.DictReader(io.StringIO(z.read(table).decode("utf-8"))))
        assert len(rows) == 3 and all(r["crop_path"] in names for r in rows)
    name, blob = export_bytes(run, "html")
    assert name.endswith(".html") and b"&lt;script&gt;" in blob
    name, blob = export_bytes(run, "revisit")
    assert json.loads(blob)["format"] == "aerial-inspector revisit"
    after = sorted(p.name for p in run.exports_dir.iterdir()) if run.exports_dir.exists() else []
    assert after == before  # a download writes nothing


def test_the_viewer_can_pass_what_it_has_loaded(run: RunLayout) -> None:
    from review.surface import Surface

    loaded = ex.Loaded(frames=run.load_frames(), surface=Surface.from_run(run))
    a = json.loads(export_bytes(run, "json", loaded=loaded)[1])
    b = json.loads(export_bytes(run, "json")[1])
    assert [d["observations"] for d in a["defects"]] == [d["observations"] for d in b["defects"]]
    # Passing no frames at all (an empty list) leaves the defects without views, not an error.
    c = json.loads(export_bytes(run, "json", loaded=ex.Loaded(frames=[]))[1])
    assert all(d["observations"] == [] and d["crop"] is None for d in c["defects"])


# --------------------------------------------------------------------------- revisit


def test_revisit_waypoints_face_the_defects(run: RunLayout) -> None:
    path = export_revisit(run, standoff_m=7.0)
    doc = json.loads(path.read_text(encoding="utf-8"))
    assert doc["format"] == "aerial-inspector revisit" and doc["version"] == 1 and doc["frame"] == "site"
    assert doc["standoff_m"] == 7.0 and doc["georeference"] == GEO.__dict__ and doc["safety_checked"]
    wps = {w["defect_id"]: w for w in doc["waypoints"]}
    assert sorted(wps) == [1, 2, 3]
    for k, (p, n) in enumerate(DEFECTS):
        w = wps[k + 1]
        expected = np.array(p) + 7.0 * np.array(n)
        assert w["position_m"] == pytest.approx(expected, abs=1e-9)
        assert w["look_at_m"] == pytest.approx(p)
        to_defect = np.array(p) - expected
        assert math.cos(w["yaw_rad"] - math.atan2(to_defect[1], to_defect[0])) == pytest.approx(1.0)
        assert w["status"] == "ok" and w["hold_s"] == 5.0 and w["clearance_m"] == pytest.approx(7.0, abs=0.01)
        lat, lon, h = site_to_wgs84(expected, GEO)[0]
        assert (w["latitude_deg"], w["longitude_deg"], w["height_m"]) == pytest.approx((lat, lon, h))
        # heading 90: site yaw 0 (+x) is east, 90° compass.
        assert w["yaw_azimuth_deg"] == pytest.approx((90.0 - math.degrees(w["yaw_rad"])) % 360.0)
    assert doc["tour_cost_m"] <= doc["input_order_cost_m"] + 1e-9


def test_revisit_standoff_defaults_to_the_observed_distance(run: RunLayout) -> None:
    doc = json.loads(export_revisit(run, "auto").read_text(encoding="utf-8"))
    assert doc["standoff_m"] is None
    for w in doc["waypoints"]:
        assert w["standoff_source"] == "observations" and w["distance_m"] == pytest.approx(7.0, abs=1e-6)


def test_standoff_comes_from_the_head_on_views() -> None:
    # Two head-on frames at the safety distance, three oblique ones from another leg 20 m away.
    dist, angle = [7.0, 7.2, 20.0, 21.0, 22.0], [10.0, 20.0, 55.0, 52.0, 53.0]
    assert choose_standoff(dist, None, 7.0, angle) == (pytest.approx(7.1), "observations")
    assert choose_standoff(dist[2:], None, 7.0, angle[2:]) == (pytest.approx(21.0), "observations")
    # Without angles every frame counts, and the near pass still wins.
    assert choose_standoff(dist, None, 7.0) == (pytest.approx(7.1), "observations")
    # Head-on views from a far leg as well: the near pass still sets the standoff.
    assert choose_standoff([6.9, 7.1, 19.9, 20.2, 20.4], None, 7.0, [1, 14, 13, 5, 12]) == (
        pytest.approx(7.0),
        "observations",
    )
    assert choose_standoff([], None, 7.0) == (7.0, "default")
    assert choose_standoff(dist, 9.0, 7.0, angle) == (9.0, "given")


def test_revisit_rejects_a_bad_standoff(run: RunLayout) -> None:
    with pytest.raises(UserError, match="standoff"):
        export_revisit(run, standoff_m=-1.0)


def _model(*meshes: trimesh.Trimesh) -> StructureModel:
    m = trimesh.util.concatenate(list(meshes))
    return StructureModel(m.vertices, m.faces)


def test_waypoint_on_a_cylinder_tower() -> None:
    (p, n), model = _on_tower(math.radians(30.0), 9.0), _model(_tower())
    w = place_waypoint(DefectTarget(5, p, n), model, RevisitConfig(), standoff_m=8.0)
    assert w.position_m == pytest.approx(np.array(p) + 8.0 * np.array(n), abs=1e-9)
    assert w.position_m[2] == pytest.approx(p[2])  # at the defect's height
    assert w.yaw_rad == pytest.approx(math.radians(30.0 - 180.0), abs=1e-9)  # facing the tower axis
    assert w.pitch_rad == pytest.approx(0.0) and w.status == "ok" and w.standoff_source == "given"
    assert w.clearance_m == pytest.approx(8.0, abs=0.01)
    # An upward-tilted normal: still at the defect's height, along its horizontal part.
    tilted = (0.6 * n[0], 0.6 * n[1], 0.8)
    w2 = place_waypoint(DefectTarget(6, p, tilted), model, RevisitConfig(), standoff_m=8.0)
    assert w2.position_m == pytest.approx(np.array(p) + 8.0 * np.array(n), abs=1e-9)
    assert place_waypoint(DefectTarget(7, p, n), model, RevisitConfig()).standoff_source == "default"
    assert place_waypoint(DefectTarget(7, p, n), model, RevisitConfig()).distance_m == pytest.approx(7.0)


def test_waypoint_too_near_an_obstacle_is_pushed_out_along_the_normal() -> None:
    (p, n) = DEFECTS[0]  # (15, 1.5, 10), normal +x: nominal waypoint (22, 1.5, 10)
    ball = trimesh.creation.icosphere(subdivisions=3, radius=0.5)
    ball.apply_translation([22.0, 3.0, 10.0])  # 1.0 m from the nominal waypoint, off the line of sight
    w = place_waypoint(DefectTarget(1, p, n), _model(_tower(), ball), RevisitConfig(), standoff_m=7.0)
    # Clearance >= 2 m needs sqrt(e² + 1.5²) - 0.5 >= 2 for a push e along +x: e = 2 m.
    assert w.status == "adjusted" and w.position_m == pytest.approx((24.0, 1.5, 10.0), abs=1e-9)
    assert w.clearance_m >= 2.0 and "moved along its approach direction" in w.notes[0]


def test_blocked_line_of_sight_is_reported() -> None:
    (p, n) = DEFECTS[0]
    wall = trimesh.creation.box(extents=(0.3, 6.0, 6.0))
    wall.apply_translation([18.0, 1.5, 10.0])  # between the defect and every point out along its normal
    plan = plan_revisit([DefectTarget(1, p, n)], _model(_tower(), wall), RevisitConfig(max_push_m=3.0), 7.0)
    (w,) = plan.waypoints
    assert w.status == "unsafe" and "line of sight to the defect blocked" in w.notes[-1]
    assert any("defect 1" in s and "unsafe" in s for s in plan.warnings)


def test_waypoint_inside_the_structure_is_not_ok() -> None:
    # A defect on the far side of a thick block with its normal pointing into the block: the nominal
    # waypoint lies inside.
    block = trimesh.creation.box(extents=(20.0, 20.0, 20.0))
    block.apply_translation([0.0, 0.0, 10.0])
    target = DefectTarget(1, (10.0, 0.0, 10.0), (-1.0, 0.0, 0.0))
    w = place_waypoint(target, _model(block), RevisitConfig(), 7.0)
    assert w.status == "unsafe"
    assert "inside the structure" in (w.notes[0] if w.notes else "")


def test_low_waypoint_is_raised_to_the_minimum_height() -> None:
    p, n = _on_tower(0.0, 0.4)
    w = place_waypoint(DefectTarget(1, p, n), _model(_tower()), RevisitConfig(), 7.0)
    assert w.position_m[2] == pytest.approx(1.5) and w.pitch_rad < 0.0
    assert w.status == "adjusted" and any("minimum height" in s for s in w.notes)


def test_tour_is_a_permutation_no_longer_than_the_input_order() -> None:
    rng = np.random.default_rng(42)
    for n in (1, 2, 3, 7, 30):
        pts = rng.uniform(0.0, 60.0, size=(n, 3))
        order = tour_order(pts)
        assert sorted(order) == list(range(n)) and order[0] == 0
        assert path_length_m(pts, order) <= path_length_m(pts) + 1e-9
    # Points on a line in shuffled order: the best open tour from the first is known.
    x = np.array([0.0, 5.0, 1.0, 4.0, 2.0, 3.0])
    order = tour_order(np.column_stack([x, np.zeros(6), np.zeros(6)]))
    assert path_length_m(np.column_stack([x, np.zeros(6), np.zeros(6)]), order) == pytest.approx(5.0)


def test_plan_orders_waypoints_and_checks_transits() -> None:
    rng = np.random.default_rng(3)
    angles, heights = rng.uniform(0, 2 * math.pi, 8), rng.uniform(3.0, 25.0, 8)
    targets = [DefectTarget(i + 1, *_on_tower(a, z)) for i, (a, z) in enumerate(zip(angles, heights))]
    plan = plan_revisit(targets, _model(_tower()), RevisitConfig(), 7.0)
    ids = [w.defect_id for w in plan.waypoints]
    assert sorted(ids) == list(range(1, 9)) and ids[0] == 1
    assert plan.tour_cost_m <= plan.input_cost_m + 1e-9
    assert plan.waypoints[0].transit_clear is None
    # Without a structure model the cost is the straight-line length.
    free = plan_revisit(targets, None, RevisitConfig(), 7.0)
    assert free.tour_cost_m == pytest.approx(free.tour_length_m)
    assert free.tour_length_m <= free.input_length_m + 1e-9
    # A leg that crosses the tower is flagged: waypoints on opposite sides at one height.
    across = plan_revisit(
        [DefectTarget(1, *_on_tower(0.0, 10.0)), DefectTarget(2, *_on_tower(math.pi, 10.0))],
        _model(_tower()),
        RevisitConfig(),
        7.0,
    )
    assert across.waypoints[1].transit_clear is False and any("fly around" in s for s in across.warnings)
    assert plan_revisit([], None).waypoints == ()
    unchecked = plan_revisit(targets[:2], None, RevisitConfig(), 7.0)
    assert {w.status for w in unchecked.waypoints} == {"unchecked"} and not unchecked.checked
    assert any("not checked" in s for s in unchecked.warnings)
