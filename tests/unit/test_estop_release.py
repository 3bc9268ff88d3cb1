"""Signed e-stop releases are accepted fresh and once: a sniffed one cannot be replayed."""

from __future__ import annotations

import pytest

from services.supervisor.release import ReleaseGuard
from shared.auth import new_nonce
from shared.clock import NS_PER_S
from shared.messages import EStop, decode, encode

T0 = 1_800_000_000 * NS_PER_S


def release(*, stamp_ns: int, nonce: str | None = None, seq: int = 0) -> EStop:
    return EStop(
        seq=seq,
        stamp_ns=stamp_ns,
        engaged=False,
        source="test",
        nonce=new_nonce() if nonce is None else nonce,
    )


def test_a_fresh_release_is_accepted_once() -> None:
    guard = ReleaseGuard(max_stamp_age_s=0.3)
    message = release(stamp_ns=T0)
    assert guard.check(message, wall_ns=T0 + 10_000_000) is None
    # The same message again, still fresh: a replay.
    assert "replayed" in (guard.check(message, wall_ns=T0 + 20_000_000) or "")
    # A new one from the same tool (its next repeat) is accepted.
    assert guard.check(release(stamp_ns=T0 + 200_000_000, seq=1), wall_ns=T0 + 210_000_000) is None


@pytest.mark.parametrize("later_s", [0.31, 14.0, 34.0])
def test_a_release_replayed_later_is_stale(later_s: float) -> None:
    guard = ReleaseGuard(max_stamp_age_s=0.3)
    sniffed = release(stamp_ns=T0)
    assert guard.check(sniffed, wall_ns=T0) is None
    refused = guard.check(sniffed, wall_ns=T0 + round(later_s * NS_PER_S))
    assert refused is not None and "stale" in refused


def test_a_release_from_the_future_or_without_a_nonce_is_refused() -> None:
    guard = ReleaseGuard(max_stamp_age_s=0.3)
    assert "future" in (guard.check(release(stamp_ns=T0 + NS_PER_S), wall_ns=T0) or "")
    assert "nonce" in (guard.check(release(stamp_ns=T0, nonce=""), wall_ns=T0) or "")


def test_nonces_are_forgotten_once_they_could_not_be_fresh() -> None:
    guard = ReleaseGuard(max_stamp_age_s=0.3)
    for i in range(1000):  # a release tool repeating every 10 ms for 10 s
        now = T0 + i * 10_000_000
        assert guard.check(release(stamp_ns=now, seq=i), wall_ns=now) is None
    assert guard.remembered <= 61  # 0.6 s of them


def test_an_engage_is_not_a_release() -> None:
    engage = EStop(seq=0, stamp_ns=T0, engaged=True, source="t")
    with pytest.raises(ValueError, match="engage"):
        ReleaseGuard(max_stamp_age_s=0.3).check(engage, wall_ns=T0)


def test_the_nonce_travels() -> None:
    message = release(stamp_ns=T0)
    assert decode(EStop, encode(message)).nonce == message.nonce
    assert len(message.nonce) == 32
