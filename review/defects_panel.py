"""The Defects panel of one browser tab: a pending pick (from a click on the model or on a pixel of the
selected frame) with its form — category, severity 1-5, note, inspector — then add / edit / delete through the
run's DefectStore, a list of every defect, the frames that see the selected one and its best view cropped,
and the export buttons.

Frames and units: positions in the site frame (metres); pixels OpenCV (centre of the top-left pixel at
(0, 0)); the pending marker is drawn in scene coordinates (site - SceneOrigin). Edits carry the version the
tab last read, so a change made meanwhile by another tab or inspector is refused (ConflictError, shown as a
notification) instead of silently overwritten.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Sequence

import numpy as np
import viser

from aerial_common.errors import UserError
from aerial_common.run.frames import FrameRecord
from review.host import Tab
from review.records import CATEGORIES, DefectRecord, Observation
from review.surface import Pick

log = logging.getLogger(__name__)
NONE = "(none)"
MD_SPECIAL = "\\`*_{}[]<>()#+-.!|~&"


def md_escape(text: str) -> str:
    """Inspector-entered text as literal markdown (no links, HTML or tables can be injected)."""
    out = "".join("\\" + c if c in MD_SPECIAL else c for c in text)
    return " ".join(out.split())  # newlines would end a table row


def defect_label(r: DefectRecord) -> str:
    return f"#{r.id} {r.category} S{r.severity}"


def defects_table(records: Sequence[DefectRecord]) -> str:
    if not records:
        return "_no defects yet_"
    rows = ["| id | category | sev | confidence | x, y, z (m) | inspector |", "|---|---|---|---|---|---|"]
    for r in records:
        x, y, z = r.position_m
        rows.append(
            f"| {r.id} | {r.category} | {r.severity} | {r.confidence} | {x:.2f}, {y:.2f}, {z:.2f} | "
            f"{md_escape(r.inspector)} |"
        )
    return "\n".join(rows)


def pick_markdown(pick: Pick, source: tuple[str, float, float] | None) -> str:
    x, y, z = pick.position_m
    nx, ny, nz = pick.normal
    where = (
        "the 3-D model" if source is None else f"frame {source[0]} pixel ({source[1]:.1f}, {source[2]:.1f})"
    )
    return (
        f"**pending pick** on {where}\n\nsite (m): x {x:.3f}, y {y:.3f}, z {z:.3f}\n\n"
        f"normal: {nx:.2f}, {ny:.2f}, {nz:.2f} · hit: {pick.hit} · confidence: **{pick.confidence}**"
    )


def observations_markdown(obs: Sequence[Observation], best: Observation | None, limit: int = 12) -> str:
    if not obs:
        return "_no frame sees this point (out of view, facing away or occluded)_"
    ranked = sorted(obs, key=lambda o: (o is not best, o.angle_deg))[:limit]
    rows = [
        f"seen by **{len(obs)}** frames (best first, at most {limit} listed)",
        "",
        "| frame | u, v (px) | dist (m) | angle | pose |",
        "|---|---|---|---|---|",
    ]
    for o in ranked:
        rows.append(
            f"| {o.frame_id}{' ★' if o is best else ''} | {o.u_px:.0f}, {o.v_px:.0f} | {o.distance_m:.1f} | "
            f"{o.angle_deg:.0f}° | {'SfM' if o.registered else 'UWB'} |"
        )
    return "\n".join(rows)


class DefectsPanel:
    def __init__(self, session: Tab, gui: viser.GuiApi, scene: viser.SceneApi) -> None:
        self.session = session
        self.app = session.app
        self.scene = scene
        self.pending: Pick | None = None
        self.pending_source: tuple[str, float, float] | None = None
        self.selected: DefectRecord | None = None
        self._marker: object | None = None
        self._lock = threading.RLock()
        self._obs_cache: dict[tuple[int, int], tuple[list[Observation], Observation | None]] = {}
        self._syncing = False

        with gui.add_folder("Defects"):
            self.status = gui.add_markdown(
                "Click the model, or a pixel on the selected frame's image, to place a defect."
            )
            self.category = gui.add_dropdown("Category", CATEGORIES, initial_value=CATEGORIES[0])
            self.severity = gui.add_slider("Severity", min=1, max=5, step=1, initial_value=3)
            self.note = gui.add_text("Note", "", multiline=True)
            self.inspector = gui.add_text("Inspector", session.inspector)
            self.save_new_button = gui.add_button(
                "Add defect", disabled=True, color="green", icon=viser.Icon.PLUS
            )
            self.save_edit_button = gui.add_button(
                "Save changes", disabled=True, icon=viser.Icon.DEVICE_FLOPPY
            )
            self.delete_button = gui.add_button(
                "Delete defect", disabled=True, color="red", icon=viser.Icon.TRASH
            )
            self.cancel_button = gui.add_button("Clear", icon=viser.Icon.X)
        with gui.add_folder("Defect list"):
            self.choice = gui.add_dropdown("Defect", (NONE,), initial_value=NONE)
            self.table = gui.add_markdown("_no defects yet_")
        with gui.add_folder("Selected defect"):
            self.details = gui.add_markdown("_select a defect in the list_")
            self.crop = gui.add_image(np.full((32, 32, 3), 40, np.uint8), label="best view", format="jpeg")
            self.observers = gui.add_dropdown("Show frame", (NONE,), initial_value=NONE)
            self.observations = gui.add_markdown("")

        self.save_new_button.on_click(lambda _: self.add_pending())
        self.save_edit_button.on_click(lambda _: self.save_changes())
        self.delete_button.on_click(lambda _: self.delete_selected())
        self.cancel_button.on_click(lambda _: self.clear())
        self.choice.on_update(lambda _: self._on_choice())
        self.observers.on_update(lambda _: self._on_observer())

    # ------------------------------------------------------------------ picking
    def pick_ray(self, origin_m: np.ndarray, direction: np.ndarray) -> Pick | None:
        """A click on the model (site-frame ray) becomes the pending pick."""
        pick = self.app.surface.pick_ray(origin_m, direction)
        if pick is None:
            self.session.notify("Nothing there", "The click ray meets neither the model nor the structure.")
            return None
        self.set_pending(pick, None)
        return pick

    def pick_pixel(self, frame: FrameRecord, u_px: float, v_px: float) -> Pick | None:
        pick = self.app.surface.pick_pixel(frame, u_px, v_px)
        if pick is None:
            self.session.notify(
                "Nothing there", f"Pixel ({u_px:.0f}, {v_px:.0f}) of {frame.frame_id} sees no surface."
            )
            return None
        self.set_pending(pick, (frame.frame_id, float(u_px), float(v_px)))
        return pick

    def set_pending(self, pick: Pick, source: tuple[str, float, float] | None) -> None:
        with self._lock, self.app.server.atomic():
            self.pending, self.pending_source = pick, source
            if self._marker is not None:
                self._marker.remove()  # type: ignore[attr-defined]
            self._marker = self.scene.add_icosphere(
                f"/pending_pick/{self.session.name}",
                radius=0.12,
                color=(255, 230, 0),
                position=tuple(self.app.static.origin.to_scene(pick.position_m)),
                subdivisions=2,
                cast_shadow=False,
                receive_shadow=False,
            )
            self.status.content = pick_markdown(pick, source)
            self.save_new_button.disabled = False

    def clear(self) -> None:
        with self._lock:
            self.pending = self.pending_source = None
            if self._marker is not None:
                self._marker.remove()  # type: ignore[attr-defined]
                self._marker = None
            self.save_new_button.disabled = True
            self.status.content = (
                "Click the model, or a pixel on the selected frame's image, to place a defect."
            )
            self.select(None)

    # ------------------------------------------------------------------ store changes
    def _form(self) -> dict[str, object]:
        return {
            "category": str(self.category.value),
            "severity": int(round(float(self.severity.value))),
            "note": str(self.note.value),
            "inspector": str(self.inspector.value).strip(),
        }

    def add_pending(self) -> DefectRecord | None:
        with self._lock:
            pick, source = self.pending, self.pending_source
            if pick is None:
                self.session.notify("No pick", "Click the model or a frame pixel first.")
                return None
            try:
                rec = DefectRecord(
                    position_m=tuple(pick.position_m),
                    normal=tuple(pick.normal),
                    confidence=pick.confidence,
                    source_frame_id=None if source is None else source[0],
                    source_pixel=None if source is None else (source[1], source[2]),
                    **self._form(),  # type: ignore[arg-type]
                )
                stored = self.app.store.add(rec)
            except (UserError, ValueError) as exc:
                self.session.notify("Not saved", str(exc), error=True)
                return None
            self.pending = self.pending_source = None
            if self._marker is not None:
                self._marker.remove()  # type: ignore[attr-defined]
                self._marker = None
            self.save_new_button.disabled = True
            self.status.content = f"saved **#{stored.id}** ({stored.category}, severity {stored.severity})"
        self.app.refresh_defects()
        self.select(stored.id)
        return stored

    def save_changes(self) -> DefectRecord | None:
        with self._lock:
            sel = self.selected
            if sel is None:
                return None
            try:
                new = self.app.store.update(sel.id, sel.version, **self._form())
            except (UserError, ValueError) as exc:
                self.session.notify("Not saved", str(exc), error=True)
                new = None
            else:
                self.selected = new  # so the refresh below does not take this tab's own change for another's
                self.status.content = f"updated **#{new.id}** (version {new.version})"
        # Outside the panel's lock: the app takes its own lock, then each panel's (one order, no deadlock).
        self.app.refresh_defects()
        if new is None:
            return None
        self.select(new.id)
        return new

    def delete_selected(self) -> bool:
        with self._lock:
            sel = self.selected
            if sel is None:
                return False
            try:
                self.app.store.delete(sel.id, sel.version)
                ok = True
            except UserError as exc:
                self.session.notify("Not deleted", str(exc), error=True)
                ok = False
            else:
                self.status.content = f"deleted #{sel.id}"
        if ok:
            self.select(None)
        self.app.refresh_defects()
        return ok

    # ------------------------------------------------------------------ list and selection
    def refresh(self, records: Sequence[DefectRecord]) -> None:
        """The store changed (this tab or another): new list, and the selection re-read."""
        with self._lock:
            labels = {defect_label(r): r for r in records}
            self._syncing = True
            try:
                self.choice.options = (NONE, *labels)
                sel = self.selected
                now = next((r for r in records if sel is not None and r.id == sel.id), None)
                self.choice.value = defect_label(now) if now is not None else NONE
            finally:
                self._syncing = False
            self.table.content = defects_table(records)
            if sel is not None and (now is None or now.version != sel.version):
                what = "deleted" if now is None else f"changed (now version {now.version})"
                self.session.notify(
                    f"Defect #{sel.id} {what}",
                    "by another tab or inspector; the form shows its current state.",
                )
                self._show(now)

    def _on_choice(self) -> None:
        if self._syncing:
            return
        label = self.choice.value
        rid = None if label == NONE else int(label.split()[0][1:])
        self.select(rid)

    def select(self, defect_id: int | None) -> None:
        rec = None if defect_id is None else self.app.store.get(defect_id)
        with self._lock:
            self._syncing = True
            try:
                self.choice.value = NONE if rec is None else defect_label(rec)
            finally:
                self._syncing = False
            self._show(rec)

    def _show(self, rec: DefectRecord | None) -> None:
        self.selected = rec
        self.save_edit_button.disabled = rec is None
        self.delete_button.disabled = rec is None
        if rec is None:
            self.details.content = "_select a defect in the list_"
            self.observations.content = ""
            self._set_observers([])
            return
        self.category.value = rec.category
        self.severity.value = rec.severity
        self.note.value = rec.note
        self.inspector.value = rec.inspector
        x, y, z = rec.position_m
        src = "3-D model" if rec.source_frame_id is None else f"{rec.source_frame_id} @ {rec.source_pixel}"
        self.details.content = (
            f"**{defect_label(rec)}** · {rec.confidence} · version {rec.version}\n\n"
            f"site (m): x {x:.3f}, y {y:.3f}, z {z:.3f}\n\npicked on: {md_escape(src)}\n\n"
            f"by {md_escape(rec.inspector) or '—'} · updated {rec.updated_utc}\n\n{md_escape(rec.note)}"
        )
        obs, best = self._observations(rec)
        self.observations.content = observations_markdown(obs, best)
        self._set_observers(obs)
        if best is not None:
            try:
                self.crop.image = self.app.crop(best)
            except (OSError, UserError) as exc:
                log.warning("crop of %s failed: %s", best.frame_id, exc)

    def _observations(self, rec: DefectRecord) -> tuple[list[Observation], Observation | None]:
        key = (rec.id, rec.version)
        if key not in self._obs_cache:
            self._obs_cache[key] = self.app.observations(rec)
        return self._obs_cache[key]

    def _set_observers(self, obs: Sequence[Observation]) -> None:
        self._syncing = True
        try:
            self.observers.options = (NONE, *(o.frame_id for o in obs))
            self.observers.value = NONE
        finally:
            self._syncing = False

    def _on_observer(self) -> None:
        if self._syncing or self.observers.value == NONE:
            return
        self.session.frames.select(self.observers.value)
