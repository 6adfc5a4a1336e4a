"""`recon run` as a chain of stages over a run directory: ingest -> keyframes -> enhance -> sfm -> dense ->
report.

Each stage is a function from artifacts on disk (through RunLayout) to artifacts on disk, returning its
report; the runner writes that report last, with a resume key (a hash of the stage's configuration and of
the key of the stage before it, the first one also of the input logs' fingerprints). A rerun skips every
stage whose report carries the current key; `from_stage` redoes that stage and all after it; a stage that
runs first invalidates itself and every later stage, so a job killed at any point resumes where it was
without mixing old and new artifacts. After each stage the run's frames table (frames.json / frames.csv)
is republished, so whatever was computed stays usable.

    from recon.config import load_recon_config
    from recon.pipeline import run
    result = run([Path("mission.mcap")], Path("runs/tower"), load_recon_config("configs/recon.toml"))

Each stage's report carries its verdict (recon.verdicts: `ok`, `degraded: …`, `failed: …`), judged from the
report with the configured thresholds; resumed stages are re-judged, so changed thresholds apply without a
rerun. A failed stage does not stop the chain: the later stages make what they can, and
`RunResult.failed` tells the caller.

A full disk (ENOSPC, or SQLite's "database or disk is full" from COLMAP) becomes an OutOfSpaceError naming
the stage, the path and the free space; what finished is kept and a rerun resumes.

Warnings that name a path inside the run directory are stored relative to it (`{run}/sfm: …` in the
reports) and rendered with the directory's current path, so a copied or moved run reports its own path.

Library code only: errors are UserError / InputFileError (the CLI turns them into messages), warnings are
collected per stage (`RunResult.warnings`), progress goes to an optional `Progress`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import errno
import hashlib
import json
import shutil
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import cv2
import numpy as np

from aerial_common.config import to_dict
from aerial_common.errors import InputFileError, OutOfSpaceError, UserError
from aerial_common.run.frames import FrameRecord, read_frames_json, write_frames_json
from aerial_common.run.layout import STAGES, InputLog, RunLayout
from recon import ingest as ingest_mod
from recon import mount, sources
from recon.config import ReconConfig
from recon.dense import planned_steps, run_dense
from recon.enhance import enhance_frames
from recon.keyframes import select_keyframes
from recon.report import build_report, prior_kind
from recon.sfm import run_sfm
from recon.verdicts import Verdict, judge
from recon.worksize import needs_resize

STAGE_VERSION = 1  # bump to invalidate every stage of existing runs when stage semantics change


class Progress(Protocol):
    """Where stages report progress (the CLI draws rich progress bars)."""

    def begin(self, stage: str, description: str, total: int | None) -> None: ...

    def advance(self, n: int = 1) -> None: ...

    def end(self) -> None: ...

    def finish(self, stage: str, verdict: Verdict, seconds: float) -> None:
        """The stage's outputs and report are in place (called after `end`, once per stage that ran)."""
        ...


class NullProgress:
    def begin(self, stage: str, description: str, total: int | None) -> None:
        pass

    def advance(self, n: int = 1) -> None:
        pass

    def end(self) -> None:
        pass

    def finish(self, stage: str, verdict: Verdict, seconds: float) -> None:
        pass


RUN_TOKEN = "{run}"  # stands for the run directory in stored warnings


def _store_paths(text: str, root: Path) -> str:
    """`text` with the run directory written as RUN_TOKEN (see the module docstring)."""
    r = str(root)
    return text.replace(r + "/", RUN_TOKEN + "/").replace(r + ":", RUN_TOKEN + ":")


def render_paths(text: str, root: Path) -> str:
    """A stored warning with the run directory's current path."""
    return text.replace(RUN_TOKEN, str(root))


@dataclass(frozen=True)
class StageResult:
    name: str
    ran: bool  # False: skipped, its report was current
    report: dict[str, Any]
    root: Path = Path(".")

    @property
    def warnings(self) -> list[str]:
        return [render_paths(w, self.root) for w in self.report.get("warnings", [])]

    @property
    def verdict(self) -> Verdict:
        return Verdict.from_dict(self.report.get("verdict")) or Verdict("ok")


