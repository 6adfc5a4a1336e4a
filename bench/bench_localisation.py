"""Defect localisation against the simulator's ground truth, on a finished run.

Every true defect (ingest/truth.json) is projected with the TRUE camera pose into each frame that sees it;
that pixel is then "clicked" through the frame's recorded pose with `Surface.pick_pixel` — the function the
viewer calls — and the picked point is compared with the true defect position. Rows:

- registered frames (SfM-refined pose) on the run's reconstruction (dense mesh, else dense / sparse points,
  with the approximate structure model behind it);
- the same clicks on the exact structure used as if it were the mesh: the floor set by the pose error alone;
- every frame treated as unregistered: its UWB pose into the run's surface as the viewer picks it (the dense
  mesh, in its holes the approximate structure model), raw and drift-corrected from the neighbouring
  registered frames (leave-one-out, so no frame corrects itself).

    .venv/bin/python bench/bench_localisation.py runs/sample     # a run of a simulated log, dense stage done
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import trimesh

from aerial_common.run.frames import FrameRecord
from aerial_common.run.layout import RunLayout
from review.surface import DriftCorrection, Surface, SurfaceConfig, TriangleMesh
from review.visibility import observations

Click = tuple[np.ndarray, FrameRecord, float, float]  # true position, frame, pixel


def _clicks(layout: RunLayout, frames: Sequence[FrameRecord], structure: TriangleMesh) -> list[Click]:
    truth = json.loads(layout.truth_json.read_text())
    true_pose = {k: np.asarray(v, float) for k, v in truth["world_from_cam"].items()}
    true_frames = [
        f.replace(status="registered", world_from_cam_refined=true_pose[f.frame_id])
        for f in frames
        if f.frame_id in true_pose
    ]
    by_id = {f.frame_id: f for f in frames}
    exact = Surface(structure=structure)
    out = []
    for d in truth["defects"]:
        x = np.asarray(d["position_m"], float)
        for o in observations(x, np.asarray(d["normal"], float), true_frames, exact):
            out.append((x, by_id[o.frame_id], o.u_px, o.v_px))
    return out


def _errors(
    surface: Surface, clicks: Sequence[Click], as_unregistered: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """Pick error per click (inf: no hit) and whether the pick was on the reconstruction ("surface")."""
    errs, on_recon = [], []
    for x, f, u, v in clicks:
        if as_unregistered:
            f = f.replace(status="unregistered", world_from_cam_refined=None)
        p = surface.pick_pixel(f, u, v)
        errs.append(np.inf if p is None else float(np.linalg.norm(p.position_m - x)))
        on_recon.append(p is not None and p.confidence == "surface")
    return np.asarray(errs), np.asarray(on_recon, bool)


def _row(name: str, e: np.ndarray) -> str:
    if e.size == 0:
        return f"| {name} | 0 | – | – | – |"
    med, p90 = np.median(e) * 100, np.percentile(e, 90) * 100
    return f"| {name} | {e.size} | {med:.1f} | {p90:.1f} | {int(np.sum(~np.isfinite(e)))} |"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run", type=Path)
    args = ap.parse_args()
    layout = RunLayout(args.run)
    frames = layout.load_frames()
    tm = trimesh.load(layout.structure_ply, force="mesh", process=False)
    structure = TriangleMesh(np.asarray(tm.vertices, float), np.asarray(tm.faces, np.int64))
    clicks = _clicks(layout, frames, structure)
    registered = [c for c in clicks if c[1].status == "registered"]

    run_surface = Surface.from_run(layout)
    recon_kind = "dense mesh" if run_surface.has_mesh else "points"
    exact = Surface(mesh=structure, structure=structure)
    raw = Surface.from_run(layout, SurfaceConfig(drift_max_gap_s=0))

    # Leave-one-out drift correction: each registered frame as if SfM had not placed it.
    corrected = []
    for x, f, u, v in registered:
        others = [g for g in frames if g.frame_id != f.frame_id]
        run_surface.drift = DriftCorrection(others, 6.0)
        p = run_surface.pick_pixel(f.replace(status="unregistered", world_from_cam_refined=None), u, v)
        corrected.append(np.inf if p is None else float(np.linalg.norm(p.position_m - x)))
    run_surface.drift = DriftCorrection(frames, 6.0)

    print(
        f"{layout.root}: {len(clicks)} clicks on true defect pixels, {len(registered)} in registered frames\n"
    )
    e_run, on_run = _errors(run_surface, registered)
    e_exact, _ = _errors(exact, registered)
    e_raw, _ = _errors(raw, clicks, as_unregistered=True)
    print("| click through | clicks | median, cm | p90, cm | no hit |")
    print("|---|---|---|---|---|")
    print(_row(f"refined pose → run's {recon_kind} or, in its holes, the structure", e_run))
    print(_row(f"  of which on the {recon_kind} (confidence 'surface')", e_run[on_run]))
    print(_row("  of which in a hole → structure (confidence 'approximate')", e_run[~on_run]))
    print(_row("refined pose → exact structure as the mesh (pose error only)", e_exact))
    print(_row("UWB pose → run's surface (the unregistered fallback, raw)", e_raw))
    print(_row("UWB pose drift-corrected → run's surface", np.asarray(corrected)))
    print("\ntargets: ≤ 5 cm median on the reconstructed surface, ≤ 25 cm with the fallback")


if __name__ == "__main__":
    main()
