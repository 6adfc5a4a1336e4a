"""`review` command line: a thin shell over review.app.

    review serve runs/NAME [--host 127.0.0.1] [--port 8080] [--inspector NAME]
    review export runs/NAME [--format csv|geojson|json|html|revisit] [-o NAME] [--config export.toml]

Binds the loopback interface unless another host is asked for, and then warns: the viewer has no login, so
anyone who can reach the port can read the run and edit its defects. Errors in the run directory become one
line on stderr and exit code 2 (aerial_common.cli.user_errors).
"""

from __future__ import annotations

import ipaddress
import socket
import sys
from enum import StrEnum
from pathlib import Path
from typing import Annotated

import typer

from aerial_common.cli import finite_option, user_errors
from aerial_common.errors import UserError

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    help="Browse a recon run in the browser and record defects (viser viewer).",
)


@app.callback()
def _main() -> None:
    """Browse a recon run in the browser and record defects."""


class ExportFormat(StrEnum):
    csv = "csv"
    geojson = "geojson"
    json = "json"
    html = "html"
    revisit = "revisit"


@app.command()
@user_errors
def export(
    run_dir: Annotated[Path, typer.Argument(help="a run directory (recon run … -o DIR)")],
    fmt: Annotated[ExportFormat, typer.Option("--format", "-f", help="what to write")] = ExportFormat.csv,
    out_name: Annotated[
        str | None,
        typer.Option("--out", "-o", help="file name inside DIR/exports (default: defects.<ext>)"),
    ] = None,
    standoff: Annotated[
        float | None,
        typer.Option("--standoff", help="revisit: camera distance from each defect, m (default: as flown)"),
    ] = None,
    config: Annotated[
        Path | None,
        typer.Option("--config", help="export TOML: \\[georeference] (overrides the log's) and \\[revisit]"),
    ] = None,
) -> None:
    """Write the inspectors' defects (CSV + crops, GeoJSON, JSON, HTML report) or revisit waypoints into
    RUN/exports."""
    from aerial_common.config import load_config
    from aerial_common.run.layout import RunLayout
    from review.export import ExportConfig, export_defects, export_revisit

    finite_option("--standoff", standoff)
    cfg = load_config(config, ExportConfig) if config is not None else ExportConfig()
    layout = RunLayout(run_dir)
    layout.read_manifest()  # a one-line error for a directory that is not a run
    if fmt is ExportFormat.revisit:
        path = export_revisit(layout, out_name, standoff, georef=cfg.georef(), cfg=cfg.revisit)
    else:
        path = export_defects(layout, fmt.value, out_name, georef=cfg.georef())
    print(f"wrote {path}")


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


def check_host(host: str) -> None:
    """Resolve `host` and bind every address it gives (on port 0: the address is tested, not the port), as
    the server's own bind will; a UserError in one line otherwise. The server's start loop takes any bind
    error for a busy port and tries the next one, so an address no interface holds would never fail."""
    name = host.strip().strip("[]") or None  # empty: every interface, as the server reads it
    try:
        infos = socket.getaddrinfo(name, 0, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
    except (socket.gaierror, UnicodeError) as exc:
        reason = exc.strerror if isinstance(exc, socket.gaierror) else str(exc)
        raise UserError(f"--host {host}: cannot resolve this name ({reason})") from None
    for family, kind, proto, _, addr in infos:
        with socket.socket(family, kind, proto) as sock:
            try:
                sock.bind((addr[0], 0, *addr[2:]))
            except OSError as exc:
                raise UserError(
                    f"--host {host}: cannot listen on {addr[0]}: {exc.strerror or exc} (is it an address of "
                    "this machine?)"
                ) from None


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
    """Serve the viewer for RUN until Ctrl-C or SIGTERM."""
    from review.app import serve as serve_app

    check_host(host)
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
    except KeyboardInterrupt:  # Ctrl-C or SIGTERM: the normal end of a server, after a clean shutdown
        print("review: stopped", file=sys.stderr)