@dataclass(frozen=True)
class RunResult:
    layout: RunLayout
    resumed: bool  # the directory already held a run of these logs
    stages: list[StageResult]
    inputs: list[InputLog] = field(default_factory=list)

    @property
    def warnings(self) -> list[str]:
        return [w for s in self.stages if s.name != "report" for w in s.warnings]

    @property
    def report(self) -> dict[str, Any]:
        return self.stages[-1].report if self.stages and self.stages[-1].name == "report" else {}

    @property
    def verdicts(self) -> dict[str, Verdict]:
        return {s.name: s.verdict for s in self.stages}

    @property
    def failed(self) -> list[str]:
        """The stages whose verdict is `failed`."""
        return [s.name for s in self.stages if s.verdict.level == "failed"]


@dataclass
class _Context:
    layout: RunLayout
    cfg: ReconConfig
    logs: list[Path]
    progress: Progress
    warnings: list[str] = field(default_factory=list)
    redo: bool = False  # the stage runs because of --from (at or after it): nothing of it is resumed

    def stage_report(self, stage: str) -> dict[str, Any]:
        rep = self.layout.read_stage_report(stage)
        if rep is None:
            raise InputFileError(f"{self.layout.stage_report(stage)}: missing; rerun with --from {stage}")
        return rep


# --------------------------------------------------------------------------- the stages


def stage_ingest(ctx: _Context) -> dict[str, Any]:
    """Logs -> images/, ingest/frames.json (+ site, structure, truth)."""
    ctx.progress.begin("ingest", "reading logs", sources.planned_images(ctx.logs, ctx.cfg.ingest))
    try:
        out = ingest_mod.ingest(ctx.logs, ctx.layout, ctx.cfg.ingest, ctx.progress.advance)
    finally:
        ctx.progress.end()
    ctx.warnings.extend(out.warnings)
    ctx.layout.publish_frames(out.frames)
    return out.report


def _decode_grey(layout: RunLayout) -> Callable[[FrameRecord], np.ndarray]:
    def decode(frame: FrameRecord) -> np.ndarray:
        path = layout.image(frame)
        img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise InputFileError(f"{path}: missing or unreadable; rerun with --from ingest")
        return img

    return decode


def stage_keyframes(ctx: _Context) -> dict[str, Any]:
    """ingest/frames.json -> keyframes/frames.json (status keyframe / not_keyframe / rejected_blur)."""
    frames = read_frames_json(ctx.layout.ingest_frames)
    has_priors = bool(ctx.stage_report("ingest").get("has_priors"))
    photos = ctx.stage_report("ingest").get("input") == "photos"
    decode = _decode_grey(ctx.layout)
    ctx.progress.begin("keyframes", "selecting keyframes", None)
    try:
        if photos:  # every photo of a folder was taken on purpose: all go to SfM
            out, summary = _stride_keyframes(frames, 1)
        elif has_priors:

            def counted(frame: FrameRecord) -> np.ndarray:
                ctx.progress.advance(1)
                return decode(frame)

            sel = select_keyframes(frames, counted, ctx.cfg.keyframes)
            out, summary = sel.frames, sel.summary()
        else:
            # Without poses there is nothing to select by: every n-th frame of each agent goes to SfM.
            out, summary = _stride_keyframes(frames, ctx.cfg.keyframe_stride_without_poses)
    finally:
        ctx.progress.end()
    write_frames_json(ctx.layout.keyframes_frames, out)
    ctx.layout.publish_frames(out)
    per_agent: dict[str, int] = {}
    for f in out:
        per_agent[f.agent] = per_agent.get(f.agent, 0) + (f.status == "keyframe")
    return {**summary, "keyframes_per_agent": per_agent, "by_pose": has_priors}


def _stride_keyframes(frames: Sequence[FrameRecord], stride: int) -> tuple[list[FrameRecord], dict[str, int]]:
    seen: dict[str, int] = {}
    out = []
    for f in sorted(frames, key=lambda f: (f.agent, f.t_s)):
        k = seen.get(f.agent, 0)
        seen[f.agent] = k + 1
        out.append(f.replace(status="keyframe" if k % stride == 0 else "not_keyframe"))
    by_id = {f.frame_id: f for f in out}
    out = [by_id[f.frame_id] for f in frames]
    n = sum(f.status == "keyframe" for f in out)
    return out, {
        "frames": len(out),
        "candidates": n,
        "keyframes": n,
        "replaced": 0,
        "kept_suspect": 0,
        "decoded": 0,
    }


