"""Report stage: what registered and where, residuals, refined-vs-UWB pose differences, timings, and (for
simulated logs) the error of refined and UWB poses against ground truth; a terminal summary (rich) and
plots (matplotlib, Agg) in the run directory.

Units: positions metres (site frame), rotations degrees, times seconds on the mission clock; camera
centres are those of `world_from_cam` (OpenCV camera). A frame's "UWB pose" is the logged estimator's pose
at the image stamp composed with the body->camera extrinsic; its prior is that pose, or ingest's
UWB-inertial smoothed pose where the log let ingest smooth (recon.smoother); its refined pose exists only
when SfM registered it in a metric (site-frame) model. "refined − UWB" differences are against the prior.
"""

from __future__ import annotations

import dataclasses
import io
import math
import resource
from collections import Counter, defaultdict
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from rich.console import Console, Group
from rich.table import Table
from rich.text import Text

from aerial_common.config import spec
from aerial_common.run.atomic import atomic_write_bytes, atomic_write_text
from aerial_common.run.frames import FrameRecord, rotation_difference_deg
from aerial_common.run.layout import RunLayout
from recon.sfm import pose_errors
from recon.verdicts import VERDICT_MARKS, ChecksConfig, Verdict

STATUS_COLOURS = {
    "registered": "#2ca02c",
    "unregistered": "#d62728",
    "keyframe": "#1f77b4",
    "rejected_blur": "#ff7f0e",
    "not_keyframe": "#b0b0b0",
    "pending": "#b0b0b0",
}


@dataclass(frozen=True)
class ReportConfig:
    plots: bool = spec(True, doc="write centres.png and errors.png into <run>/report/")
    plot_dpi: int = spec(120, lo=50, hi=600)
    stretch_min_frames: int = spec(1, lo=1, hi=10000, doc="shortest run of unregistered keyframes listed")


def _stats(values: Sequence[float]) -> dict[str, float | int | None]:
    if not values:
        return {"n": 0, "median": None, "p90": None, "max": None, "rmse": None}
    a = np.asarray(values, dtype=float)
    return {
        "n": int(a.size),
        "median": float(np.median(a)),
        "p90": float(np.percentile(a, 90)),
        "max": float(a.max()),
        "rmse": float(np.sqrt(np.mean(a**2))),
    }


def unregistered_stretches(frames: Sequence[FrameRecord], min_frames: int = 1) -> list[dict[str, Any]]:
    """Runs of consecutive unregistered keyframes per agent (in time order): where along the flight SfM
    failed (the paper's white tower loses texture higher up)."""
    by_agent: dict[str, list[FrameRecord]] = defaultdict(list)
    for f in frames:
        if f.status in ("registered", "unregistered"):
            by_agent[f.agent].append(f)
    out = []
    for agent in sorted(by_agent):
        seq = sorted(by_agent[agent], key=lambda f: f.t_s)
        run: list[FrameRecord] = []
        for f in [*seq, None]:
            if f is not None and f.status == "unregistered":
                run.append(f)
                continue
            if len(run) >= min_frames:
                # Heights from the priors; none without priors (the placeholder says nothing).
                z = [r.centre_prior_m[2] for r in run if r.has_prior] or [math.nan]
                out.append(
                    {
                        "agent": agent,
                        "t_start_s": run[0].t_s,
                        "t_end_s": run[-1].t_s,
                        "frames": len(run),
                        "z_min_m": float(min(z)),
                        "z_max_m": float(max(z)),
                    }
                )
            run = []
    return out


def prior_kind(ingest_report: Mapping[str, Any]) -> str:
    """What a frame's prior is, in the words of the summary: a photo's GPS position, else the logged pose."""
    return "GPS position" if ingest_report.get("input") == "photos" else "UWB pose"


