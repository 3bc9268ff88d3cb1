"""The floor chain of ``pvonav bench --stack`` as real processes: four echoes under the
services' identities, through a stack's router, answering every scan.

A benchmark's run, made tiny (20 Hz, one measured second, small messages);
nothing is timed: the test checks that scans are answered, the sizes are the
ones asked, nothing was refused, and every process's CPU was read.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from services.launcher.bench_floor import bench_floor_rate
from shared.scenario import load_scenario

from .conftest import unique_prefix

pytestmark = pytest.mark.system


def test_the_floor_chain_answers_scans_at_the_sizes_asked(tmp_path: Path) -> None:
    sizes = {"scan": 500, "grid": 20_000, "proposal": 100, "cmd_vel": 80}
    result = bench_floor_rate(
        rate_hz=20.0,
        duration_s=1.0,
        payload_bytes=sizes,
        scenario=load_scenario("crossroad"),
        prefix=unique_prefix(),
        run_dir=tmp_path,
    )
    assert result.completed, result.problem
    assert result.latency_ms, "no scan answered"
    assert result.payload_bytes == {key: float(size) for key, size in sizes.items()}
    assert result.rejected == 0
    assert set(result.cpu_percent) == {
        "sensor_sim",
        "bof_estimator",
        "pvo_planner",
        "supervisor",
        "launcher",
    }
    assert all(value is not None for value in result.cpu_percent.values())
    for name in ("sensor_sim", "bof_estimator", "pvo_planner", "supervisor"):
        assert (tmp_path / f"{name}.log").is_file()