def _keyframes(layout: RunLayout) -> tuple[list[FrameRecord], list[FrameRecord]]:
    frames = read_frames_json(layout.keyframes_frames)
    return frames, [f for f in frames if f.status == "keyframe"]


def stage_enhance(ctx: _Context) -> dict[str, Any]:
    """Keyframe images -> enhance/images/ (CLAHE copies at SfM's working size), resumable image by image.
    Without CLAHE, plain copies at the working size when a keyframe is larger, else SfM reads images/."""
    _, keyframes = _keyframes(ctx.layout)
    cfg = ctx.cfg.enhance
    max_side = ctx.cfg.sfm.max_image_size_px
    if not cfg.enabled and not any(needs_resize(f.width, f.height, max_side) for f in keyframes):
        shutil.rmtree(ctx.layout.enhanced_dir, ignore_errors=True)
        return {"enabled": False, "written": 0, "skipped": 0, "sfm_images": "images"}
    written = skipped = 0
    batch = max(8, 4 * cfg.num_threads)
    what = "CLAHE on keyframes" if cfg.enabled else "keyframes at the working size"
    ctx.progress.begin("enhance", what, len(keyframes))
    try:
        for i in range(0, len(keyframes), batch):
            part = keyframes[i : i + batch]
            rep = enhance_frames(
                part, ctx.layout.images_dir, ctx.layout.enhanced_dir, cfg, max_side, clahe=cfg.enabled
            )
            written += len(rep.written)
            skipped += len(rep.skipped)
            ctx.progress.advance(len(part))
    finally:
        ctx.progress.end()
    return {
        "enabled": cfg.enabled,
        "written": written,
        "skipped": skipped,
        "keyframes": len(keyframes),
        "max_image_size_px": max_side,
        "sfm_images": str(ctx.layout.enhanced_dir.relative_to(ctx.layout.root)),
    }


def stage_sfm(ctx: _Context) -> dict[str, Any]:
    """Keyframes (enhanced or original images) -> sfm/model, sfm/points.ply, sfm/frames.json, frames table."""
    layout = ctx.layout
    frames, keyframes = _keyframes(layout)
    has_priors = bool(ctx.stage_report("ingest").get("has_priors"))
    cfg = ctx.cfg.sfm
    if not has_priors:
        cfg = dataclasses.replace(cfg, use_prior_position=False, align_without_priors=False)
    ingest_rep = ctx.stage_report("ingest")
    if ingest_rep.get("positions_only") and cfg.mapper == "prior_poses":
        # GPS / GNSS priors without a verified attitude: register from the images, positions as priors.
        cfg = dataclasses.replace(cfg, mapper="incremental")
    if ingest_rep.get("input") == "photos":
        cfg = dataclasses.replace(cfg, refine_intrinsics=True)  # EXIF focal lengths are nominal
    image_dir = layout.root / ctx.stage_report("enhance").get("sfm_images", "images")
    # A rerun that reconstructs nothing must not leave the previous model looking current.
    shutil.rmtree(layout.model_dir, ignore_errors=True)
    layout.points_ply.unlink(missing_ok=True)
    kind = prior_kind(ingest_rep)
    keeps = f"every frame keeps its {kind}" if has_priors else "no frame gets a pose"
    if len(keyframes) < 2:
        ctx.warnings.append(f"{layout.root}: {len(keyframes)} keyframe(s): too few for SfM; {keeps}")
        result_frames = [f.replace(status="unregistered") for f in keyframes]
        stats: dict[str, Any] = {"registered": 0, "metric": False, "georegistration": "none", "points": 0}
    else:
        ctx.progress.begin("sfm", f"SfM on {len(keyframes)} keyframes (COLMAP log: logs/colmap.log)", None)
        try:
            res = run_sfm(keyframes, image_dir, layout.sfm_dir, cfg, layout.colmap_log)
        finally:
            ctx.progress.end()
        result_frames, stats = res.frames, dict(res.stats)
        ctx.warnings.extend(f"{layout.root}: {w}" for w in stats.get("warnings", []))
    by_id = {f.frame_id: f for f in result_frames}
    merged = [by_id.get(f.frame_id, f) for f in frames]
    # Frames SfM did not see get the rotation priors SfM re-derived for their camera, too.
    merged = mount.rederive_priors(merged, stats.get("rotation_priors", {}), set(by_id))
    write_frames_json(layout.sfm_frames, merged)
    layout.publish_frames(merged)
    n_reg = sum(f.status == "registered" for f in result_frames)
    n_unreg = len(result_frames) - n_reg
    if len(keyframes) >= 2 and n_reg == 0:
        ctx.warnings.append(f"{layout.root}: SfM reconstructed nothing; {keeps}")
    elif n_unreg:
        ctx.warnings.append(
            f"{layout.root}: {n_unreg} of {len(result_frames)} keyframes not registered by SfM "
            "(e.g. too little texture); "
            + (f"they keep their {kind}s" if has_priors else "they have no pose")
        )
    if n_reg and has_priors and not stats.get("metric", False):
        ctx.warnings.append(f"{layout.root}: the model could not be put in the site frame (not metric)")
    keep = (
        "frames", "registered", "unregistered", "rejected_prior_disagreement", "georegistration", "metric",
        "keypoints", "points",
        "mean_reprojection_error_px", "mean_track_length", "refined_minus_prior", "timings_s", "pairing",
        "models", "cameras", "rotation_priors", "mapper",
    )  # fmt: skip
    return {
        **{k: stats[k] for k in keep if k in stats},
        "has_priors": has_priors,
        "image_dir": str(image_dir.relative_to(layout.root)),
        "model_dir": str(layout.model_dir.relative_to(layout.root)) if layout.model_dir.is_dir() else None,
        "points_ply": str(layout.points_ply.relative_to(layout.root))
        if layout.points_ply.is_file()
        else None,
    }


