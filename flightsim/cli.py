"""`flightsim` command line: fly a mission, fly a revisit of review's waypoints, plan a mission. Thin shell
over the library."""

from __future__ import annotations

import json
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

from aerial_common.cli import user_errors
from aerial_common.config import dump_json
from aerial_common.errors import UserError
from aerial_common.run.atomic import atomic_write_text

if TYPE_CHECKING:  # the simulator is imported lazily: the CLI starts fast
    from flightsim.simulate import SimulationResult

app = typer.Typer(add_completion=False, no_args_is_help=True, help="Simulate drone inspection missions.")
console = Console(stderr=True)


def _overrides(wind: str | None, seed: int | None) -> dict[str, Any]:
    out: dict[str, Any] = {}
    if wind is not None:
        out["wind"] = {"preset": wind}
    if seed is not None:
        out["seed"] = seed
    return out


def _write_outputs(result: SimulationResult, metrics: dict, out: Path, plots: bool) -> None:
    """metrics.json (atomic), the plots, and the terminal summary: the same for `fly` and `revisit`."""
    atomic_write_text(out / "metrics.json", json.dumps(metrics, indent=2))
    if plots:
        from flightsim.plots import plot_errors, plot_paths

        plot_paths(result, out / "paths.png")
        plot_errors(result, out / "errors.png")
    _print_summary(metrics)


WindOpt = Annotated[str | None, typer.Option(help="wind preset override (calm, light, moderate, gusty)")]
SeedOpt = Annotated[int | None, typer.Option(help="random seed override")]
PlotsOpt = Annotated[bool, typer.Option(help="write PNG plots")]


@app.command()
@user_errors
def fly(
    config: Annotated[Path, typer.Argument(help="mission TOML, e.g. configs/tower.toml")],
    out: Annotated[Path, typer.Option("-o", "--out", help="output directory")],
    wind: WindOpt = None,
    seed: SeedOpt = None,
    plots: PlotsOpt = True,
) -> None:
    """Fly a whole mission in closed loop; write OUT/mission.mcap (the flight log), metrics.json and plots."""
    from flightsim.mission import load_mission

    cfg = load_mission(config, _overrides(wind, seed))
    with _naming(config):
        _fly(cfg, out, plots)


@app.command()
@user_errors
def revisit(
    config: Annotated[Path, typer.Argument(help="mission TOML of the site, e.g. configs/tower.toml")],
    waypoints: Annotated[Path, typer.Argument(help="revisit waypoints exported by review (JSON)")],
    out: Annotated[Path, typer.Option("-o", "--out", help="output directory")],
    wind: WindOpt = None,
    seed: SeedOpt = None,
    plots: PlotsOpt = True,
) -> None:
    """Fly one agent from take-off through the revisit waypoints (hovering hold_s at each, camera on the
    defect) and land; write OUT/mission.mcap (same log contract as `fly`), metrics.json with a report per
    waypoint, and plots."""
    from flightsim.mission import load_mission

    cfg = load_mission(config, _overrides(wind, seed))
    with _naming(waypoints):
        _revisit(cfg, waypoints, out, plots)


def _revisit(cfg: Any, waypoints: Path, out: Path, plots: bool) -> None:
    from flightsim.flight_log import fly_revisit_and_log
    from flightsim.metrics import mission_metrics
    from flightsim.planning.revisit import load_revisit

    load_revisit(waypoints, cfg.revisit)  # a malformed file fails before the output directory is made
    _prepare_out(out, cfg)
    with _progress_bar(f"{cfg.name} revisit") as progress:
        flight = fly_revisit_and_log(cfg, waypoints, out / "mission.mcap", progress=progress)
    result = flight.result
    metrics = mission_metrics(result)
    metrics["log"] = {
        "files": [str(p) for p in flight.paths],
        "bytes": sum(p.stat().st_size for p in flight.paths),
        "frames": flight.frames_logged,
        "defects": len(flight.defects),
    }
    metrics["revisit"] = {"waypoints_file": str(waypoints), "waypoints": flight.waypoints}
    metrics["defect_views"] = flight.defect_views
    _write_outputs(result, metrics, out, plots)
    from rich.table import Table

    table = Table(title=f"revisit of {waypoints.name}")
    for col in ("waypoint", "defect", "hold s", "max pos err m", "max yaw err °", "frames", "see defect"):
        table.add_column(col)
    for w in flight.waypoints:
        pe, ye = w["position_error_max_m"], w["yaw_error_max_deg"]
        table.add_row(
            str(w["waypoint"]),
            str(w["defect_id"]),
            f"{w['hold_s']:g}",
            "not reached" if pe is None else f"{pe:.3f}",
            "-" if ye is None else f"{ye:.1f}",
            str(w["frames"]),
            str(w["frames_seeing_look_at"]),
        )
    console.print(table)
    written = ["mission.mcap", "metrics.json"] + (["paths.png", "errors.png"] if plots else [])
    console.print(f"wrote {out}/: " + ", ".join(written))