def build_report(
    layout: RunLayout,
    frames: Sequence[FrameRecord],
    stage_reports: Mapping[str, Mapping[str, Any]],
    cfg: ReportConfig,
    checks: ChecksConfig | None = None,
) -> dict[str, Any]:
    """The report (a JSON-ready dict); writes the plots and summary.txt into the report directory.
    `checks` decides which SfM residual is too large to print as a figure."""
    checks = checks or ChecksConfig()
    status = Counter(f.status for f in frames)
    per_agent: dict[str, Counter[str]] = defaultdict(Counter)
    for f in frames:
        per_agent[f.agent][f.status] += 1
    keyframes = [f for f in frames if f.status in ("registered", "unregistered")]
    registered = [f for f in frames if f.status == "registered"]
    sfm = dict(stage_reports.get("sfm", {}))
    ingest = stage_reports.get("ingest", {})
    metric = bool(sfm.get("metric", False))
    # Refined poses are comparable with the priors (and the truth) only in a metric, site-frame model.
    refined = [f for f in registered if metric and f.has_prior and f.world_from_cam_refined is not None]
    d_pos = [float(np.linalg.norm(f.world_from_cam_refined[:3, 3] - f.centre_prior_m)) for f in refined]
    d_rot = [rotation_difference_deg(f.world_from_cam_prior, f.world_from_cam_refined) for f in refined]
    reproj = sfm.get("mean_reprojection_error_px")
    # No figure (no points: null) prints as "–"; a number beyond what COLMAP's filters allow is not printed.
    plausible = not isinstance(reproj, int | float) or (
        math.isfinite(reproj) and reproj <= checks.sfm.failed_reprojection_error_px
    )

    truth = None
    truth_poses: dict[str, np.ndarray] = {}
    if layout.truth_json.is_file():
        doc = layout.read_json(layout.truth_json)
        truth_poses = {k: np.asarray(v, dtype=float) for k, v in doc.get("world_from_cam", {}).items()}
        reg_ids = [f.frame_id for f in refined]
        # "UWB" is the logged estimate the aircraft flew on; where ingest smoothed the trajectory, the prior
        # SfM started from is scored on its own rows.
        logged = [
            f
            if f.world_from_cam_estimator is None
            else f.replace(world_from_cam_prior=f.world_from_cam_estimator)
            for f in frames
        ]
        truth = {
            "frames_with_truth": len(truth_poses),
            "refined": dataclasses.asdict(pose_errors(refined, truth_poses, "refined")),
            "uwb_same_frames": dataclasses.asdict(
                pose_errors(logged, truth_poses, "prior", frame_ids=reg_ids)
            ),
            "uwb_all_frames": dataclasses.asdict(pose_errors(logged, truth_poses, "prior")),
            "defects": len(doc.get("defects", [])),
        }
        if any(f.world_from_cam_estimator is not None for f in frames):
            truth["smoothed_same_frames"] = dataclasses.asdict(
                pose_errors(frames, truth_poses, "prior", frame_ids=reg_ids)
            )
            truth["smoothed_all_frames"] = dataclasses.asdict(pose_errors(frames, truth_poses, "prior"))

    timings = {s: r.get("seconds") for s, r in stage_reports.items() if s != "report"}
    report: dict[str, Any] = {
        "frames": {
            "total": len(frames),
            "by_status": dict(sorted(status.items())),
            "by_agent": {a: dict(sorted(c.items())) for a, c in sorted(per_agent.items())},
        },
        "keyframes": len(keyframes),
        "registered": len(registered),
        "unregistered": len(keyframes) - len(registered),
        "registration_ratio": (len(registered) / len(keyframes)) if keyframes else None,
        "unregistered_stretches": unregistered_stretches(frames, cfg.stretch_min_frames),
        "metric": metric,
        "has_priors": bool(ingest.get("has_priors", False)),
        "prior_kind": prior_kind(ingest),
        "georegistration": sfm.get("georegistration"),
        "mean_reprojection_error_px": reproj,
        "mean_reprojection_error_plausible": plausible,
        "points": sfm.get("points", 0),
        "mean_track_length": sfm.get("mean_track_length"),
        "refined_minus_uwb": {"position_m": _stats(d_pos), "rotation_deg": _stats(d_rot)},
        "truth": truth,
        "dense": _dense_summary(stage_reports.get("dense", {})),
        "timings_s": timings,
        "sfm_timings_s": sfm.get("timings_s", {}),
        # Peak resident memory of this process (the stages that ran in it; COLMAP runs in-process).
        "peak_memory_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        "outputs": _outputs(layout),
        "warnings": [w for s, r in stage_reports.items() if s != "report" for w in r.get("warnings", [])],
        "verdicts": {s: r.get("verdict") for s, r in stage_reports.items() if s != "report"},
    }
    plots = []
    if cfg.plots and frames:
        site = layout.read_json(layout.site_json) if layout.site_json.is_file() else {}
        _plot_centres(layout.plot("centres"), frames, site, cfg.plot_dpi)
        plots.append("centres.png")
        _plot_errors(layout.plot("errors"), refined, truth_poses, d_pos, d_rot, cfg.plot_dpi)
        plots.append("errors.png")
    report["plots"] = plots
    atomic_write_text(layout.summary_txt, summary_text(report))
    return report


