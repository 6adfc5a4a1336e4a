"""Mission plots in the style of the paper's figures: reference (dashed) vs flown (solid) path with view
directions, and tracking / estimation error over time. PNG via matplotlib's Agg backend."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from aerial_common.run.atomic import atomic_path
from flightsim.simulate import SimulationResult

COLOURS = ("tab:blue", "tab:red", "tab:green", "tab:purple", "tab:orange", "tab:brown")


def _atomic_save(fig: plt.Figure, path: Path) -> Path:
    try:
        with atomic_path(path, suffix=f".tmp{path.suffix}") as tmp:  # savefig picks the format from it
            fig.savefig(tmp, dpi=110, bbox_inches="tight")
    finally:
        plt.close(fig)
    return path


def plot_paths(result: SimulationResult, path: Path) -> Path:
    fig = plt.figure(figsize=(8, 8))
    ax = fig.add_subplot(projection="3d")
    pts, _, _ = result.structure.sample_surface(0.5, np.random.default_rng(0))
    top = max(float(np.nanmax(a.track.arrays()["truth"][:, 2])) for a in result.agents) + 5.0
    pts = pts[pts[:, 2] <= top]  # the structure up to just above the flight, for scale
    ax.scatter(pts[:, 0], pts[:, 1], pts[:, 2], s=0.5, c="0.45", alpha=0.5)
    for i, a in enumerate(result.agents):
        tr = a.track.arrays()
        c = COLOURS[i % len(COLOURS)]
        air = tr["phase"] != "ground"
        ref, tru = tr["reference"][air], tr["truth"][air]
        ax.plot(*ref.T, "--", color=c, lw=0.8, label=f"{a.name} reference")
        ax.plot(*tru.T, "-", color=c, lw=1.2, label=f"{a.name} flown")
        yaw = tr["yaw_reference"][air]
        step = max(len(yaw) // 60, 1)
        sel = slice(None, None, step)
        ax.quiver(
            ref[sel, 0],
            ref[sel, 1],
            ref[sel, 2],
            np.cos(yaw[sel]),
            np.sin(yaw[sel]),
            0 * yaw[sel],
            length=2.0,
            color=c,
            linewidth=0.6,
            alpha=0.7,
        )
    lo, hi = np.min(pts, axis=0), np.max(pts, axis=0)
    for a in result.agents:
        tru = a.track.arrays()["truth"]
        lo, hi = np.minimum(lo, np.nanmin(tru, axis=0)), np.maximum(hi, np.nanmax(tru, axis=0))
    ax.set_box_aspect(hi - lo)  # metres the same on every axis, as in the paper's figures
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_zlabel("z [m]")
    ax.set_title(f"{result.config.name}: reference (dashed) vs flown (solid), arrows = view direction")
    ax.legend(loc="upper left", fontsize=7)
    return _atomic_save(fig, path)


def plot_errors(result: SimulationResult, path: Path) -> Path:
    fig, axes = plt.subplots(3, 1, figsize=(10, 8), sharex=True)
    for i, a in enumerate(result.agents):
        tr = a.track.arrays()
        c = COLOURS[i % len(COLOURS)]
        air = tr["phase"] != "ground"
        t = tr["t"][air]
        track = np.linalg.norm(tr["truth"][air] - tr["reference"][air], axis=1)
        est = tr["estimate"][air] - tr["truth"][air]
        axes[0].plot(t, track, color=c, lw=0.8, label=a.name)
        axes[1].plot(t, np.linalg.norm(est, axis=1), color=c, lw=0.8, label=a.name)
        axes[2].plot(t, est[:, 2], color=c, lw=0.8, label=f"{a.name} z error")
        axes[2].fill_between(
            t,
            -3 * tr["sigma_position"][air, 2],
            3 * tr["sigma_position"][air, 2],
            color=c,
            alpha=0.15,
            label=f"{a.name} ±3σ",
        )
    axes[0].set_ylabel("tracking error [m]")
    axes[1].set_ylabel("estimation error 3-D [m]")
    axes[2].set_ylabel("vertical est. error [m]")
    axes[2].set_xlabel("time [s]")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="upper right")
    axes[0].set_title(f"{result.config.name}: tracking (truth vs reference) and estimation (EKF vs truth)")
    return _atomic_save(fig, path)
