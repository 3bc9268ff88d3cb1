"""``pvonav bench --trust``: what sealing and checking cost per message.

Each row seals and opens one message size as the stack does: the Ed25519
envelope (:mod:`shared.envelope`) for a grid at 128 x 128 x 81 and 256 x 256
x 81 (the wire sizes: float32 occupancy, a byte per velocity bin, int16
labels), a scan of 1,081 beams, a proposal, and the cmd_vel seal and gate
(:mod:`shared.command_gate`, HMAC-SHA256). Payload bytes are random: the cost
depends on the size, not the content. Medians and p90 of ``--repeats``
timings each, in microseconds; JSON beside the table.
"""

from __future__ import annotations

import json
import os
import platform
import statistics
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from shared.command_gate import CommandGate, CommandSealer
from shared.envelope import Sealer, Verifier
from shared.messages import Twist, encode

__all__ = ["TrustRow", "run_trust_bench"]

KEY = "pvonav/r0/perception/grid"


def _grid_bytes(cells: int, bins: int = 81) -> int:
    return cells * cells * (4 + bins + 2)


SIZES: tuple[tuple[str, int], ...] = (
    ("grid 128x128x81", _grid_bytes(128)),
    ("grid 256x256x81", _grid_bytes(256)),
    ("scan 1081 beams", 1081 * 4 + 200),
    ("proposal", 300),
)


@dataclass(frozen=True, slots=True)
class TrustRow:
    """One message kind: its size and the medians (p90) of sealing and opening, in us."""

    message: str
    bytes: int
    seal_us: float
    seal_p90_us: float
    open_us: float
    open_p90_us: float


def _timings_us(fn: Callable[[], object], repeats: int) -> tuple[float, float]:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append((time.perf_counter() - start) * 1e6)
    times.sort()
    return statistics.median(times), times[min(len(times) - 1, int(0.9 * len(times)))]


def _envelope_row(name: str, size: int, repeats: int) -> TrustRow:
    key = Ed25519PrivateKey.generate()
    sealer = Sealer("bof_estimator", key)
    payload = os.urandom(size)
    sealed = [sealer.seal(KEY, payload) for _ in range(repeats)]
    verifier = Verifier({"bof_estimator": key.public_key()}, {KEY: frozenset({"bof_estimator"})})
    seal = _timings_us(lambda: sealer.seal(KEY, payload), repeats)
    queue = iter(sealed)
    opened = _timings_us(lambda: verifier.open(KEY, next(queue)), repeats)
    return TrustRow(name, size, seal[0], seal[1], opened[0], opened[1])


def _command_row(repeats: int) -> TrustRow:
    secret = os.urandom(32)
    key_expr = "pvonav/r0/control/cmd_vel"
    sealer = CommandSealer(secret, key_expr=key_expr)
    gate = CommandGate(secret, key_expr=key_expr, max_age_s=3600.0)

    def twist(seq: int) -> bytes:
        return encode(
            Twist(
                seq=seq,
                stamp_ns=time.time_ns(),
                frame_id="odom",
                linear_mps=(1.0, 0.5, 0.0),
                angular_radps=(0.0, 0.0, 0.0),
                source_seq=seq,
                scan_seq=seq,
                braking=False,
                reason="",
            )
        )

    payload = twist(0)
    seal = _timings_us(lambda: sealer.seal(payload), repeats)
    commands = iter([sealer.seal(twist(i)) for i in range(repeats)])
    checked = _timings_us(lambda: gate.check(next(commands), wall_ns=time.time_ns()), repeats)
    return TrustRow("cmd_vel (HMAC, decode, checks)", len(payload), *seal, *checked)


def format_table(rows: list[TrustRow]) -> str:
    head = f"{'message':<32} {'bytes':>10} {'seal us':>9} {'p90':>9} {'open us':>9} {'p90':>9}"
    lines = [head, "-" * len(head)]
    for r in rows:
        lines.append(
            f"{r.message:<32} {r.bytes:>10,} {r.seal_us:>9.1f} {r.seal_p90_us:>9.1f} "
            f"{r.open_us:>9.1f} {r.open_p90_us:>9.1f}"
        )
    return "\n".join(lines)


def run_trust_bench(*, out: Path, repeats: int) -> int:
    """Time every row, print the table, write ``out``; 0."""
    rows = [_envelope_row(name, size, repeats) for name, size in SIZES]
    rows.append(_command_row(repeats))
    print(format_table(rows))
    out.parent.mkdir(parents=True, exist_ok=True)
    document = {
        "machine": {"cpu_count": os.cpu_count(), "python": platform.python_version()},
        "repeats": repeats,
        "rows": [asdict(r) for r in rows],
    }
    out.write_text(json.dumps(document, indent=2) + "\n")
    print(f"wrote {out}")
    return 0
