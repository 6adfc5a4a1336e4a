"""`recon` command line: a thin shell over recon.pipeline (run) and recon.ingest (info).

Only this module turns errors into messages and exit codes (aerial_common.cli.user_errors: `error: <file>:
<problem>` on stderr, exit 2 for user errors, 4 for a full disk); runs that complete with warnings print
`warning: ...` lines. `recon run` ends its summary with one verdict line per stage and exits 0 when every
stage is ok or degraded, 3 when a stage failed (after writing everything it could).
Progress bars and warnings go to stderr, the summary to stdout.
"""

from __future__ import annotations

import io
import os
import sys
from enum import StrEnum
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, SpinnerColumn, TextColumn, TimeElapsedColumn
from rich.progress import Progress as RichProgressBar
from rich.table import Table

from aerial_common import logcontract as lc
from aerial_common.cli import finite_option, user_errors
from recon.verdicts import VERDICT_MARKS, Verdict

EXIT_STAGE_FAILED = 3  # the run completed, but a stage's verdict is `failed`

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    help="Reconstruct inspected structures from drone flight logs (MCAP) with UWB pose priors.",
)


class Stage(StrEnum):
    ingest = "ingest"
    keyframes = "keyframes"
    enhance = "enhance"
    sfm = "sfm"
    dense = "dense"
    report = "report"


def _stdout_console() -> Console:
    # Piped output (files, CI logs, tests) gets wide lines instead of ellipsised table cells.
    return Console(highlight=False, soft_wrap=True, width=None if sys.stdout.isatty() else 160)


def _stderr_console() -> Console:
    # COLMAP's log is routed by pointing file descriptor 2 at a file during SfM; a duplicate of the
    # original descriptor keeps the progress bars on the terminal meanwhile.
    try:
        stream: Any = os.fdopen(os.dup(sys.stderr.fileno()), "w", buffering=1, encoding="utf-8")
    except (OSError, ValueError, io.UnsupportedOperation, AttributeError):
        stream = sys.stderr
    width = None if getattr(stream, "isatty", lambda: False)() else 160
    return Console(file=stream, highlight=False, soft_wrap=True, width=width)


