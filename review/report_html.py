"""The printable HTML defect report: one self-contained file (inline CSS, crops as data: URIs, no script).

For the repair crew and the record: the run's name and dates, how the coordinates are defined, a summary table
and one section per defect with its best-view crop, site-frame and WGS84 coordinates, normal, confidence,
the inspector's note and the frames that see it. Site coordinates in metres (site frame: origin UWB anchor
A1, z up); WGS84 in degrees with ellipsoidal height in metres.

Everything an inspector typed (category, note, inspector name) and every id is escaped with html.escape; the
page also carries a Content-Security-Policy that forbids scripts and any outside resource, so even a missed
escape could not run code or load anything.
"""

from __future__ import annotations

import base64
from html import escape

from review.records import ExportData, ExportedDefect

MAX_OBSERVATION_ROWS = 25

_CSS = """
:root { --ink: #1d232b; --muted: #5b6672; --rule: #d5dbe1; --band: #f3f5f7; }
* { box-sizing: border-box; }
body { font: 14px/1.45 system-ui, -apple-system, "Segoe UI", Roboto, sans-serif; color: var(--ink);
       max-width: 1100px; margin: 2rem auto; padding: 0 1.5rem; }
h1 { font-size: 1.6rem; margin: 0 0 .4rem; } h2 { font-size: 1.2rem; margin: 1.6rem 0 .6rem; }
h3 { font-size: 1rem; margin: 1rem 0 .4rem; }
.meta { display: grid; grid-template-columns: max-content 1fr; gap: .15rem 1rem; margin: .6rem 0; }
.meta dt { color: var(--muted); } .meta dd { margin: 0; }
table { border-collapse: collapse; width: 100%; font-size: 12.5px; }
th, td { border-bottom: 1px solid var(--rule); padding: .3rem .45rem; text-align: left; vertical-align: top; }
th { background: var(--band); font-weight: 600; }
td.num, th.num { text-align: right; font-variant-numeric: tabular-nums; white-space: nowrap; }
.defect { border-top: 2px solid var(--ink); margin-top: 2rem; padding-top: .4rem; }
.defect-body { display: grid; grid-template-columns: 200px 1fr; gap: 1.2rem; }
figure { margin: 0; } .crop { position: relative; width: 200px; height: 200px; }
.crop::after { content: ""; position: absolute; left: 50%; top: 50%; width: 30px; height: 30px;
       margin: -15px 0 0 -15px; border: 2px solid rgba(255, 64, 64, .85); border-radius: 50%; }
figure img { width: 200px; height: 200px; object-fit: contain; background: #000;
       border: 1px solid var(--rule); display: block; }
figcaption { color: var(--muted); font-size: 12px; }
.nocrop { width: 200px; height: 200px; display: flex; align-items: center; justify-content: center;
       background: var(--band); color: var(--muted); border: 1px solid var(--rule); text-align: center; }
.note { white-space: pre-wrap; background: var(--band); padding: .5rem .7rem;
        border-left: 3px solid var(--rule); }
.sev { display: inline-block; min-width: 1.6em; text-align: center; border-radius: 3px; color: #fff;
       font-weight: 700; padding: 0 .3em; }
.sev1 { background: #4b8b3b; } .sev2 { background: #8a9a2b; } .sev3 { background: #c98a12; }
.sev4 { background: #d0591c; } .sev5 { background: #b3181c; }
.approximate { color: #a0520b; font-weight: 600; }
.warn { color: #a0520b; }
footer { margin-top: 2.5rem; color: var(--muted); font-size: 12px; border-top: 1px solid var(--rule); }
@page { size: A4; margin: 14mm; }
@media print {
  body { margin: 0; max-width: none; padding: 0; font-size: 11px; }
  a { color: inherit; text-decoration: none; }
  .defect { break-before: page; page-break-before: always; }
  .defect-body, figure, tr { break-inside: avoid; page-break-inside: avoid; }
  .crop::after { -webkit-print-color-adjust: exact; print-color-adjust: exact; }
  thead { display: table-header-group; }
  .sev, th { -webkit-print-color-adjust: exact; print-color-adjust: exact; }
}
"""

_CSP = "default-src 'none'; img-src data:; style-src 'unsafe-inline'; base-uri 'none'; form-action 'none'"


def _e(x: object) -> str:
    return escape("" if x is None else str(x), quote=True)


def _f(v: float | None, digits: int) -> str:
    return "–" if v is None else f"{v:.{digits}f}"


