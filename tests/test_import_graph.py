"""The package boundaries of pyproject.toml's import-linter contracts hold: the tools import only
aerial_common (and the top-level CLI imports the tools), no package has an import cycle among its modules
(TYPE_CHECKING imports included), and pycolmap / viser / mcap stay behind their doors."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_the_import_contracts_hold(monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture) -> None:
    from importlinter.cli import lint_imports

    monkeypatch.chdir(ROOT)
    code = lint_imports(config_filename=os.fspath(ROOT / "pyproject.toml"), no_cache=True, no_logo=True)
    out = capsys.readouterr().out
    assert "BROKEN" not in out and code == 0, out
    assert out.count("KEPT") == 5, out  # every contract ran
