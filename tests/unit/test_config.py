from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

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


@dataclass(frozen=True, slots=True, kw_only=True)
class Typed:
    timeout_s: float = 0.5
    count: int = 3
    flag: bool = False
    name: str = "x"
    mode: Literal["lockstep", "realtime"] = "lockstep"
    names: tuple[str, ...] = ()
    pair: tuple[float, float] = (0.0, 0.0)


@pytest.mark.parametrize(
    ("text", "problem"),
    [
        ("timeout_s = true", "timeout_s = true: must be a number, got a boolean"),
        ('timeout_s = "0.5"', 'timeout_s = "0.5": must be a number, got a string'),
        ("count = 2.5", "count = 2.5: must be an integer, got a float"),
        ("count = false", "count = false: must be an integer, got a boolean"),
        ("flag = 1", "flag = 1: must be a boolean, got an integer"),
        ("name = 3", "name = 3: must be a string, got an integer"),
        ('mode = "fast"', 'mode = "fast": must be one of "lockstep", "realtime"'),
        ('names = "a"', 'names = "a": must be an array of strings, got a string'),
        ("names = [1]", "names = [1]: must be an array of strings, got an integer at [0]"),
        ("pair = [1.0]", "pair = [1.0]: must be an array of 2 numbers, got 1"),
        (
            "pair = [1.0, true]",
            "pair = [1.0, true]: must be an array of 2 numbers, got a boolean at [1]",
        ),
    ],
)
def test_a_value_of_the_wrong_type_is_refused_with_the_field_and_the_type(
    tmp_path: Path, text: str, problem: str
) -> None:
    # TOML's `true` is not 1 second (the supervisor once loaded it as True).
    path = tmp_path / "c.toml"
    path.write_text(text + "\n")
    with pytest.raises(ConfigError) as info:
        load_config_file(Typed, path)
    assert str(info.value) == f"{path}: {problem}"


def test_integers_are_numbers_and_lists_are_tuples(tmp_path: Path) -> None:
    path = tmp_path / "c.toml"
    path.write_text('timeout_s = 1\npair = [1, 2]\nnames = ["a", "b"]\nmode = "realtime"\n')
    got = load_config_file(Typed, path)
    assert got == Typed(timeout_s=1.0, pair=(1.0, 2.0), names=("a", "b"), mode="realtime")
    assert isinstance(got.timeout_s, float) and isinstance(got.pair[0], float)


def test_every_service_loads_its_shipped_config_through_the_one_loader() -> None:
    from services.bof_estimator.config import EstimatorConfig
    from services.pvo_planner.config import PlannerConfig
    from services.ros2_bridge.config import BridgeConfig
    from services.sensor_sim.config import SensorSimConfig
    from services.supervisor.config import SupervisorConfig
    from shared.resources import deploy_dir

    for name, cls in [
        ("bof_estimator", EstimatorConfig),
        ("pvo_planner", PlannerConfig),
        ("ros2_bridge", BridgeConfig),
        ("sensor_sim", SensorSimConfig),
        ("supervisor", SupervisorConfig),
    ]:
        load_config_file(cls, deploy_dir("services", f"{name}.toml"))
