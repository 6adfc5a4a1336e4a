"""Columns: path groups linked from slice to slice, and their allocation to agents (step 4 of the
planner's algorithm, flightsim.planning.planner)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from flightsim.planning.config import PlannerConfig
from flightsim.planning.slicing import (
    Slice,
)
from flightsim.world.structure import PART_NAMES

F64 = NDArray[np.float64]


@dataclass
class Column:
    entries: list[tuple[int, int]] = field(default_factory=list)  # (slice index, group index), bottom up


def link_columns(slices: list[Slice], omega: float) -> list[Column]:
    """Chain each slice's groups to the group of the slice below that it continues: the nearest one whose
    section comes within 2Ω (their offset regions overlap in plan view)."""
    columns: list[Column] = []
    open_cols: list[int] = []
    for si, sl in enumerate(slices):
        cand = []
        for ci in open_cols:
            psi, pgi = columns[ci].entries[-1]
            if psi != si - 1:
                continue
            below = slices[psi].groups[pgi]
            for gi, g in enumerate(sl.groups):
                d = float(below.tree.query(g.points, k=1)[0].min())
                if d < 2.0 * omega:
                    cand.append((d, ci, gi))
        used_c, used_g = set(), set()
        for _, ci, gi in sorted(cand):
            if ci in used_c or gi in used_g:
                continue
            columns[ci].entries.append((si, gi))
            used_c.add(ci)
            used_g.add(gi)
        for gi in range(len(sl.groups)):
            if gi not in used_g:
                columns.append(Column([(si, gi)]))
        open_cols = [ci for ci, c in enumerate(columns) if c.entries[-1][0] == si]
    return columns


def column_time(col: Column, slices: list[Slice], cfg: PlannerConfig) -> float:
    """Inspection time of a whole column for one agent: every contour plus the climbs."""
    groups = [slices[si].groups[gi] for si, gi in col.entries]
    climb = sum(abs(b.z - a.z) for a, b in zip(groups[:-1], groups[1:]))
    return (sum(g.length for g in groups) + climb) / cfg.speed_mps


def column_name(col: Column, slices: list[Slice]) -> str:
    parts = set().union(*(slices[si].groups[gi].parts for si, gi in col.entries))
    return "+".join(PART_NAMES.get(p, str(p)) for p in sorted(parts))


@dataclass
class Work:
    """One agent's assignment: a sequence of (column, arc index, arc count)."""

    items: list[tuple[int, int, int]]


def allocate(columns: list[Column], slices: list[Slice], cfg: PlannerConfig, n: int) -> list[Work]:
    times = np.array([column_time(c, slices, cfg) for c in columns])
    if n >= len(columns):
        # Every column gets an agent; spare agents go where the work per agent is largest.
        counts = np.ones(len(columns), dtype=int)
        for _ in range(n - len(columns)):
            counts[int(np.argmax(times / counts))] += 1
        return [Work([(c, j, int(counts[c]))]) for c in range(len(columns)) for j in range(counts[c])]
    # Fewer agents than columns: LPT (longest processing time first) bins of whole columns.
    bins: list[list[int]] = [[] for _ in range(n)]
    load = np.zeros(n)
    for c in np.argsort(-times):
        b = int(np.argmin(load))
        bins[b].append(int(c))
        load[b] += times[c]
    return [Work([(c, 0, 1) for c in b]) for b in bins if b]
