"""`aerial`: one command line for the whole toolkit, mounting the three tools' own apps unchanged.

    aerial flightsim fly configs/mission.toml -o runs/flight     (= flightsim fly ...)
    aerial recon run runs/flight/mission.mcap -o runs/NAME       (= recon run ...)
    aerial review serve runs/NAME                                (= review serve ...)
    aerial review export runs/NAME --format html                 (= review export ..., = recon export ...)

It is the only module that imports more than one of flightsim, recon and review, so the packages stay free
of each other: flightsim and recon share only aerial_common, and review reads runs through
aerial_common.run. The `recon` console script is `recon_app` below: recon's commands plus `export`, which
is review's exporter (review owns the defects) mounted here under recon's name for existing scripts.
"""

from __future__ import annotations

import typer

from flightsim.cli import app as flightsim_app
from recon.cli import app as recon_commands
from review.cli import app as review_app
from review.cli import export as review_export

recon_app = typer.Typer(add_completion=False, no_args_is_help=True, help=recon_commands.info.help)
recon_app.add_typer(recon_commands)  # unnamed: recon's commands become recon_app's own
recon_app.command("export", help="Alias of `review export` (kept for existing scripts).")(review_export)

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    help="Aerial Inspector: simulate an inspection flight, reconstruct the structure, review its defects.",
)
app.add_typer(flightsim_app, name="flightsim")
app.add_typer(recon_app, name="recon")
app.add_typer(review_app, name="review")


def main() -> None:  # pragma: no cover - console entry point
    app()


if __name__ == "__main__":  # pragma: no cover
    main()