def _dense_summary(dense: Mapping[str, Any]) -> dict[str, Any] | None:
    """What the dense stage made (None when it did not run or was disabled)."""
    if not dense or not dense.get("enabled", False):
        return None
    keep = ("backend", "views", "depth_maps", "fused_points", "mesh_faces", "web_faces")
    keep += ("seconds_per_depth_map",)
    return {k: dense.get(k) for k in keep}


def _outputs(layout: RunLayout) -> dict[str, str | None]:
    def rel(p: Path) -> str | None:
        return str(p.relative_to(layout.root)) if p.exists() else None

    return {
        "frames_csv": rel(layout.frames_csv),
        "frames_json": rel(layout.frames_json),
        "model_dir": rel(layout.model_dir),
        "points_ply": rel(layout.points_ply),
        "fused_ply": rel(layout.fused_ply),
        "mesh_ply": rel(layout.mesh_ply),
        "web_mesh": rel(layout.web_mesh),
        "images_dir": rel(layout.images_dir),
        "colmap_log": rel(layout.colmap_log),
    }


# --------------------------------------------------------------------------- plots


def _figure(width_in: float, height_in: float):  # matplotlib Figure
    # The object API with the Agg canvas: no pyplot global state, no display needed.
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width_in, height_in), layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _save(fig: Any, path: Path, dpi: int) -> None:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    atomic_write_bytes(path, buf.getvalue())


def _plot_centres(path: Path, frames: Sequence[FrameRecord], site: Mapping[str, Any], dpi: int) -> None:
    """Camera centres (refined where registered, else UWB) from above and as height over time, coloured by
    status; anchors as triangles."""
    fig = _figure(11.0, 4.8)
    top, side = fig.subplots(1, 2, width_ratios=[1.0, 1.4])
    order = ["not_keyframe", "pending", "rejected_blur", "keyframe", "unregistered", "registered"]
    agents = sorted({f.agent for f in frames})
    markers = "os^Dv<>p"
    for st in order:
        for ai, agent in enumerate(agents):
            sel = [f for f in frames if f.status == st and f.agent == agent]
            if not sel:
                continue
            c = np.array([f.world_from_cam[:3, 3] for f in sel])
            t = np.array([f.t_s for f in sel])
            small = st in ("not_keyframe", "pending")
            kw = {"s": 6 if small else 16, "c": STATUS_COLOURS[st], "marker": markers[ai % len(markers)]}
            label = f"{st} ({agent})" if len(agents) > 1 else st
            top.scatter(c[:, 0], c[:, 1], label=label, **kw)
            side.scatter(t, c[:, 2], **kw)
    anchors = np.array(list(site.get("anchors_m", {}).values()), dtype=float).reshape(-1, 3)
    if anchors.size:
        top.scatter(anchors[:, 0], anchors[:, 1], marker="^", c="k", s=40, label="UWB anchors")
    top.set_aspect("equal", adjustable="datalim")
    top.set_xlabel("x (m, site)")
    top.set_ylabel("y (m, site)")
    top.set_title("camera centres, from above")
    side.set_xlabel("time (s)")
    side.set_ylabel("z (m, site)")
    side.set_title("camera height along the flight")
    top.legend(fontsize=7, loc="best", markerscale=1.2)
    for ax in (top, side):
        ax.grid(True, alpha=0.3)
    _save(fig, path, dpi)


