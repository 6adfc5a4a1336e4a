"""The strict configuration loader: unknown keys, types, ranges, choices, extends, validate()."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import pytest

from aerial_common.config import from_dict, load_config, spec, to_dict
from aerial_common.errors import ConfigError


@dataclass(frozen=True)
class Inner:
    speed_mps: float = spec(1.0, lo=0.1, hi=5.0)
    mode: Literal["calm", "gusty"] = "calm"


@dataclass(frozen=True)
class Outer:
    name: str = "x"
    count: int = spec(2, lo=1, hi=8)
    colour: str = spec("red", choices=("red", "blue"))
    homes: tuple[tuple[float, float], ...] = ((0.0, 0.0),)
    inner: Inner = spec(default_factory=Inner)
    optional: float | None = None

    def validate(self) -> None:
        if self.count > 4 and self.colour == "blue":
            raise ValueError("blue allows at most 4")


def test_defaults_and_values(tmp_path):
    p = tmp_path / "a.toml"
    p.write_text('count = 3\nhomes = [[1, 2], [3.5, 4]]\n[inner]\nspeed_mps = 2\nmode = "gusty"\n')
    cfg = load_config(p, Outer)
    assert cfg.count == 3 and cfg.homes == ((1.0, 2.0), (3.5, 4.0))
    assert cfg.inner.speed_mps == 2.0 and isinstance(cfg.inner.speed_mps, float)
    assert cfg.inner.mode == "gusty" and cfg.optional is None
    assert to_dict(cfg)["inner"] == {"speed_mps": 2.0, "mode": "gusty"}


@pytest.mark.parametrize(
    ("text", "fragment"),
    [
        ("cuont = 3", "unknown key 'cuont' (known keys: colour, count, homes, inner, name, optional)"),
        ("[inner]\nsped = 1", "unknown key 'inner.sped' (known keys in inner: mode, speed_mps)"),
        ("count = 9", "'count' = 9 is out of range [1, 8]"),
        ("count = 2.5", "'count' must be an integer"),
        ("count = true", "'count' must be an integer"),
        ('colour = "green"', "'colour' = 'green' is not one of: 'red', 'blue'"),
        ('[inner]\nmode = "storm"', "'inner.mode' = 'storm' is not one of: 'calm', 'gusty'"),
        ("[inner]\nspeed_mps = 0", "'inner.speed_mps' = 0.0 is out of range [0.1, 5]"),
        ("homes = [[1, 2, 3]]", "'homes[0]' must have 2 elements"),
        ('count = 5\ncolour = "blue"', "blue allows at most 4"),
        ("count = ", "not valid TOML"),
        ("[inner]\nspeed_mps = nan", "'inner.speed_mps' = nan is not a finite number"),
        ("[inner]\nspeed_mps = inf", "'inner.speed_mps' = inf is not a finite number"),
        ("optional = -inf", "'optional' = -inf is not a finite number"),
        ("homes = [[1, nan]]", "'homes[0][1]' = nan is not a finite number"),
    ],
)
def test_errors_name_file_and_key(tmp_path, text, fragment):
    p = tmp_path / "bad.toml"
    p.write_text(text)
    with pytest.raises(ConfigError) as exc:
        load_config(p, Outer)
    msg = str(exc.value)
    assert msg.startswith(str(p)) and fragment in msg, msg
    assert "\n" not in msg


def test_extends_merges_tables(tmp_path):
    (tmp_path / "base.toml").write_text('count = 4\n[inner]\nspeed_mps = 3\nmode = "gusty"\n')
    (tmp_path / "child.toml").write_text('extends = "base.toml"\n[inner]\nspeed_mps = 1.5\n')
    cfg = load_config(tmp_path / "child.toml", Outer)
    assert cfg.count == 4 and cfg.inner.speed_mps == 1.5 and cfg.inner.mode == "gusty"


def test_extends_cycle_and_missing_file(tmp_path):
    (tmp_path / "a.toml").write_text('extends = "b.toml"\n')
    (tmp_path / "b.toml").write_text('extends = "a.toml"\n')
    with pytest.raises(ConfigError, match="cycle"):
        load_config(tmp_path / "a.toml", Outer)
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "nope.toml", Outer)


def test_overrides_and_frozen():
    cfg = from_dict({"inner": {"speed_mps": 4.0}}, Outer, source="cli")
    assert cfg.inner.speed_mps == 4.0
    with pytest.raises(AttributeError):
        cfg.count = 3  # type: ignore[misc]


@dataclass(frozen=True)
class Unbounded:
    limit: float = spec(1.0, lo=0.0, allow_inf=True)


def test_nan_is_refused_even_where_inf_is_allowed():
    assert from_dict({"limit": float("inf")}, Unbounded).limit == float("inf")
    with pytest.raises(ConfigError, match=r"^cli: 'limit' = nan is not a finite number$"):
        from_dict({"limit": float("nan")}, Unbounded, source="cli")
