"""Each stage judges its own output: `ok`, `degraded: <why>` or `failed: <why>`.

    verdict = judge("sfm", sfm_report, ChecksConfig())
    verdict.level, verdict.reasons, str(verdict)   # "degraded", [...], "degraded: 150 of 240 keyframes ..."

A verdict is a pure function of the stage's report (the figures the stage wrote) and the thresholds
below, so the runner re-judges resumed stages with the current thresholds without rerunning them.

- `failed`: the stage's output is not usable as what it claims to be (no model, fewer than 2 registered
  views, a non-finite or impossible reprojection error, no depth map, no fused point). The run goes on
  (later stages make what they can from it) and `recon run` exits non-zero.
- `degraded`: usable, but worse than a user of COLMAP would accept without a look (a few pixels of mean
  reprojection error, a fifth of the keyframes unregistered, refined poses far from the priors, depth
  maps for few of the views, a tiny mesh). `recon run` exits 0 and says so.

The thresholds are COLMAP users' rules of thumb, not fitted to any log: COLMAP's mapper drops
observations above 4 px (`filter_max_reproj_error`), a good model has a mean error below ~1 px, so a
mean above 2 px is degraded and one above 4 px cannot come from COLMAP's filtered tracks (failed).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal

from aerial_common.config import spec

Level = Literal["ok", "degraded", "failed"]
LEVELS: tuple[Level, ...] = ("ok", "degraded", "failed")


@dataclass(frozen=True)
class Verdict:
    level: Level
    reasons: tuple[str, ...] = ()

    def __str__(self) -> str:
        return self.level if not self.reasons else f"{self.level}: {'; '.join(self.reasons)}"

    def to_dict(self) -> dict[str, Any]:
        return {"level": self.level, "reasons": list(self.reasons)}

    @staticmethod
    def from_dict(d: Any) -> Verdict | None:
        if not isinstance(d, Mapping) or d.get("level") not in LEVELS:
            return None
        return Verdict(d["level"], tuple(str(r) for r in d.get("reasons", [])))


OK = Verdict("ok")
# The mark and the colour of each level where a verdict is printed (the ✓ only ever for ok).
VERDICT_MARKS: dict[str, tuple[str, str]] = {
    "ok": ("✓", "green"),
    "degraded": ("!", "yellow"),
    "failed": ("✗", "red"),
}


@dataclass(frozen=True)
class IngestChecks:
    max_undecodable_fraction: float = spec(
        0.05, lo=0.0, hi=1.0, doc="degraded: more of the logged images than this undecodable"
    )
    max_no_pose_fraction: float = spec(
        0.1, lo=0.0, hi=1.0, doc="degraded: more of the decoded images than this left out for lack of a pose"
    )


@dataclass(frozen=True)
class KeyframeChecks:
    max_suspect_fraction: float = spec(
        0.2,
        lo=0.0,
        hi=1.0,
        doc="degraded: more of the keyframe candidates than this kept although blurred or low-texture "
        "(no sharper neighbour)",
    )


@dataclass(frozen=True)
class SfmChecks:
    degraded_registered_fraction: float = spec(
        0.8, lo=0.0, hi=1.0, doc="degraded: fewer of the keyframes than this registered"
    )
    failed_registered_fraction: float = spec(
        0.2, lo=0.0, hi=1.0, doc="failed: fewer than this registered (or fewer than 2 frames, or no model)"
    )
    degraded_reprojection_error_px: float = spec(
        2.0, lo=0.01, hi=1000.0, doc="degraded: mean reprojection error above this (a good model: < ~1 px)"
    )
    failed_reprojection_error_px: float = spec(
        4.0,
        lo=0.01,
        hi=1e6,
        doc="failed: above this (or not finite): COLMAP's filters keep observations within 4 px",
    )
    max_rejected_fraction: float = spec(
        0.05, lo=0.0, hi=1.0, doc="degraded: more registered frames than this rejected by the prior gate"
    )
    max_median_rotation_change_deg: float = spec(
        10.0, lo=0.0, hi=180.0, doc="degraded: median refined-vs-prior rotation above this (wrong mount?)"
    )

    def validate(self) -> None:
        if self.failed_registered_fraction > self.degraded_registered_fraction:
            raise ValueError("failed_registered_fraction must not exceed degraded_registered_fraction")
        if self.failed_reprojection_error_px < self.degraded_reprojection_error_px:
            raise ValueError("failed_reprojection_error_px must not be below degraded_reprojection_error_px")


@dataclass(frozen=True)
class DenseChecks:
    min_depth_map_fraction: float = spec(
        0.9, lo=0.0, hi=1.0, doc="degraded: depth maps for fewer of the registered views than this"
    )
    min_mesh_faces: int = spec(1000, lo=0, hi=10**9, doc="degraded: a mesh with fewer faces than this")


@dataclass(frozen=True)
class ChecksConfig:
    ingest: IngestChecks = spec(default_factory=IngestChecks, doc="frames lost reading the logs")
    keyframes: KeyframeChecks = spec(default_factory=KeyframeChecks, doc="blurred or blank keyframes")
    sfm: SfmChecks = spec(default_factory=SfmChecks, doc="registration, residuals, poses vs priors")
    dense: DenseChecks = spec(default_factory=DenseChecks, doc="depth-map coverage, mesh size")


def _num(x: Any) -> float | None:
    """A finite float, or None (missing, null, NaN, inf, not a number)."""
    if isinstance(x, bool) or not isinstance(x, int | float):
        return None
    return float(x) if math.isfinite(x) else None


def _of(n: float, total: float) -> str:
    return f"{n:g} of {total:g}" + (f" ({100.0 * n / total:.0f} %)" if total else "")


def _verdict(failed: list[str], degraded: list[str]) -> Verdict:
    if failed:
        return Verdict("failed", tuple(failed + degraded))
    if degraded:
        return Verdict("degraded", tuple(degraded))
    return OK


def judge_ingest(rep: Mapping[str, Any], c: IngestChecks) -> Verdict:
    failed: list[str] = []
    degraded: list[str] = []
    agents = [a for a in rep.get("agents", []) if isinstance(a, Mapping)]
    if not rep.get("frames"):
        failed.append("no usable frames")
    read = sum(int(a.get("images_read", 0) or 0) for a in agents)
    bad = sum(int(a.get("undecodable", 0) or 0) for a in agents)
    if read and bad / read > c.max_undecodable_fraction:
        degraded.append(f"{_of(bad, read)} images undecodable")
    decoded = read - bad
    no_pose = sum(int(a.get("no_pose", 0) or 0) for a in agents)
    if decoded and no_pose / decoded > c.max_no_pose_fraction:
        degraded.append(f"{_of(no_pose, decoded)} frames left out without a pose")
    if rep.get("has_priors"):
        empty = [str(a.get("agent")) for a in agents if not a.get("frames")]
        if empty:
            degraded.append(f"no frames from agent(s) {', '.join(empty)} (no pose topic)")
    return _verdict(failed, degraded)


def judge_keyframes(rep: Mapping[str, Any], c: KeyframeChecks) -> Verdict:
    n = int(rep.get("keyframes", 0) or 0)
    if n < 2:
        return Verdict("failed", (f"{n} keyframe(s): SfM needs at least 2",))
    candidates = int(rep.get("candidates", 0) or 0)
    # The selection keeps a blurred candidate only when no sharper neighbour can replace it: "kept_suspect".
    suspect = int(rep.get("kept_suspect", 0) or 0)
    if candidates and suspect / candidates > c.max_suspect_fraction:
        return Verdict("degraded", (f"{_of(suspect, candidates)} keyframes blurred or without texture",))
    return OK


def judge_enhance(rep: Mapping[str, Any]) -> Verdict:
    if not rep.get("enabled", True):
        return OK
    done = int(rep.get("written", 0) or 0) + int(rep.get("skipped", 0) or 0)
    want = int(rep.get("keyframes", done) or 0)
    if done < want:
        return Verdict("failed", (f"{_of(done, want)} keyframes enhanced",))
    return OK


def judge_sfm(rep: Mapping[str, Any], c: SfmChecks) -> Verdict:
    failed: list[str] = []
    degraded: list[str] = []
    frames = int(rep.get("frames", 0) or 0)
    reg = int(rep.get("registered", 0) or 0)
    if not rep.get("model_dir") or reg < 2:
        failed.append(f"{reg} of {frames} keyframes registered: no usable model")
        return _verdict(failed, degraded)
    share = reg / frames if frames else 0.0
    if share < c.failed_registered_fraction:
        failed.append(f"{_of(reg, frames)} keyframes registered")
    elif share < c.degraded_registered_fraction:
        degraded.append(f"{_of(reg, frames)} keyframes registered")
    err = _num(rep.get("mean_reprojection_error_px"))
    if err is None:
        failed.append("mean reprojection error not a finite number")
    elif err > c.failed_reprojection_error_px:
        failed.append(f"mean reprojection error implausible (above {c.failed_reprojection_error_px:g} px)")
    elif err > c.degraded_reprojection_error_px:
        degraded.append(f"mean reprojection error {err:.2f} px > {c.degraded_reprojection_error_px:g} px")
    rejected = int(rep.get("rejected_prior_disagreement", 0) or 0)
    if rejected and rejected / (reg + rejected) > c.max_rejected_fraction:
        degraded.append(f"{_of(rejected, reg + rejected)} registrations rejected: far from their priors")
    rot = _num(((rep.get("refined_minus_prior") or {}).get("rotation_deg") or {}).get("median"))
    if rot is not None and rot > c.max_median_rotation_change_deg:
        degraded.append(
            f"refined rotations differ from the priors by {rot:.1f}° (median): wrong camera mount "
            "or convention?"
        )
    if rep.get("has_priors") and not rep.get("metric"):
        degraded.append("not in the site frame (the priors could not place the model)")
    return _verdict(failed, degraded)


def judge_dense(rep: Mapping[str, Any], c: DenseChecks) -> Verdict:
    if not rep.get("enabled", True):
        return OK
    views = int(rep.get("views", 0) or 0)
    if views < 2:
        return Verdict("failed", (f"{views} view(s) in the sparse model: no dense reconstruction",))
    maps = rep.get("depth_maps") or {}
    n_maps = int(maps.get("written", 0) or 0) + int(maps.get("resumed", 0) or 0)
    failed: list[str] = []
    degraded: list[str] = []
    if n_maps == 0:
        failed.append(f"no depth map for {views} views")
    elif n_maps / views < c.min_depth_map_fraction:
        degraded.append(f"depth maps for {_of(n_maps, views)} views")
    if n_maps and not rep.get("fused_points"):
        failed.append("fusion produced no point")
    elif n_maps:
        faces = int(rep.get("mesh_faces", 0) or 0)
        if faces == 0:
            degraded.append("no mesh (the fused cloud is the dense result)")
        elif faces < c.min_mesh_faces:
            degraded.append(f"mesh of {faces} faces (< {c.min_mesh_faces})")
    return _verdict(failed, degraded)


def judge(stage: str, report: Mapping[str, Any], cfg: ChecksConfig) -> Verdict:
    """The verdict on one stage's report (see the module docstring)."""
    if stage == "ingest":
        return judge_ingest(report, cfg.ingest)
    if stage == "keyframes":
        return judge_keyframes(report, cfg.keyframes)
    if stage == "enhance":
        return judge_enhance(report)
    if stage == "sfm":
        return judge_sfm(report, cfg.sfm)
    if stage == "dense":
        return judge_dense(report, cfg.dense)
    return OK