def _latlon(lat: float, lon: float, digits: int = 8) -> str:
    ns, ew = ("N" if lat >= 0 else "S"), ("E" if lon >= 0 else "W")
    return f"{abs(lat):.{digits}f}° {ns}, {abs(lon):.{digits}f}° {ew}"


def _category(c: str) -> str:
    return _e(c.replace("_", " "))


def _sev(s: int) -> str:
    k = int(s) if int(s) in (1, 2, 3, 4, 5) else 3
    return f'<span class="sev sev{k}">{_e(s)}</span>'


def _confidence(c: str) -> str:
    return f'<span class="approximate">{_e(c)}</span>' if c == "approximate" else _e(c)


def _crop(d: ExportedDefect) -> str:
    if d.crop_jpeg is None or d.best is None:
        return '<div class="nocrop">no frame sees this defect</div>'
    b64 = base64.b64encode(d.crop_jpeg).decode("ascii")
    cap = f"best view: {_e(d.best.frame_id)} at ({d.best.u_px:.0f}, {d.best.v_px:.0f}) px"
    alt = f"best view of defect {d.record.id}"
    # The ring is drawn by CSS over the untouched image: the defect is at the crop's centre.
    img = f'<div class="crop"><img src="data:image/jpeg;base64,{b64}" alt="{_e(alt)}"></div>'
    return f"<figure>{img}<figcaption>{cap}</figcaption></figure>"


def _dl(rows: list[tuple[str, str]]) -> str:
    return '<dl class="meta">' + "".join(f"<dt>{_e(k)}</dt><dd>{v}</dd>" for k, v in rows) + "</dl>"


def _summary(data: ExportData) -> str:
    geo = data.georeference is not None
    head = ["id", "category", "severity", "confidence", "x (m)", "y (m)", "z (m)"]
    head += ["latitude (°)", "longitude (°)", "height (m)"] if geo else []
    head += ["frames", "inspector"]
    num = {"id", "x (m)", "y (m)", "z (m)", "latitude (°)", "longitude (°)", "height (m)", "frames"}
    ths = "".join(f'<th class="num">{_e(h)}</th>' if h in num else f"<th>{_e(h)}</th>" for h in head)
    rows = []
    for d in data.defects:
        r = d.record
        cells = [
            f'<td class="num"><a href="#defect-{r.id}">{r.id}</a></td>',
            f"<td>{_category(r.category)}</td>",
            f"<td>{_sev(r.severity)}</td>",
            f"<td>{_confidence(r.confidence)}</td>",
            *(f'<td class="num">{_f(v, 2)}</td>' for v in r.position_m),
        ]
        if geo:
            lat, lon, h = d.wgs84 or (None, None, None)
            cells += [f'<td class="num">{_f(lat, 7)}</td>', f'<td class="num">{_f(lon, 7)}</td>']
            cells += [f'<td class="num">{_f(h, 2)}</td>']
        cells += [f'<td class="num">{len(d.observations)}</td>', f"<td>{_e(r.inspector)}</td>"]
        rows.append("<tr>" + "".join(cells) + "</tr>")
    if not rows:
        span = len(head)
        rows.append(f'<tr><td colspan="{span}">No defects have been recorded for this run.</td></tr>')
    return f"<table><thead><tr>{ths}</tr></thead><tbody>{''.join(rows)}</tbody></table>"


def _observations(d: ExportedDefect) -> str:
    if not d.observations:
        return "<p>No frame of the run sees this defect (out of view, facing away or occluded).</p>"
    obs = sorted(d.observations, key=lambda o: (o.angle_deg, o.distance_m))
    head = (
        "<tr><th>frame</th><th class='num'>u (px)</th><th class='num'>v (px)</th>"
        "<th class='num'>distance (m)</th><th class='num'>angle (°)</th><th>pose</th></tr>"
    )
    rows = [
        f"<tr><td>{_e(o.frame_id)}</td><td class='num'>{o.u_px:.1f}</td><td class='num'>{o.v_px:.1f}</td>"
        f"<td class='num'>{o.distance_m:.2f}</td><td class='num'>{o.angle_deg:.1f}</td>"
        f"<td>{'SfM-refined' if o.registered else 'UWB only'}</td></tr>"
        for o in obs[:MAX_OBSERVATION_ROWS]
    ]
    more = len(obs) - MAX_OBSERVATION_ROWS
    tail = f"<p>… and {more} more frames (all of them in the JSON and CSV exports).</p>" if more > 0 else ""
    title = f"<h3>Frames that see it ({len(obs)}, most head-on first)</h3>"
    return f"{title}<table><thead>{head}</thead><tbody>{''.join(rows)}</tbody></table>{tail}"


