"""The tree drawn: package -> package imports of the shipped packages, whether that graph has a cycle, and
which packages and modules import pycolmap, viser and mcap (each should have one door).

    python bench/import_graph.py [--modules]

Imports are read from the source by grimp (the library under import-linter), TYPE_CHECKING and function-level
imports included. The rules themselves are import-linter contracts in pyproject.toml, run by
tests/test_import_graph.py; this script prints the picture and exits 1 when the package graph has a cycle.
No baseline column: nothing here is timed.
"""

from __future__ import annotations

import argparse
import graphlib
import sys
from collections import defaultdict

import grimp

PACKAGES = ("aerial_common", "aerial_inspector", "flightsim", "recon", "review")
DOORS = ("pycolmap", "viser", "mcap")


def package_of(module: str) -> str:
    return module.split(".")[0]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--modules", action="store_true", help="also list the module -> package edges")
    args = ap.parse_args()

    graph = grimp.build_graph(*PACKAGES, include_external_packages=True, cache_dir=None)
    edges: dict[tuple[str, str], list[str]] = defaultdict(list)  # (importer pkg, imported pkg) -> modules
    for module in sorted(m for m in graph.modules if package_of(m) in PACKAGES):
        for imported in graph.find_modules_directly_imported_by(module):
            a, b = package_of(module), package_of(imported)
            if a != b and (b in PACKAGES or b in DOORS):
                edges[(a, b)].append(module)

    print("package -> package imports (modules that import)")
    print(f"{'importer':<18} {'imported':<16} {'modules':>7}")
    for (a, b), mods in sorted(edges.items()):
        if b in PACKAGES:
            names = f"  {', '.join(sorted(set(mods)))}" if args.modules else ""
            print(f"{a:<18} {b:<16} {len(set(mods)):>7}{names}")

    deps = {p: {b for (a, b) in edges if a == p and b in PACKAGES} for p in PACKAGES}
    try:
        order = list(graphlib.TopologicalSorter(deps).static_order())
        cycle = None
    except graphlib.CycleError as exc:
        order, cycle = [], exc.args[1]
    print()
    print("package graph: " + (f"CYCLE {' -> '.join(cycle)}" if cycle else "acyclic, " + " < ".join(order)))

    print()
    print(f"{'library':<10} {'packages':<30} modules")
    for lib in DOORS:
        importers = sorted({m for (a, b), mods in edges.items() if b == lib for m in mods})
        pkgs = sorted({package_of(m) for m in importers})
        verdict = "one door" if len(pkgs) == 1 else f"{len(pkgs)} packages"
        print(f"{lib:<10} {', '.join(pkgs) + f' ({verdict})':<30} {len(importers)}: {', '.join(importers)}")
    return 1 if cycle else 0


if __name__ == "__main__":
    sys.exit(main())