class _Bars:
    """recon.pipeline.Progress drawn with rich: one transient bar (or spinner) per stage."""

    def __init__(self, console: Console) -> None:
        self._console = console
        self._bar: RichProgressBar | None = None
        self._task: Any = None

    def begin(self, stage: str, description: str, total: int | None) -> None:
        self._bar = RichProgressBar(
            SpinnerColumn(),
            TextColumn("[bold]{task.fields[stage]}[/]  {task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            TimeElapsedColumn(),
            console=self._console,
            transient=True,
        )
        self._bar.start()
        self._task = self._bar.add_task(description, total=total, stage=stage)

    def advance(self, n: int = 1) -> None:
        if self._bar is not None:
            self._bar.update(self._task, advance=n)

    def end(self) -> None:
        if self._bar is not None:
            self._bar.stop()
            self._bar = None

    def finish(self, stage: str, verdict: Verdict, seconds: float) -> None:
        # Only now are the stage's outputs and report in place; the mark says the verdict's level.
        mark, colour = VERDICT_MARKS[verdict.level]
        note = "" if verdict.level == "ok" else f" {verdict.level}"
        self._console.print(f"[{colour}]{mark}[/] {stage} ({seconds:.1f} s){note}")


def _overrides(
    image_topic: list[str] | None, pose_topic: list[str] | None, time_offset: float | None
) -> dict[str, Any]:
    ingest: dict[str, Any] = {}
    if image_topic:
        ingest["image_topics"] = list(image_topic)
    if pose_topic:
        ingest["pose_topics"] = list(pose_topic)
    if time_offset is not None:
        ingest["time_offset_s"] = time_offset
    return {"ingest": ingest} if ingest else {}


ImageTopicOpt = Annotated[
    list[str] | None,
    typer.Option("--image-topic", help="use this image topic (repeatable); default: every image topic"),
]
PoseTopicOpt = Annotated[
    list[str] | None,
    typer.Option("--pose-topic", help="use this pose topic (repeatable); default: found by schema"),
]


@app.command()
@user_errors
def run(
    logs: Annotated[
        list[Path],
        typer.Argument(
            help="flight logs (MCAP, rosbag2 directory, ROS 1 .bag: several make one model), or photos"
        ),
    ],
    out: Annotated[Path, typer.Option("-o", "--out", help="run directory, e.g. runs/tower")],
    from_stage: Annotated[
        Stage | None, typer.Option("--from", help="redo this stage and all after it")
    ] = None,
    config: Annotated[
        Path | None, typer.Option("--config", help="recon TOML (default: configs/recon.toml values)")
    ] = None,
    force: Annotated[
        bool, typer.Option("--force", help="replace a run of other logs in the directory")
    ] = False,
    image_topic: ImageTopicOpt = None,
    pose_topic: PoseTopicOpt = None,
    time_offset: Annotated[
        float | None,
        typer.Option("--time-offset", help="seconds added to image stamps before the pose lookup"),
    ] = None,
) -> None:
    """Ingest the logs, select keyframes, enhance, run SfM with the UWB pose priors, and report."""
    from recon.config import load_recon_config
    from recon.pipeline import run as run_pipeline
    from recon.report import summary_renderable

    finite_option("--time-offset", time_offset)
    cfg = load_recon_config(config, _overrides(image_topic, pose_topic, time_offset))
    err = _stderr_console()
    result = run_pipeline(
        logs, out, cfg, from_stage=from_stage.value if from_stage else None, force=force, progress=_Bars(err)
    )
    skipped = [s.name for s in result.stages if not s.ran]
    if skipped:
        err.print(f"resumed {out}: {', '.join(skipped)} already done")
    for w in result.warnings:
        err.print(f"[yellow]warning:[/] {w}", markup=True, soft_wrap=True)
    _stdout_console().print(summary_renderable(result.report, out, result.verdicts))
    if result.failed:
        err.print(f"[red]error:[/] {out}: stage(s) failed: {', '.join(result.failed)} (outputs kept)")
        raise typer.Exit(EXIT_STAGE_FAILED)


@app.command()
@user_errors
def info(
    log: Annotated[Path, typer.Argument(help="a flight log (MCAP, rosbag2 directory or ROS 1 .bag)")],
    image_topic: ImageTopicOpt = None,
    pose_topic: PoseTopicOpt = None,
) -> None:
    """Topics, counts, agents, time range and what `recon run` would pick, from the log's index only."""
    from recon.config import load_recon_config
    from recon.ingest import describe_log

    cfg = load_recon_config(None, _overrides(image_topic, pose_topic, None))
    d = describe_log(log, cfg.ingest)
    ix = d.index
    con = _stdout_console()
    site_md = ix.metadata.get(lc.METADATA_SITE, {})
    start_ns = lc.parse_utc_ns(site_md["start_time_utc"]) if site_md.get("start_time_utc") else ix.start_ns
    how = (
        "index" if ix.indexed else ("scan of a truncated file" if ix.truncated else "scan (no usable index)")
    )
    con.print(
        f"[bold]{log}[/]  {ix.size_bytes / 1e6:.1f} MB, read from the {how}; {ix.library or 'unknown writer'}"
    )
    if not ix.indexed:
        con.print(f"[yellow]warning:[/] {log}: {ix.problem}")
    if ix.truncated and ix.estimated_total:
        n, est = ix.message_count, ix.estimated_total
        con.print(f"[yellow]warning:[/] {log}: {n} of ~{est} messages readable; log is truncated")
    con.print(
        f"{ix.message_count} messages, t {(ix.start_ns - start_ns) * 1e-9:.2f} – "
        f"{(ix.end_ns - start_ns) * 1e-9:.2f} s "
        f"({ix.duration_s:.1f} s)"
        + (f", mission {site_md.get('mission')!r}" if site_md.get("mission") else "")
    )
    gt = ix.metadata.get(lc.METADATA_GROUND_TRUTH, {}).get("ground_truth") == "true"
    con.print(f"ground truth: {'yes (simulated log)' if gt else 'no'}; attachments: "
              + (", ".join(a.name for a in ix.attachments) or "none"))  # fmt: skip
    used: dict[str, str] = {}
    for s in d.sources:
        used[s.image_topic] = f"images of {s.agent}"
        if s.calibration_topic:
            used.setdefault(s.calibration_topic, f"calibration of {s.agent}")
        if s.pose_topic:
            used.setdefault(s.pose_topic, f"pose prior of {s.agent}")
        if s.truth_topic:
            used.setdefault(s.truth_topic, f"truth of {s.agent} (scoring)")
        if s.imu_topic and s.range_topic:
            used.setdefault(s.imu_topic, f"smoother of {s.agent}")
            used.setdefault(s.range_topic, f"smoother of {s.agent}")
    for t in d.static_topics:
        used.setdefault(t, "body→camera extrinsics")
    table = Table(title="topics", title_justify="left")
    for col in ("topic", "schema", "encoding", "messages", "~Hz", "used as"):
        table.add_column(col, justify="right" if col in ("messages", "~Hz") else "left")
    for c in sorted(ix.channels.values(), key=lambda c: c.topic):
        # The index bounds each channel by its chunks' time ranges, so the rate is a lower bound.
        span = (c.end_ns - c.start_ns) * 1e-9
        rate = f"{(c.count - 1) / span:.1f}" if c.count > 2 and span > 0 else "–"
        table.add_row(c.topic, c.schema_name, c.message_encoding, str(c.count), rate, used.get(c.topic, ""))
    con.print(table)
    if d.problem:
        con.print(f"[yellow]warning:[/] {d.problem}")
        return
    agents = Table(title="what `recon run` would use", title_justify="left")
    for col in ("agent", "images", "frames", "calibration", "pose prior", "smoother (IMU + UWB)", "truth"):
        agents.add_column(col)
    for s in d.sources:
        smoother = f"{s.imu_topic} + {s.range_topic}" if s.imu_topic and s.range_topic else "none"
        agents.add_row(
            s.agent, s.image_topic, str(s.n_images), s.calibration_topic or "none: self-calibration",
            f"{s.pose_topic} ({s.pose_schema})" if s.pose_topic else "none: model not metric",
            smoother if s.pose_topic else "", s.truth_topic or "",
        )  # fmt: skip
    con.print(agents)
    for agent, sem in d.pose_semantics.items():
        check = "" if sem.describes == "camera" else "; SfM checks the mount against the images"
        con.print(f"{agent}: {sem.describe()}{check}")


@app.command("eval")
@user_errors
def eval_(
    run_dir: Annotated[Path, typer.Argument(help="run directory of a simulated log (it has the truth)")],
    config: Annotated[
        Path | None, typer.Option("--config", help="evaluation TOML (recon.evaluate.EvalConfig fields)")
    ] = None,
) -> None:
    """Score the dense cloud and mesh against the true surface: accuracy, completeness, F@2/5/10 cm,
    overall and per height band (writes DIR/dense/eval.json)."""
    from aerial_common.config import load_config
    from aerial_common.errors import InputFileError
    from aerial_common.run.layout import RunLayout
    from recon.evaluate import EvalConfig, evaluate_run, format_eval

    cfg = load_config(config, EvalConfig) if config is not None else EvalConfig()
    layout = RunLayout(run_dir)
    layout.read_manifest()
    if layout.read_stage_report("dense") is None:
        missing = layout.stage_report("dense")
        raise InputFileError(f"{missing}: missing; run `recon run` through the dense stage first")
    result = evaluate_run(layout, cfg)
    if result is None:
        raise InputFileError(
            f"{layout.truth_json}: missing: the log had no ground truth (only simulated logs can be scored)"
        )
    for w in result.get("warnings", []):
        _stderr_console().print(f"[yellow]warning:[/] {w}", markup=True, soft_wrap=True)
    _stdout_console().print(format_eval(result), markup=False)
    _stdout_console().print(f"wrote {layout.eval_json}")


def main() -> None:  # pragma: no cover - console entry point
    app()


if __name__ == "__main__":  # pragma: no cover
    main()