def _defect(d: ExportedDefect, has_geo: bool) -> str:
    r = d.record
    x, y, z = r.position_m
    nx, ny, nz = r.normal
    rows = [
        ("category", _category(r.category)),
        ("severity", _sev(r.severity) + " of 5"),
        ("confidence", _confidence(r.confidence)),
        ("site position", f"x {x:.3f} m, y {y:.3f} m, z {z:.3f} m"),
        ("surface normal", f"({nx:.3f}, {ny:.3f}, {nz:.3f})"),
    ]
    if has_geo and d.wgs84 is not None:
        lat, lon, h = d.wgs84
        rows.append(("WGS84", f"{_latlon(lat, lon)}, {h:.2f} m ellipsoidal"))
    rows += [
        ("inspector", _e(r.inspector) or "–"),
        ("marked on", _e(r.source_frame_id) if r.source_frame_id else "the 3-D model"),
        ("created / updated", f"{_e(r.created_utc)} / {_e(r.updated_utc)} (version {_e(r.version)})"),
    ]
    note = f'<h3>Note</h3><p class="note">{_e(r.note)}</p>' if r.note else ""
    return (
        f'<section class="defect" id="defect-{r.id}"><h2>Defect {r.id}: {_category(r.category)}, '
        f"severity {_e(r.severity)}</h2>"
        f'<div class="defect-body">{_crop(d)}<div>{_dl(rows)}</div></div>{note}{_observations(d)}</section>'
    )


def _coordinates(data: ExportData) -> str:
    anchors = data.site.get("anchors_m") or {}
    names = data.site.get("anchor_names") or {}
    anchor_txt = ", ".join(
        f"{_e(names.get(k, 'anchor ' + str(k)))} ({', '.join(f'{float(c):.2f}' for c in v)})"
        for k, v in anchors.items()
    )
    rows = [
        ("site frame", "origin at UWB anchor A1, z up, metres; normals point out of the surface"),
    ]
    if anchor_txt:
        rows.append(("UWB anchors (m)", anchor_txt))
    g = data.georeference
    if g is None:
        rows.append(("WGS84", '<span class="warn">no georeference: site-frame coordinates only</span>'))
    else:
        rows.append(
            (
                "georeference",
                f"origin {_latlon(g.latitude_deg, g.longitude_deg)}, {g.height_m:.2f} m ellipsoidal; "
                f"site +x points {g.heading_deg:.2f}° clockwise from true north",
            )
        )
        rows.append(("WGS84 heights", "ellipsoidal (above the WGS84 ellipsoid, not above sea level)"))
    return _dl(rows)


def render_report(data: ExportData) -> str:
    """The report as one HTML document (UTF-8 text)."""
    has_geo = data.georeference is not None
    meta = [
        ("run", _e(data.run_name)),
        ("mission", _e(data.mission) or "–"),
        ("mission start (UTC)", _e(data.mission_start_utc) or "–"),
        ("run created (UTC)", _e(data.run_created_utc) or "–"),
        ("report generated (UTC)", _e(data.generated_utc)),
        ("defects", str(len(data.defects))),
    ]
    warnings = ""
    if data.warnings:
        warnings = "<h2>Warnings</h2><ul>" + "".join(f'<li class="warn">{_e(w)}</li>' for w in data.warnings)
        warnings += "</ul>"
    sections = "".join(_defect(d, has_geo) for d in data.defects)
    title = f"Defect report: {_e(data.run_name)}"
    return (
        "<!DOCTYPE html>\n"
        '<html lang="en"><head><meta charset="utf-8">'
        f'<meta http-equiv="Content-Security-Policy" content="{_CSP}">'
        '<meta name="viewport" content="width=device-width, initial-scale=1">'
        f"<title>{title}</title><style>{_CSS}</style></head>\n<body>"
        f"<header><h1>{title}</h1>{_dl(meta)}</header>"
        f"<h2>Coordinates</h2>{_coordinates(data)}"
        f"<h2>Summary</h2>{_summary(data)}{warnings}"
        f"{sections}"
        "<footer><p>Aerial Inspector defect report. Site coordinates are the mission's UWB anchor frame; "
        "confidence 'approximate' means the position came from the approximate structure model and the "
        "frame's UWB pose (metres rather than centimetres).</p></footer>"
        "</body></html>\n"
    )
