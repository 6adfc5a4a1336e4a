"""The viewer as its panels see it: its configuration, and what a panel calls on the viewer (`Viewer`,
review.app.ReviewApp) and on its browser tab (`Tab`, review.app.Session).

The app builds the panels, so the panels name the app's parts through these protocols instead of importing
review.app; the app satisfies them structurally (nothing subclasses them).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
import viser

from aerial_common.config import spec
from review.records import DefectRecord, Observation
from review.rundata import RunData
from review.scene import SceneConfig, StaticScene
from review.store import DefectStore
from review.surface import Surface


@dataclass(frozen=True)
class ReviewConfig:
    scene: SceneConfig = spec(default_factory=SceneConfig)
    poll_s: float = spec(1.0, lo=0.05, hi=60.0, doc="how often the store's revision is polled, seconds")
    panel_image_px: int | None = spec(None, lo=64, hi=20_000, doc="frame image in the panel; None: full size")
    selected_frustum_px: int = spec(480, lo=32, hi=4096, doc="image on the highlighted frustum, pixels")
    max_view_angle_deg: float = spec(75.0, lo=5.0, hi=89.0, doc="observations: largest view-normal angle")
    crop_px: int = spec(160, lo=32, hi=1024, doc="best-view crop size, pixels")


class Viewer(Protocol):
    """The server-wide part: the loaded run, the scene, the pick surface and the defect store."""

    @property
    def config(self) -> ReviewConfig: ...
    @property
    def data(self) -> RunData: ...
    @property
    def server(self) -> viser.ViserServer: ...
    @property
    def static(self) -> StaticScene: ...
    @property
    def surface(self) -> Surface: ...
    @property
    def store(self) -> DefectStore: ...

    def refresh_defects(self) -> list[DefectRecord]: ...
    def observations(self, rec: DefectRecord) -> tuple[list[Observation], Observation | None]: ...
    def crop(self, obs: Observation) -> np.ndarray: ...


class FrameSelector(Protocol):
    def select(self, frame_id: str) -> None: ...


class Tab(Protocol):
    """One browser tab: where notifications and downloads go, and its Frames panel."""

    @property
    def app(self) -> Viewer: ...
    @property
    def name(self) -> str: ...
    @property
    def inspector(self) -> str: ...
    @property
    def frames(self) -> FrameSelector: ...

    def notify(self, title: str, body: str, error: bool = False) -> None: ...
    def send_file(self, name: str, data: bytes) -> None: ...