def stage_dense(ctx: _Context) -> dict[str, Any]:
    """sfm/model + registered frames -> dense/workspace (depth and normal maps), fused.ply, mesh.ply and
    mesh_web.glb.

    Never fails the run on a weak model: too few views, an empty fusion or an empty mesh are warnings, and the
    sparse results stay as they are."""
    frames = read_frames_json(ctx.layout.sfm_frames)
    ctx.progress.begin("dense", "depth maps, fusion, mesh", planned_steps(frames))
    try:
        report, warnings = run_dense(ctx.layout, frames, ctx.cfg.dense, ctx.progress.advance, fresh=ctx.redo)
    finally:
        ctx.progress.end()
    ctx.warnings.extend(warnings)
    return report


def stage_report(ctx: _Context) -> dict[str, Any]:
    """Everything above -> report/report.json, summary.txt, centres.png, errors.png."""
    frames = read_frames_json(ctx.layout.sfm_frames)
    reports = {s: ctx.stage_report(s) for s in STAGES if s != "report"}
    return build_report(ctx.layout, frames, reports, ctx.cfg.report, ctx.cfg.checks)


_CHAIN: tuple[tuple[str, Callable[[_Context], dict[str, Any]], Callable[[ReconConfig], Any]], ...] = (
    ("ingest", stage_ingest, lambda c: c.ingest),
    ("keyframes", stage_keyframes, lambda c: (c.keyframes, c.keyframe_stride_without_poses)),
    ("enhance", stage_enhance, lambda c: (c.enhance, c.sfm.max_image_size_px)),
    ("sfm", stage_sfm, lambda c: (c.sfm, c.enhance.enabled)),
    ("dense", stage_dense, lambda c: c.dense),
    ("report", stage_report, lambda c: (c.report, c.checks)),
)
assert tuple(name for name, _, _ in _CHAIN) == STAGES


def _key(stage: str, section: Any, upstream: str) -> str:
    doc = {"stage": stage, "version": STAGE_VERSION, "config": to_dict(section), "upstream": upstream}
    return hashlib.sha256(json.dumps(doc, sort_keys=True, default=str).encode()).hexdigest()[:32]


# --------------------------------------------------------------------------- the runner


