from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import pytest

from shared.config import ConfigError, load_config_file


@dataclass(frozen=True, slots=True, kw_only=True)
class Example:
    rate_hz: float = 10.0
    pair: tuple[float, float] = (0.0, 1.0)

    def __post_init__(self) -> None:
        if not 0.0 < self.rate_hz <= 100.0:
            raise ValueError(f"rate_hz must be in (0, 100], got {self.rate_hz}")


def test_defaults_file_then_overrides(tmp_path: Path) -> None:
    assert load_config_file(Example, None) == Example()
    path = tmp_path / "c.toml"
    path.write_text("rate_hz = 20.0\npair = [1.0, 2.0]\n")
    assert load_config_file(Example, path) == Example(rate_hz=20.0, pair=(1.0, 2.0))
    got = load_config_file(Example, path, overrides={"rate_hz": 5.0, "pair": None})
    assert got == Example(rate_hz=5.0, pair=(1.0, 2.0))


def test_unknown_key_names_the_file_and_the_key(tmp_path: Path) -> None:
    path = tmp_path / "c.toml"
    path.write_text("rate = 20.0\n")
    expected = r"c\.toml: unknown key\(s\) rate; allowed: pair, rate_hz"
    with pytest.raises(ConfigError, match=expected):
        load_config_file(Example, path)


def test_out_of_range_value_names_the_file_and_the_range(tmp_path: Path) -> None:
    path = tmp_path / "c.toml"
    path.write_text("rate_hz = 500.0\n")
    with pytest.raises(ConfigError, match=r"c\.toml: rate_hz must be in \(0, 100\], got 500"):
        load_config_file(Example, path)


def test_unreadable_and_malformed_files_are_refused(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="cannot read"):
        load_config_file(Example, tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("rate_hz = = 1\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config_file(Example, bad)


def test_toml_text_round_trips_a_scenario() -> None:
    import tomllib

    from shared.config import toml_text
    from shared.scenario import load_scenario, parse_scenario, scenario_to_dict

    data = scenario_to_dict(load_scenario("crossroad"))
    text = toml_text(data)
    assert tomllib.loads(text) == data
    original = load_scenario("crossroad")
    assert parse_scenario(tomllib.loads(text), source=original.source) == original
