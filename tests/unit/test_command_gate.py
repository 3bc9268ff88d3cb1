from __future__ import annotations

import hashlib
import hmac
import threading

import pytest

from shared.auth import AuthError, CommandSigner
from shared.command_gate import (
    EPOCH_BYTES,
    HEADER_BYTES,
    MAGIC,
    MAX_RETIRED_EPOCHS,
    CommandGate,
    CommandSealer,
    CommandVerifier,
    split_sealed,
)
from shared.messages import CodecError, Twist, encode

KEY = b"k" * 32
KEY_EXPR = "pvonav/r0/control/cmd_vel"
T0 = 1_700_000_000_000_000_000
MS = 1_000_000


def twist(seq: int, *, stamp_ns: int = T0, frame: str = "odom", vy: float = 0.5) -> bytes:
    return encode(
        Twist(seq=seq, stamp_ns=stamp_ns, frame_id=frame, linear_mps=(0.0, vy, 0.0),
              angular_radps=(0.0, 0.0, 0.0), source_seq=seq, scan_seq=seq, braking=False,
              reason="")
    )  # fmt: skip


def gate(**kwargs: object) -> CommandGate:
    options: dict[str, object] = {"key_expr": KEY_EXPR, "max_age_s": 0.5, **kwargs}
    return CommandGate(KEY, **options)  # type: ignore[arg-type]


def test_a_sealed_command_round_trips_in_the_documented_format() -> None:
    sealer = CommandSealer(KEY, key_expr=KEY_EXPR, epoch=b"E" * EPOCH_BYTES)
    payload = twist(0)
    sealed = sealer.seal(payload)
    assert sealer.epoch == b"E" * EPOCH_BYTES
    assert sealed[:4] == MAGIC == b"PVC2"
    assert sealed[4:12] == sealer.epoch
    assert sealed[HEADER_BYTES:] == payload and HEADER_BYTES == 44
    expected = hmac.digest(
        KEY, b"PVC2" + KEY_EXPR.encode() + b"\0" + sealer.epoch + payload, hashlib.sha256
    )
    assert sealed[12:44] == expected
    parts = split_sealed(sealed)
    assert (parts.epoch, parts.tag, parts.payload) == (sealer.epoch, expected, payload)
    assert CommandVerifier(KEY, key_expr=KEY_EXPR).open(sealed).payload == payload
    assert CommandVerifier(CommandSigner(KEY), key_expr=KEY_EXPR).open(sealed) == parts
    got = gate().check(sealed, wall_ns=T0)
    assert (got.seq, got.stamp_ns, got.linear_mps) == (0, T0, (0.0, 0.5, 0.0))


def test_each_sealer_draws_its_own_epoch() -> None:
    epochs = {CommandSealer(KEY, key_expr=KEY_EXPR).epoch for _ in range(50)}
    assert len(epochs) == 50 and all(len(e) == EPOCH_BYTES for e in epochs)
    with pytest.raises(ValueError, match="8 bytes"):
        CommandSealer(KEY, key_expr=KEY_EXPR, epoch=b"short")
    with pytest.raises(ValueError, match="at least 16"):
        CommandSealer(b"short", key_expr=KEY_EXPR)
    with pytest.raises(ValueError, match="key_expr"):
        CommandSealer(KEY, key_expr="")