def _plot_errors(
    path: Path,
    refined: Sequence[FrameRecord],
    truth: Mapping[str, np.ndarray],
    d_pos: Sequence[float],
    d_rot: Sequence[float],
    dpi: int,
) -> None:
    """Left: refined-minus-UWB camera-centre differences. Right: errors against ground truth of the refined
    and the UWB centres (same frames) when the log had truth, else the rotation differences."""
    fig = _figure(10.0, 4.0)
    left, right = fig.subplots(1, 2)
    if d_pos:
        left.hist(np.asarray(d_pos) * 100.0, bins=30, color="#1f77b4")
    left.set_xlabel("|refined − UWB| camera centre (cm)")
    left.set_ylabel("frames")
    left.set_title(f"refined vs UWB ({len(d_pos)} registered frames)")
    with_truth = [f for f in refined if f.frame_id in truth]
    if with_truth:
        e_ref = [
            np.linalg.norm(f.world_from_cam_refined[:3, 3] - truth[f.frame_id][:3, 3]) * 100
            for f in with_truth
        ]
        e_uwb = [np.linalg.norm(f.centre_prior_m - truth[f.frame_id][:3, 3]) * 100 for f in with_truth]
        hi = float(max(max(e_ref), max(e_uwb)))
        bins = np.linspace(0.0, hi * 1.01 + 1e-6, 30)
        right.hist(
            e_uwb, bins=bins, alpha=0.6, color="#d62728", label=f"UWB (median {np.median(e_uwb):.1f} cm)"
        )
        right.hist(
            e_ref, bins=bins, alpha=0.6, color="#2ca02c", label=f"refined (median {np.median(e_ref):.1f} cm)"
        )
        right.set_xlabel("camera-centre error vs ground truth (cm)")
        right.set_title("against ground truth")
        right.legend(fontsize=8)
    else:
        if d_rot:
            right.hist(d_rot, bins=30, color="#9467bd")
        right.set_xlabel("refined vs UWB rotation (deg)")
        right.set_title("rotation differences")
    right.set_ylabel("frames")
    for ax in (left, right):
        ax.grid(True, alpha=0.3)
    _save(fig, path, dpi)


# --------------------------------------------------------------------------- the terminal summary


def _f(v: Any, unit: str = "", scale: float = 1.0, digits: int = 3) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    return f"{v * scale:.{digits}f}{unit}"


