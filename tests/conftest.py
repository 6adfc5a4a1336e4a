"""Fixtures shared by the test modules; the helpers behind them live in tests/fixtures/."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.fixtures.missions import SAMPLE_LOG, write_tiny_mission


@pytest.fixture
def tiny_mission(tmp_path: Path) -> Path:
    """A one-agent, one-slice mission TOML in tmp_path (~75 s of flight)."""
    return write_tiny_mission(tmp_path)


@pytest.fixture
def sample_log() -> Path:
    """The shipped sample flight log; the test is skipped where it has not been generated."""
    if not SAMPLE_LOG.exists():
        pytest.skip(f"sample log {SAMPLE_LOG} not generated")
    return SAMPLE_LOG
