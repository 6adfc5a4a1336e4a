"""The top-level `aerial` command line and the command it shares between tools, through typer's CliRunner:
it mounts flightsim, recon and review unchanged, and `review export` is also `recon export` (the `recon`
console script) and `aerial recon export`."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from aerial_common.run.layout import RunLayout
from aerial_inspector.cli import app, recon_app
from flightsim.cli import app as flightsim_app
from recon.cli import app as recon_commands
from review.cli import app as review_app
from tests.test_review_export import NASTY_NOTE, make_run

runner = CliRunner()


def invoke(cli, *args: str | Path):
    result = runner.invoke(cli, [str(a) for a in args])
    assert result.exception is None or isinstance(result.exception, SystemExit), result.exception
    assert "Traceback" not in result.output
    return result


def commands(cli, *args: str) -> set[str]:
    """The command names a --help screen lists (the first word of each row of its Commands box)."""
    out = invoke(cli, *args, "--help").output
    box = out[out.index("Commands") :]
    return {ln.strip("│ ").split()[0] for ln in box.splitlines()[1:] if ln.startswith("│ ") and ln[2] != " "}


def test_aerial_mounts_the_three_tools_with_their_own_commands() -> None:
    assert commands(app) == {"flightsim", "recon", "review"}
    assert commands(app, "flightsim") == commands(flightsim_app)
    assert commands(app, "review") == commands(review_app) >= {"serve", "export"}
    assert commands(app, "recon") == commands(recon_app) == commands(recon_commands) | {"export"}
    assert "export" not in commands(recon_commands)  # recon itself does not import review


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> RunLayout:
    return make_run(tmp_path_factory.mktemp("cli") / "run")


@pytest.mark.parametrize(
    "route",
    [(review_app, "export"), (recon_app, "export"), (app, "review", "export"), (app, "recon", "export")],
    ids=["review export", "recon export", "aerial review export", "aerial recon export"],
)
def test_every_export_route_writes_the_same_defects_inside_the_run(run: RunLayout, route: tuple) -> None:
    cli, *verb = route
    name = "_".join(verb) + ".json"
    r = invoke(cli, *verb, run.root, "--format", "json", "-o", name)
    assert r.exit_code == 0, r.output
    assert r.stdout.strip() == f"wrote {run.exports_dir / name}"
    doc = json.loads((run.exports_dir / name).read_text())
    assert [d["category"] for d in doc["defects"]] == ["crack", "erosion", "corrosion"]
    assert doc["defects"][0]["note"] == NASTY_NOTE
    r = invoke(cli, *verb, run.root, "--format", "csv", "-o", "../evil.csv")
    assert r.exit_code == 2 and r.stderr.startswith("error: export file name"), r.output
    assert not (run.root / "evil.csv").exists() and not (run.root.parent / "evil.csv").exists()
    r = invoke(cli, *verb, run.root.parent / "nothing", "--format", "json")
    assert r.exit_code == 2 and "not a recon run directory" in r.stderr, r.output


def test_export_html_escapes_what_inspectors_typed(run: RunLayout) -> None:
    r = invoke(recon_app, "export", run.root, "--format", "html", "-o", "report.html")
    assert r.exit_code == 0, r.output
    html = (run.exports_dir / "report.html").read_text()
    assert "<script>" not in html.lower() and "&lt;" in html


def test_the_export_command_offers_every_format_the_exporter_has() -> None:
    from review.cli import ExportFormat
    from review.formats import FORMATS, REVISIT
    from review.panels import FORMAT_LABELS

    assert [f.value for f in ExportFormat] == [*FORMATS, REVISIT] == list(FORMAT_LABELS)
