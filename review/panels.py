"""Small panels: the layer toggles (shared by every tab, like the nodes they switch) and the export buttons
(per tab: the download goes to the tab that asked).

Exports call review.export.export_bytes, as `review export` does; a UserError from it (for example
GeoJSON without a georeference) becomes a notification in the tab, never an exit.
"""

from __future__ import annotations

import viser

from aerial_common.errors import UserError
from review.host import Tab
from review.scene import StaticScene

FORMAT_LABELS = {
    "csv": "CSV table",
    "geojson": "GeoJSON (WGS84)",
    "json": "JSON",
    "html": "HTML report",
    "revisit": "Revisit waypoints",
}


def populate_layers(gui: viser.GuiApi, st: StaticScene) -> dict[str, viser.GuiCheckboxHandle]:
    boxes: dict[str, viser.GuiCheckboxHandle] = {}

    def toggle(box: viser.GuiCheckboxHandle, nodes: list[object]) -> None:
        box.on_update(lambda _: [setattr(n, "visible", box.value) for n in nodes])

    with gui.add_folder("Layers", expand_by_default=False):
        layers: list[tuple[str, list[object], bool]] = [
            (f"Model ({st.model_kind})", [st.model] if st.model is not None else [], True),
            ("Approximate structure", [st.structure] if st.structure is not None else [], True),
            ("Planned paths", st.paths.get("planned", []), False),
            ("UWB-estimated paths", st.paths.get("estimated", []), True),
            ("Refined (SfM) paths", st.paths.get("refined", []), True),
            ("UWB anchors", st.anchors, True),
            ("Keyframe frustums", list(st.frustums.values()), True),
        ]
        for label, nodes, on in layers:
            if not nodes:
                continue
            box = gui.add_checkbox(label, on)
            for n in nodes:
                n.visible = on  # type: ignore[attr-defined]
            toggle(box, nodes)
            boxes[label] = box
    return boxes


def populate_export(session: Tab, gui: viser.GuiApi) -> dict[str, viser.GuiButtonHandle]:
    from review import export

    buttons: dict[str, viser.GuiButtonHandle] = {}
    with gui.add_folder("Export", expand_by_default=False):
        for fmt in (*export.FORMATS, export.REVISIT):
            b = gui.add_button(FORMAT_LABELS.get(fmt, fmt), icon=viser.Icon.DOWNLOAD)
            b.on_click(lambda _, fmt=fmt: download(session, fmt))
            buttons[fmt] = b
    return buttons


def download(session: Tab, fmt: str) -> tuple[str, bytes] | None:
    from review import export

    try:
        # What the viewer holds already (frames, the pick surface): a download does not reload the run.
        loaded = export.Loaded(frames=list(session.app.data.frames), surface=session.app.surface)
        name, data = export.export_bytes(session.app.data.layout, fmt, loaded=loaded)
    except UserError as exc:
        session.notify(f"{fmt} export failed", str(exc), error=True)
        return None
    session.send_file(name, data)
    return name, data
