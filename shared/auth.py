"""The shared command key: HMAC-SHA256 signatures made and checked with it.

The robot (the simulator, or a real motor driver behind the ROS bridge)
moves only on commands sealed by the supervisor with a key they share.
Zenoh's own TLS and access control protect the links; the signature also
protects against any other process on the same bus publishing on the
command key by mistake or on purpose.

:class:`CommandSigner` signs as ``tag (32 bytes) || payload``: the format
of a signed e-stop release (``pvonav release`` to the supervisor, which
also checks its nonce). Velocity commands (``cmd_vel``) use the sealed
format of :mod:`shared.command_gate`, built on :meth:`CommandSigner.digest`.
"""

from __future__ import annotations

import hashlib
import hmac
import secrets
from pathlib import Path

__all__ = [
    "NONCE_BYTES",
    "TAG_BYTES",
    "AuthError",
    "CommandSigner",
    "load_key",
    "new_key_file",
    "new_nonce",
]

TAG_BYTES = 32
MIN_KEY_BYTES = 16


class AuthError(ValueError):
    """A command whose signature is missing or wrong."""


class CommandSigner:
    """Signs and verifies payloads with one shared key."""

    __slots__ = ("_key",)

    def __init__(self, key: bytes) -> None:
        if len(key) < MIN_KEY_BYTES:
            raise ValueError(f"command key must be at least {MIN_KEY_BYTES} bytes, got {len(key)}")
        self._key = key

    def digest(self, data: bytes) -> bytes:
        """The HMAC-SHA256 of ``data`` with the key (``TAG_BYTES`` bytes)."""
        return hmac.digest(self._key, data, hashlib.sha256)

    def check_digest(self, tag: bytes, data: bytes) -> bool:
        """Whether ``tag`` is the HMAC-SHA256 of ``data`` with the key (constant time)."""
        return hmac.compare_digest(tag, self.digest(data))

    def sign(self, payload: bytes) -> bytes:
        return self.digest(payload) + payload

    def verify(self, signed: bytes) -> bytes:
        """Return the payload of a correctly signed message; raise :class:`AuthError` otherwise."""
        if len(signed) < TAG_BYTES:
            raise AuthError(f"signed command too short: {len(signed)} bytes")
        tag, payload = signed[:TAG_BYTES], signed[TAG_BYTES:]
        if not self.check_digest(tag, payload):
            raise AuthError("command signature does not match the shared key")
        return payload


def load_key(path: Path) -> bytes:
    """Read a key file (hex text); refuse a short or malformed one with the path in the error."""
    try:
        text = path.read_text().strip()
        key = bytes.fromhex(text)
    except (OSError, ValueError) as error:
        raise ValueError(f"{path}: cannot read a hex command key: {error}") from error
    if len(key) < MIN_KEY_BYTES:
        raise ValueError(f"{path}: command key must be at least {MIN_KEY_BYTES} bytes")
    return key


def new_key_file(path: Path) -> bytes:
    """Write a fresh random key readable by the owner only; return it."""
    key = secrets.token_bytes(32)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.touch(mode=0o600)
    path.chmod(0o600)
    path.write_text(key.hex() + "\n")
    return key


NONCE_BYTES = 16
"""Bytes of randomness in a message nonce (an e-stop's)."""


def new_nonce() -> str:
    """A random nonce, hex (``NONCE_BYTES`` bytes): what makes each e-stop message new."""
    return secrets.token_hex(NONCE_BYTES)
