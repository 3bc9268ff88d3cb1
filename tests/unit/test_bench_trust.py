"""``pvonav bench --trust`` prints its table and writes every row to JSON."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from services.launcher.cli import main


def test_the_trust_benchmark_writes_a_row_per_message_kind(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "bench_trust.json"
    assert main(["bench", "--trust", "--repeats", "5", "--out", str(out)]) == 0
    table = capsys.readouterr().out
    rows = json.loads(out.read_text())["rows"]
    assert [r["message"] for r in rows] == [
        "grid 128x128x81",
        "grid 256x256x81",
        "scan 1081 beams",
        "proposal",
        "cmd_vel (HMAC, decode, checks)",
    ]
    for row in rows:
        assert row["message"] in table
        assert 0 < row["seal_us"] <= row["seal_p90_us"]
        assert 0 < row["open_us"] <= row["open_p90_us"]
    assert rows[0]["bytes"] == 128 * 128 * (4 + 81 + 2)
