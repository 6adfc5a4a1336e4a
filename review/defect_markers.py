"""The defects' 3-D markers on the shared scene: a sphere coloured by severity (1 green .. 5 red) with an
"#id" label, kept in step with the store (only changed records are redrawn).

Frames and units: records are in the site frame (metres); markers are drawn in scene coordinates
(site - SceneOrigin).
"""

from __future__ import annotations

import threading
from collections.abc import Sequence

import viser

from review.records import DefectRecord
from review.viewgeom import SceneOrigin, severity_rgb


class DefectMarkers:
    def __init__(self, server: viser.ViserServer, origin: SceneOrigin, radius_m: float = 0.15) -> None:
        self.server = server
        self.origin = origin
        self.radius_m = radius_m
        self._shown: dict[int, tuple[int, object, object]] = {}  # id -> (version, sphere, label)
        self._lock = threading.Lock()

    def sync(self, records: Sequence[DefectRecord]) -> None:
        with self._lock, self.server.atomic():
            want = {r.id: r for r in records}
            for did in list(self._shown):
                if did not in want or want[did].version != self._shown[did][0]:
                    _, sphere, label = self._shown.pop(did)
                    label.remove()  # type: ignore[attr-defined]
                    sphere.remove()  # type: ignore[attr-defined]
            for did, r in want.items():
                if did in self._shown:
                    continue
                pos = tuple(self.origin.to_scene(r.position_m))
                sphere = self.server.scene.add_icosphere(
                    f"/defects/{did}",
                    radius=self.radius_m,
                    color=severity_rgb(r.severity),
                    position=pos,
                    subdivisions=2,
                    cast_shadow=False,
                    receive_shadow=False,
                )
                label = self.server.scene.add_label(
                    f"/defects/{did}/label",
                    f"#{did} {r.category} S{r.severity}",
                    position=(0.0, 0.0, 1.5 * self.radius_m),
                    anchor="bottom-center",
                )
                self._shown[did] = (r.version, sphere, label)

    @property
    def shown_ids(self) -> list[int]:
        with self._lock:
            return sorted(self._shown)