def test_every_single_bit_flip_is_refused() -> None:
    sealed = CommandSealer(KEY, key_expr=KEY_EXPR).seal(twist(0))
    verifier = CommandVerifier(KEY, key_expr=KEY_EXPR)
    for bit in range(len(sealed) * 8):
        flipped = bytearray(sealed)
        flipped[bit // 8] ^= 1 << (bit % 8)
        with pytest.raises(AuthError):
            verifier.open(bytes(flipped))
        with pytest.raises(AuthError):
            gate().check(bytes(flipped), wall_ns=T0)


@pytest.mark.parametrize(
    ("tamper", "match"),
    [
        (lambda s: s[HEADER_BYTES:], "too short|magic"),  # the header stripped
        (lambda s: s[: HEADER_BYTES - 1], "too short"),  # truncated
        (lambda s: b"", "too short"),
        (lambda s: b"PVC1" + s[4:], "magic"),
        (lambda s: s[:12] + b"\0" * 32 + s[44:], "does not match"),  # forged tag
        (lambda s: s + b"\0", "does not match"),  # bytes appended
    ],
)
def test_malformed_or_forged_seals_are_refused(tamper, match) -> None:  # type: ignore[no-untyped-def]
    sealed = CommandSealer(KEY, key_expr=KEY_EXPR).seal(twist(0))
    with pytest.raises(AuthError, match=match):
        gate().check(tamper(sealed), wall_ns=T0)


def test_the_old_unsealed_format_is_refused() -> None:
    with pytest.raises(AuthError, match="magic"):
        gate().check(CommandSigner(KEY).sign(twist(0)), wall_ns=T0)


def test_a_wrong_key_is_refused() -> None:
    sealed = CommandSealer(b"x" * 32, key_expr=KEY_EXPR).seal(twist(0))
    with pytest.raises(AuthError, match="does not match"):
        gate().check(sealed, wall_ns=T0)


def test_a_command_sealed_for_another_robot_is_refused() -> None:
    sealed = CommandSealer(KEY, key_expr="pvonav/r1/control/cmd_vel").seal(twist(0))
    assert CommandVerifier(KEY, key_expr="pvonav/r1/control/cmd_vel").open(sealed)
    with pytest.raises(AuthError, match="does not match"):
        gate().check(sealed, wall_ns=T0)


def test_stale_and_future_commands_are_refused_and_change_nothing() -> None:
    sealer = CommandSealer(KEY, key_expr=KEY_EXPR)
    g = gate()
    with pytest.raises(CodecError, match=r"Twist\.stamp_ns: 501 ms old"):
        g.check(sealer.seal(twist(0, stamp_ns=T0 - 501 * MS)), wall_ns=T0)
    with pytest.raises(CodecError, match=r"Twist\.stamp_ns: 600 ms ahead"):
        g.check(sealer.seal(twist(1, stamp_ns=T0 + 600 * MS)), wall_ns=T0)
    assert g.epoch is None
    # Exactly at the limit is still fresh; refusals left the seq baseline alone.
    assert g.check(sealer.seal(twist(0, stamp_ns=T0 - 500 * MS)), wall_ns=T0).seq == 0


def test_frames_the_robot_does_not_take_are_refused() -> None:
    sealer = CommandSealer(KEY, key_expr=KEY_EXPR)
    with pytest.raises(CodecError, match=r"Twist\.frame_id: 'map'"):
        gate().check(sealer.seal(twist(0, frame="map")), wall_ns=T0)
    assert gate().check(sealer.seal(twist(1, frame="base_link")), wall_ns=T0).frame_id == (
        "base_link"
    )
    with pytest.raises(CodecError, match=r"Twist\.frame_id: 'base_link'.*'odom'"):
        gate(frames=("odom",)).check(sealer.seal(twist(2, frame="base_link")), wall_ns=T0)


def test_a_sealed_payload_that_is_no_twist_is_refused() -> None:
    sealer = CommandSealer(KEY, key_expr=KEY_EXPR)
    with pytest.raises(CodecError):
        gate().check(sealer.seal(b"\x81\xa4type\xa4Junk"), wall_ns=T0)
    with pytest.raises(CodecError):
        gate().check(sealer.seal(b""), wall_ns=T0)


def test_seq_must_increase_within_an_epoch() -> None:
    sealer = CommandSealer(KEY, key_expr=KEY_EXPR)
    g = gate()
    first = sealer.seal(twist(5))
    g.check(first, wall_ns=T0)
    for replay in (first, sealer.seal(twist(5, stamp_ns=T0 + MS)), sealer.seal(twist(4))):
        with pytest.raises(CodecError, match=r"Twist\.seq: [45] not after 5"):
            g.check(replay, wall_ns=T0)
    assert g.check(sealer.seal(twist(9)), wall_ns=T0).seq == 9  # gaps are fine


def test_a_restarted_supervisor_is_taken_at_once_and_its_predecessor_is_refused() -> None:
    old = CommandSealer(KEY, key_expr=KEY_EXPR)
    g = gate()
    captured = [old.seal(twist(seq, stamp_ns=T0 + seq * MS)) for seq in range(200)]
    for command in captured:
        g.check(command, wall_ns=T0 + 200 * MS)
    new = CommandSealer(KEY, key_expr=KEY_EXPR)  # the supervisor restarted: seq from 0
    stamp = T0 + 300 * MS
    for seq in range(200):
        assert g.check(new.seal(twist(seq, stamp_ns=stamp + seq)), wall_ns=stamp).seq == seq
    assert g.epoch == new.epoch and g.retired_epochs == (old.epoch,)
    # Replays of the old supervisor's commands, even one never seen and newer: old epoch.
    for command in [*captured[-3:], old.seal(twist(10**6, stamp_ns=stamp + MS))]:
        with pytest.raises(CodecError, match="old epoch"):
            g.check(command, wall_ns=stamp)
    # And the new one's own replays: seq.
    with pytest.raises(CodecError, match=r"Twist\.seq"):
        g.check(new.seal(twist(3, stamp_ns=stamp + MS)), wall_ns=stamp)


def test_a_capture_from_an_unseen_epoch_with_an_older_stamp_is_refused() -> None:
    elsewhere = CommandSealer(KEY, key_expr=KEY_EXPR)  # a supervisor this robot never heard
    capture = elsewhere.seal(twist(0, stamp_ns=T0))
    current = CommandSealer(KEY, key_expr=KEY_EXPR)
    g = gate()
    g.check(current.seal(twist(7, stamp_ns=T0 + 100 * MS)), wall_ns=T0 + 100 * MS)
    with pytest.raises(CodecError, match=r"Twist\.stamp_ns: .* new epoch .* not after"):
        g.check(capture, wall_ns=T0 + 100 * MS)
    same_stamp = elsewhere.seal(twist(1, stamp_ns=T0 + 100 * MS))
    with pytest.raises(CodecError, match="not after"):
        g.check(same_stamp, wall_ns=T0 + 100 * MS)
    assert g.epoch == current.epoch and g.retired_epochs == ()  # nothing changed
    assert g.check(current.seal(twist(8, stamp_ns=T0 + 150 * MS)), wall_ns=T0 + 150 * MS)


def test_the_retired_epochs_stay_bounded() -> None:
    g = gate()
    sealers = []
    for i in range(10_000):
        sealer = CommandSealer(KEY, key_expr=KEY_EXPR, epoch=i.to_bytes(EPOCH_BYTES, "big"))
        g.check(sealer.seal(twist(0, stamp_ns=T0 + i)), wall_ns=T0)
        sealers.append(sealer)
    retired = g.retired_epochs
    assert len(retired) == MAX_RETIRED_EPOCHS
    assert retired == tuple(s.epoch for s in sealers[-MAX_RETIRED_EPOCHS - 1 : -1])
    assert g.epoch == sealers[-1].epoch
    with pytest.raises(CodecError, match="old epoch"):  # remembered
        g.check(sealers[-2].seal(twist(1, stamp_ns=T0 + 10**5)), wall_ns=T0)
    # Forgotten, but its commands are no newer than the newest accepted: still refused.
    with pytest.raises(CodecError, match="not after"):
        g.check(sealers[0].seal(twist(1, stamp_ns=T0 + 5)), wall_ns=T0)
    small = gate(max_retired_epochs=2)
    for i in range(5):
        sealer = CommandSealer(KEY, key_expr=KEY_EXPR)
        small.check(sealer.seal(twist(0, stamp_ns=T0 + i)), wall_ns=T0)
    assert len(small.retired_epochs) == 2


def test_concurrent_checks_accept_each_seq_once() -> None:
    sealer = CommandSealer(KEY, key_expr=KEY_EXPR)
    commands = [sealer.seal(twist(seq, stamp_ns=T0 + seq)) for seq in range(2000)]
    g = gate()
    accepted: list[int] = []
    lock = threading.Lock()

    def worker() -> None:
        for command in commands:  # every thread offers every command, as duplicates would
            try:
                seq = g.check(command, wall_ns=T0).seq
            except CodecError:
                continue
            with lock:
                accepted.append(seq)

    threads = [threading.Thread(target=worker) for _ in range(4)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert len(accepted) == len(set(accepted))  # no seq got through twice
    assert 1999 in accepted


def test_bad_gate_settings_are_refused() -> None:
    with pytest.raises(ValueError, match="max_age_s"):
        gate(max_age_s=0.0)
    with pytest.raises(ValueError, match="frames"):
        gate(frames=())
    with pytest.raises(ValueError, match="max_retired_epochs"):
        gate(max_retired_epochs=0)
