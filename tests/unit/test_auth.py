from __future__ import annotations

import hashlib
import hmac
from pathlib import Path

import pytest

from shared.auth import AuthError, CommandSigner, load_key, new_key_file


def test_signed_payload_verifies_and_returns_the_payload() -> None:
    signer = CommandSigner(b"k" * 32)
    assert signer.verify(signer.sign(b"hello")) == b"hello"


@pytest.mark.parametrize(
    "tamper",
    [
        lambda s: s[:-1] + bytes([s[-1] ^ 1]),  # payload bit flip
        lambda s: bytes([s[0] ^ 1]) + s[1:],  # tag bit flip
        lambda s: s[32:],  # tag stripped
        lambda s: s[:10],  # truncated
        lambda s: b"",
    ],
)
def test_tampered_or_unsigned_commands_are_refused(tamper) -> None:  # type: ignore[no-untyped-def]
    signer = CommandSigner(b"k" * 32)
    with pytest.raises(AuthError):
        signer.verify(tamper(signer.sign(b"velocity command")))


def test_digest_is_the_keyed_hmac_and_checks_in_constant_time() -> None:
    # What shared.command_gate seals cmd_vel with; sign/verify stay the e-stop's format.
    signer = CommandSigner(b"k" * 32)
    tag = signer.digest(b"data")
    assert tag == hmac.digest(b"k" * 32, b"data", hashlib.sha256)
    assert signer.sign(b"data") == tag + b"data"
    assert signer.check_digest(tag, b"data")
    assert not signer.check_digest(tag, b"date")
    assert not CommandSigner(b"x" * 32).check_digest(tag, b"data")


def test_a_different_key_is_refused() -> None:
    signed = CommandSigner(b"a" * 32).sign(b"x")
    with pytest.raises(AuthError, match="signature"):
        CommandSigner(b"b" * 32).verify(signed)


def test_short_keys_are_refused() -> None:
    with pytest.raises(ValueError, match="at least 16"):
        CommandSigner(b"short")


def test_key_file_round_trip_is_owner_only(tmp_path: Path) -> None:
    path = tmp_path / "keys" / "cmd.key"
    key = new_key_file(path)
    assert load_key(path) == key
    assert path.stat().st_mode & 0o077 == 0


def test_malformed_key_file_names_the_path(tmp_path: Path) -> None:
    path = tmp_path / "bad.key"
    path.write_text("not hex")
    with pytest.raises(ValueError, match=r"bad\.key"):
        load_key(path)