def _prepare_out(out: Path, cfg: Any) -> None:
    if out.exists() and not out.is_dir():
        raise UserError(f"{out}: exists and is not a directory")
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "config.resolved.json", dump_json(cfg))


@contextmanager
def _progress_bar(description: str) -> Iterator[Any]:
    with Progress(
        TextColumn("[bold]flying[/] {task.description}"),
        BarColumn(),
        TextColumn("{task.fields[t]}"),
        TimeElapsedColumn(),
        console=console,
        transient=True,
    ) as bar:
        task = bar.add_task(description, total=1.0, t="")

        def progress(t: float, total: float) -> None:
            bar.update(task, completed=min(t / max(total, 1e-9), 1.0), t=f"t={t:6.1f} s")

        yield progress


@contextmanager
def _naming(config: Path) -> Iterator[None]:
    """Planning and mission-check errors name the mission file they come from."""
    from flightsim.planning.planner import PlanningError
    from flightsim.simulate import MissionCheckError

    try:
        yield
    except (PlanningError, MissionCheckError) as exc:
        raise type(exc)(f"{config}: {exc}") from None


def _fly(cfg: Any, out: Path, plots: bool) -> None:
    from flightsim.flight_log import fly_and_log
    from flightsim.metrics import mission_metrics
    from flightsim.simulate import simulate

    _prepare_out(out, cfg)
    with _progress_bar(cfg.name) as progress:
        if cfg.log.enabled:
            flight = fly_and_log(cfg, out / "mission.mcap", progress=progress)
            result = flight.result
        else:
            result = simulate(cfg, progress=progress)
    metrics = mission_metrics(result)
    if cfg.log.enabled:
        metrics["log"] = {
            "files": [str(p) for p in flight.paths],
            "bytes": sum(p.stat().st_size for p in flight.paths),
            "frames": flight.frames_logged,
            "defects": len(flight.defects),
        }
        metrics["coverage"] = flight.coverage
        metrics["defect_views"] = flight.defect_views
    _write_outputs(result, metrics, out, plots)
    if cfg.log.enabled:
        cov = metrics["coverage"]
        seen = sum(v >= 2 for v in flight.defect_views.values())
        pl, fl = cov["planned"], cov["flown"]
        console.print(
            f"coverage of the inspected band (≥1 / ≥2 frames): planned {pl['fraction_seen_1']:.1%} / "
            f"{pl['fraction_seen_2']:.1%}, flown {fl['fraction_seen_1']:.1%} / {fl['fraction_seen_2']:.1%}; "
            f"defects seen by ≥2 frames: {seen}/{len(flight.defect_views)}"
        )
    written = (
        (["mission.mcap"] if cfg.log.enabled else [])
        + ["metrics.json"]
        + (["paths.png", "errors.png"] if plots else [])
    )
    console.print(f"wrote {out}/: " + ", ".join(written))


def _print_summary(m: dict[str, Any]) -> None:
    from rich.table import Table

    table = Table(title=f"{m['mission']} (wind {m['wind_preset']}, seed {m['seed']})")
    for col in (
        "agent",
        "flight s",
        "track RMSE m",
        "est RMSE 3-D m",
        "est RMSE z m",
        "MPC med ms",
        "landed",
    ):
        table.add_column(col)
    for a in m["agents"]:
        table.add_row(
            a["agent"],
            f"{a['flight_time_s']:.0f}",
            f"{a['tracking_rmse_m']:.3f}",
            f"{a['estimation_rmse_3d_m']:.3f}",
            f"{a['estimation_rmse_vertical_m']:.3f}",
            f"{a['mpc_solve_median_ms']:.3f}",
            str(a["landed"]),
        )
    console.print(table)
    sep = m["min_agent_separation_m"]
    console.print(
        f"real-time factor {m['real_time_factor']:.1f}×"
        + (f", min separation {sep:.1f} m" if sep is not None else "")
    )


@app.command()
@user_errors
def plan(
    config: Annotated[Path, typer.Argument(help="mission TOML")],
    json_out: Annotated[Path | None, typer.Option("--json", help="write the plan summary here")] = None,
) -> None:
    """Plan a mission (C-CPP) without flying it and print slices, agents and flight times."""
    from flightsim.mission import load_mission
    from flightsim.planning.planner import plan_mission
    from flightsim.world.structure import build_turbine

    cfg = load_mission(config)
    with _naming(config):
        summary = plan_mission(build_turbine(cfg.structure), cfg.planner).summary()
    text = json.dumps(summary, indent=2)
    if json_out:
        atomic_write_text(json_out, text)
    console.print(
        f"Δλ = {summary['slice_spacing_m']:.2f} m, {len(summary['slices'])} slices, "
        f"mission {summary['mission_duration_s']:.0f} s"
    )
    for a in summary["agents"]:
        console.print(
            f"  {a['name']}: {a['work']} — flight {a['flight_time_s']:.0f} s, "
            f"inspection {a['inspection_time_s']:.0f} s, min clearance {a['min_clearance_m']:.2f} m"
        )
    for note in summary["notes"]:
        console.print(f"  note: {note}")