def run(
    logs: Sequence[Path],
    out_dir: Path,
    cfg: ReconConfig,
    *,
    from_stage: str | None = None,
    force: bool = False,
    progress: Progress | None = None,
) -> RunResult:
    """Run (or resume) the whole chain for `logs` in `out_dir`; see the module docstring."""
    if from_stage is not None and from_stage not in STAGES:
        raise UserError(f"--from {from_stage}: unknown stage (stages: {', '.join(STAGES)})")
    logs = [Path(p) for p in logs]
    inputs = ingest_mod.check_inputs(logs, cfg.ingest)  # before anything is written
    layout = RunLayout(Path(out_dir))
    with _space_checked("setup", layout, layout.root):
        resumed = layout.claim(inputs, force)
        layout.write_json(layout.config, {"config": to_dict(cfg), "logs": [i.to_dict() for i in inputs]})
    progress = progress or NullProgress()
    ctx = _Context(layout, cfg, logs, progress)
    first_forced = STAGES.index(from_stage) if from_stage is not None else len(STAGES)
    key = hashlib.sha256(json.dumps(sorted(i.fingerprint for i in inputs)).encode()).hexdigest()[:32]
    results = []
    for i, (name, fn, section) in enumerate(_CHAIN):
        key = _key(name, section(cfg), key)
        if i < first_forced and layout.stage_done(name, key):
            report = layout.read_stage_report(name) or {}
            verdict = judge(name, report, cfg.checks).to_dict()
            if report.get("verdict") != verdict:  # thresholds changed since: re-judged, not rerun
                report["verdict"] = verdict
                with _space_checked(name, layout, layout.stage_dir(name)):
                    layout.write_stage_report(name, report)
            results.append(StageResult(name, False, report, layout.root))
            continue
        for later in STAGES[i:]:
            layout.invalidate(later)
        ctx.warnings = []
        ctx.redo = i >= first_forced
        t0 = time.perf_counter()
        with _space_checked(name, layout, layout.stage_dir(name)):
            body = fn(ctx)
            warnings = list(ctx.warnings) if name != "report" else body.get("warnings", [])
            report = {
                "stage": name,
                "status": "done",
                "key": key,
                "seconds": time.perf_counter() - t0,
                **body,
                "warnings": [_store_paths(w, layout.root) for w in warnings],
            }
            verdict = judge(name, report, cfg.checks)
            report["verdict"] = verdict.to_dict()
            layout.write_stage_report(name, report)
        results.append(StageResult(name, True, layout.read_stage_report(name) or report, layout.root))
        progress.finish(name, verdict, float(report["seconds"]))
    return RunResult(layout, resumed, results, inputs)


# --------------------------------------------------------------------------- a full disk


def _no_space(exc: BaseException) -> tuple[bool, str | None]:
    """(whether `exc` or an exception it was raised from is an out-of-space error, the file it names)."""
    seen: set[int] = set()
    e: BaseException | None = exc
    while e is not None and id(e) not in seen:
        seen.add(id(e))
        if isinstance(e, OSError) and e.errno in (errno.ENOSPC, errno.EDQUOT):
            return True, None if e.filename is None else str(e.filename)
        text = str(e)
        if isinstance(e, RuntimeError) and ("database or disk is full" in text or "No space left" in text):
            return True, None
        e = e.__cause__ or e.__context__
    return False, None


def _megabytes(n: float) -> str:
    return f"{n / 1e6:.1f} MB"


def _tree_bytes(path: Path) -> int:
    """Bytes of the files under `path` (files that vanish meanwhile count 0)."""
    total = 0
    for p in [path, *path.rglob("*")] if path.is_dir() else [path]:
        with contextlib.suppress(OSError):
            total += p.stat().st_size if p.is_file() else 0
    return total


@contextlib.contextmanager
def _space_checked(stage: str, layout: RunLayout, where: Path) -> Iterator[None]:
    """Turn an out-of-space error inside the block into one OutOfSpaceError line: the stage, the file
    (or `where`, the directory the stage writes, when the error names none: a write into an open file,
    COLMAP's database), the free space there and what the stage had written so far."""
    try:
        yield
    except (OSError, RuntimeError) as exc:
        full, filename = _no_space(exc)
        if not full:
            raise
        if filename is None and "database or disk is full" in str(exc):
            filename = str(layout.database)
        path = Path(filename) if filename else where
        probe = next((p for p in (path, *path.parents) if p.exists()), Path("/"))
        free = shutil.disk_usage(probe).free
        raise OutOfSpaceError(
            f"{path}: no space left on the device during the {stage} stage ({_megabytes(free)} free there; "
            f"the stage had written {_megabytes(_tree_bytes(where))} in {where}); free some space and rerun: "
            "the finished stages are kept"
        ) from None