def summary_renderable(
    report: Mapping[str, Any], run_dir: Path | None = None, verdicts: Mapping[str, Verdict] | None = None
) -> Group:
    """The report as rich tables (what `recon run` prints), ending with one verdict line per stage
    (`verdicts`, else those the report recorded)."""
    parts: list[Any] = []
    fr = report["frames"]
    t = Table(title="frames", title_justify="left")
    statuses = sorted({s for c in fr["by_agent"].values() for s in c})
    t.add_column("agent")
    for s in statuses:
        t.add_column(s.replace("_", " "), justify="right")
    for agent, counts in fr["by_agent"].items():
        t.add_row(agent, *(str(counts.get(s, 0)) for s in statuses))
    parts.append(t)

    kf, reg = report["keyframes"], report["registered"]
    line = f"SfM registered {reg} of {kf} keyframes"
    if kf:
        line += f" ({100.0 * reg / kf:.0f} %)"
    if report.get("mean_reprojection_error_plausible", True):
        reproj = _f(report["mean_reprojection_error_px"], " px")
    else:
        reproj = "not a plausible figure (see the sfm verdict)"
    line += f", {report['points']} points, mean reprojection error {reproj}"
    parts.append(Text(line))
    if not report["has_priors"]:
        parts.append(
            Text("no pose priors: the model is not metric and not in the site frame", style="yellow")
        )
    elif not report["metric"] and reg:
        parts.append(Text("the model is not metric (not in the site frame)", style="yellow"))
    keeps = f"they keep their {report.get('prior_kind', 'UWB pose')}s" if report["has_priors"] else "no pose"
    for s in report["unregistered_stretches"]:
        # Without priors the height along the flight is unknown (null).
        z = "" if s.get("z_min_m") is None else f", z {s['z_min_m']:.1f}–{s['z_max_m']:.1f} m"
        parts.append(
            Text(
                f"  unregistered: {s['agent']} t {s['t_start_s']:.1f}–{s['t_end_s']:.1f} s, "
                f"{s['frames']} keyframe{'s' if s['frames'] != 1 else ''}{z} ({keeps})",
                style="yellow",
            )
        )
    d = report["refined_minus_uwb"]
    if d["position_m"]["n"]:
        parts.append(
            Text(
                f"refined − UWB: centre median {_f(d['position_m']['median'], ' m')}, p90 "
                f"{_f(d['position_m']['p90'], ' m')}, max {_f(d['position_m']['max'], ' m')}; "
                "rotation median "
                f"{_f(d['rotation_deg']['median'], '°', digits=2)}"
            )
        )
    tr = report.get("truth")
    if tr:
        tt = Table(title="against ground truth (camera centres, rotations)", title_justify="left")
        for col in ("poses", "frames", "centre RMSE", "centre median", "centre max", "rot median", "rot max"):
            tt.add_column(col, justify="right" if col != "poses" else "left")
        for name, key in (
            ("refined", "refined"),
            ("UWB (logged), same frames", "uwb_same_frames"),
            ("UWB (logged), all", "uwb_all_frames"),
            ("UWB-inertial smoothed, same frames", "smoothed_same_frames"),
            ("UWB-inertial smoothed, all", "smoothed_all_frames"),
        ):
            e = tr.get(key)
            if not e or not e["n"]:
                continue
            tt.add_row(
                name, str(e["n"]), _f(e["centre_rmse_m"], " m"), _f(e["centre_median_m"], " m"),
                _f(e["centre_max_m"], " m"), _f(e["rotation_median_deg"], "°", digits=2),
                _f(e["rotation_max_deg"], "°", digits=2),
            )  # fmt: skip
        parts.append(tt)
    dn = report.get("dense")
    if dn:
        maps = dn.get("depth_maps") or {}
        per_map = _f((dn.get("seconds_per_depth_map") or {}).get("median"), " s", digits=2)
        n_maps = maps.get("written", 0) + maps.get("resumed", 0)
        line = (
            f"dense ({dn.get('backend')}): {n_maps} depth maps of {dn.get('views', 0)} views "
            f"({per_map} each), "
            f"{dn.get('fused_points', 0)} fused points, mesh {dn.get('mesh_faces', 0)} faces "
            f"(web copy {dn.get('web_faces', 0)})"
        )
        parts.append(Text(line + ("; `recon eval` scores it against the truth" if tr else "")))
    tim = report.get("timings_s", {})
    if tim:
        line = "time: " + ", ".join(f"{k} {_f(v, ' s', digits=1)}" for k, v in tim.items())
        if report.get("peak_memory_mib"):
            line += f"; peak memory {report['peak_memory_mib']:.0f} MiB"
        parts.append(Text(line))
    if run_dir is not None:
        outs = [v for v in report.get("outputs", {}).values() if v]
        plots = [f"report/{p}" for p in report.get("plots", [])]
        parts.append(Text(f"outputs in {run_dir}: " + ", ".join(outs + plots)))
    if verdicts is None:
        verdicts = {
            s: v for s, d in (report.get("verdicts") or {}).items() if (v := Verdict.from_dict(d)) is not None
        }
    parts.extend(verdict_line(stage, v) for stage, v in verdicts.items())
    return Group(*parts)


def verdict_line(stage: str, verdict: Verdict) -> Text:
    """`✓ sfm: ok`, `! sfm: degraded: …`, `✗ sfm: failed: …` (the mark and the colour say the level)."""
    mark, colour = VERDICT_MARKS[verdict.level]
    return Text(f"{mark} {stage}: {verdict}", style=colour if verdict.level != "ok" else "")


def summary_text(report: Mapping[str, Any]) -> str:
    buf = io.StringIO()
    Console(file=buf, width=110, color_system=None, force_terminal=False).print(summary_renderable(report))
    return buf.getvalue()
