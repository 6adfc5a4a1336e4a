"""`review` command line: a thin shell over review.app.

    review serve runs/NAME [--host 127.0.0.1] [--port 8080] [--inspector NAME]

Binds the loopback interface unless another host is asked for, and then warns: the viewer has no login, so
anyone who can reach the port can read the run and edit its defects. Errors in the run directory become one
line on stderr and exit code 2 (aerial_common.cli.user_errors).
"""

from __future__ import annotations

import ipaddress
import sys
from pathlib import Path
from typing import Annotated

import typer

from aerial_common.cli import user_errors
from aerial_common.errors import UserError

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    help="Browse a recon run in the browser and record defects (viser viewer).",
)


@app.callback()
def _main() -> None:
    """Browse a recon run in the browser and record defects."""


def is_loopback(host: str) -> bool:
    if host.strip().lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def exposure_warning(host: str) -> str | None:
    if is_loopback(host):
        return None
    return (
        f"warning: serving on {host}, not the loopback interface: anyone who can reach this port can read "
        "the run and add, edit or delete its defects (there is no login). Use --host 127.0.0.1 to keep it "
        "local."
    )


@app.command()
@user_errors
def serve(
    run: Annotated[Path, typer.Argument(help="run directory written by `recon run`")],
    host: Annotated[str, typer.Option(help="interface to bind; another than loopback exposes the viewer")] = (
        "127.0.0.1"
    ),
    port: Annotated[
        int, typer.Option(min=0, max=65535, help="port (a busy one moves to the next free)")
    ] = 8080,
    inspector: Annotated[str, typer.Option(help="default inspector name in the defect form")] = "",
) -> None:
    """Serve the viewer for RUN until Ctrl-C."""
    from review.app import serve as serve_app

    warning = exposure_warning(host)
    if warning:
        print(warning, file=sys.stderr)

    def ready(viewer) -> None:  # review.app.ReviewApp, imported lazily
        t = viewer.timings
        root, url = viewer.data.layout.root, viewer.url
        print(f"review: {root} on {url}  (scene ready in {t['ready_s']:.1f} s; Ctrl-C to stop)")

    try:
        serve_app(run, host=host, port=port, inspector=inspector, on_ready=ready)
    except OSError as exc:
        raise UserError(f"cannot serve on {host}:{port} ({exc.strerror or exc})") from None
