"""The configuration of `recon run`: one frozen schema composing each stage's own schema.

Values live in configs/recon.toml (which states every default); `load_recon_config(None)` gives the same
defaults without a file. Loading is strict (aerial_common.config): an unknown key or an out-of-range value
is a ConfigError naming the file and the key. The resolved configuration is written into every run
directory (config.resolved.json), and each stage's part of it goes into that stage's resume key, so a
changed setting reruns exactly the stages it affects.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from aerial_common.config import from_dict, load_config, spec
from recon.dense import DenseConfig
from recon.enhance import EnhanceConfig
from recon.ingest import IngestConfig
from recon.keyframes import KeyframeConfig
from recon.report import ReportConfig
from recon.sfm import SfmConfig
from recon.verdicts import ChecksConfig


@dataclass(frozen=True)
class ReconConfig:
    ingest: IngestConfig = spec(default_factory=IngestConfig, doc="recon.ingest: topics, time offset")
    keyframes: KeyframeConfig = spec(default_factory=KeyframeConfig, doc="recon.keyframes: selection")
    keyframe_stride_without_poses: int = spec(
        1, lo=1, hi=1000, doc="logs without poses: every n-th frame of each agent is a keyframe"
    )
    enhance: EnhanceConfig = spec(default_factory=EnhanceConfig, doc="recon.enhance: CLAHE")
    sfm: SfmConfig = spec(default_factory=SfmConfig, doc="recon.sfm: COLMAP with pose priors")
    dense: DenseConfig = spec(default_factory=DenseConfig, doc="recon.dense: depth maps, fusion, mesh")
    report: ReportConfig = spec(default_factory=ReportConfig, doc="recon.report: summary and plots")
    checks: ChecksConfig = spec(default_factory=ChecksConfig, doc="recon.verdicts: each stage's verdict")


def load_recon_config(path: str | Path | None = None, overrides: dict[str, Any] | None = None) -> ReconConfig:
    """The configuration in `path` (TOML; may `extends` another), or the defaults when None; `overrides`
    (a nested dict, e.g. from command-line options) wins over both."""
    if path is not None:
        return load_config(path, ReconConfig, overrides)
    return from_dict(overrides or {}, ReconConfig, source="command line")
