"""Mutual TLS for the bus: a private CA, one certificate per identity, and Zenoh's settings.

Off-box, user and password alone would travel over plain TCP; with ``tls/``
endpoints every link is encrypted and both ends prove who they are with a
certificate of the stack's own CA. The router's access control
(:func:`shared.trust.access_control`) then matches each session by its
certificate's common name, which is the identity's name, as well as by its
user name.

Choices, and why:

* **ECDSA P-256** keys and signatures (SHA-256): what Zenoh's rustls (ring
  provider, TLS 1.3 only once mTLS is on) and webpki verify everywhere;
  Ed25519 works with recent rustls too but is rarer in other TLS stacks that
  may have to read the same files.
* **The CA's private key is thrown away** once every certificate is signed:
  the folder is copied to each host, and whoever held that key could mint a
  certificate for any name, ``supervisor`` included. The price is that an
  identity cannot be added later: make a new folder (``pvonav keys``), which
  is also how certificates are renewed or revoked wholesale.
* **Every certificate serves both ends**: its SubjectAlternativeName lists
  every host given (IP addresses as IP addresses, names as DNS names) and its
  extended key usage is both serverAuth and clientAuth, so any identity, the
  router included, may listen (a peer does) or connect. Zenoh checks the
  host of a ``tls/`` endpoint against the SAN (``verify_name_on_connect``),
  never against the common name. Zenoh 1.10 cannot check an IPv6 literal
  (``tls/[::1]:7447`` fails with "invalid dns name"): reach an IPv6 host by
  a DNS name given in ``hosts``.
* **Valid for one year** (:data:`VALIDITY`), backdated by
  :data:`CLOCK_SKEW` so that a host whose clock is a little behind accepts
  them at once. A router closes a link once the certificates it was opened
  with expire (Zenoh's ``close_link_on_expiration``), so an expired identity
  cannot keep a link it opened while it was still valid.

Layout (inside a credentials folder, ``DIR/tls``)::

    tls/                 0700
      ca.pem             the CA's certificate (public; no key)
      <identity>.pem     that identity's certificate (public)
      <identity>.key     its private key, PKCS#8 PEM (0600)
"""

from __future__ import annotations

import datetime
import ipaddress
import os
import re
import secrets
from collections.abc import Iterable
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.hazmat.primitives.serialization import (
    Encoding,
    NoEncryption,
    PrivateFormat,
)
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

__all__ = [
    "CA_FILE",
    "CLOCK_SKEW",
    "VALIDITY",
    "make_tls",
    "tls_settings",
]

CA_FILE = "ca.pem"
VALIDITY = datetime.timedelta(days=365)
"""How long the CA and every certificate are valid from the moment they are made."""
CLOCK_SKEW = datetime.timedelta(hours=1)
"""How far back ``not_valid_before`` is set, for hosts whose clock is a little behind."""

_TLS = "transport/link/tls"
# A file-name-safe common name: the identity names of shared.trust, and nothing that could
# step out of the folder or read as a hidden file.
_IDENTITY = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.-]{0,63}$")
_DNS_LABEL = re.compile(r"^(?!-)[A-Za-z0-9-]{1,63}(?<!-)$")


def _host_name(host: str) -> x509.GeneralName:
    """The SAN entry for ``host``: an IP address for an IP literal, else a DNS name."""
    literal = host[1:-1] if host.startswith("[") and host.endswith("]") else host
    try:
        return x509.IPAddress(ipaddress.ip_address(literal))
    except ValueError:
        pass
    labels = host.removesuffix(".").split(".")
    if len(host) > 253 or not all(_DNS_LABEL.match(label) for label in labels):
        raise ValueError(f"TLS host {host!r}: neither an IP address nor a DNS name")
    return x509.DNSName(host.removesuffix(".").lower())


def _write(path: Path, data: bytes, *, mode: int) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, mode)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    path.chmod(mode)


def make_tls(folder: Path, *, identities: Iterable[str], hosts: Iterable[str]) -> None:
    """Make a CA and, for each identity, a key and a certificate, into ``folder``.

    Each certificate has the identity as its common name, every host of
    ``hosts`` as a SubjectAlternativeName, serverAuth and clientAuth as
    extended key usage, and is valid for :data:`VALIDITY` (one year). The CA
    signs them and its private key is then dropped: only ``ca.pem`` is
    written. ``folder`` is created 0700; keys are written 0600.

    Args:
        folder: where the files go; it must not exist or be empty.
        identities: the common names, one certificate each.
        hosts: the addresses or DNS names the TLS listeners are reached at.

    Raises:
        ValueError: an empty or non-empty ``folder``, a name that is not a
            safe file name (or is ``ca``), a duplicate, no identity, no host,
            or a host that is neither an IP address nor a DNS name.
    """
    names = list(identities)
    host_list = list(hosts)
    if not names:
        raise ValueError(f"{folder}: no identity to make a certificate for")
    for name in names:
        if not _IDENTITY.match(name) or f"{name}.pem" == CA_FILE:
            raise ValueError(f"{folder}: {name!r} cannot be a certificate's name and file name")
    if len(set(names)) != len(names):
        raise ValueError(f"{folder}: identities repeated in {names}")
    if not host_list:
        raise ValueError(f"{folder}: no TLS host; give the addresses the router is reached at")
    alt_names = x509.SubjectAlternativeName([_host_name(host) for host in host_list])
    if folder.exists() and (not folder.is_dir() or any(folder.iterdir())):
        raise ValueError(f"{folder}: not empty; TLS files go into a new folder")
    folder.mkdir(mode=0o700, parents=True, exist_ok=True)
    folder.chmod(0o700)

    now = datetime.datetime.now(datetime.UTC)
    not_before, not_after = now - CLOCK_SKEW, now + VALIDITY
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = x509.Name(
        [
            x509.NameAttribute(NameOID.ORGANIZATION_NAME, "pvonav"),
            # Unique, so that the CAs of two folders are told apart in logs and errors.
            x509.NameAttribute(NameOID.COMMON_NAME, f"pvonav CA {secrets.token_hex(8)}"),
        ]
    )
    ca_ski = x509.SubjectKeyIdentifier.from_public_key(ca_key.public_key())
    ca_cert = (
        x509.CertificateBuilder()
        .subject_name(ca_name)
        .issuer_name(ca_name)
        .public_key(ca_key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(not_before)
        .not_valid_after(not_after)
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=False,
                content_commitment=False,
                key_encipherment=False,
                data_encipherment=False,
                key_agreement=False,
                key_cert_sign=True,
                crl_sign=True,
                encipher_only=False,
                decipher_only=False,
            ),
            critical=True,
        )
        .add_extension(ca_ski, critical=False)
        .sign(ca_key, hashes.SHA256())
    )
    ca_aki = x509.AuthorityKeyIdentifier.from_issuer_subject_key_identifier(ca_ski)
    for name in names:
        key = ec.generate_private_key(ec.SECP256R1())
        cert = (
            x509.CertificateBuilder()
            .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)]))
            .issuer_name(ca_name)
            .public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(not_before)
            .not_valid_after(not_after)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(
                x509.KeyUsage(
                    digital_signature=True,
                    content_commitment=False,
                    key_encipherment=False,
                    data_encipherment=False,
                    key_agreement=False,
                    key_cert_sign=False,
                    crl_sign=False,
                    encipher_only=False,
                    decipher_only=False,
                ),
                critical=True,
            )
            .add_extension(
                x509.ExtendedKeyUsage(
                    [ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]
                ),
                critical=False,
            )
            .add_extension(alt_names, critical=False)
            .add_extension(
                x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False
            )
            .add_extension(ca_aki, critical=False)
            .sign(ca_key, hashes.SHA256())
        )
        key_pem = key.private_bytes(Encoding.PEM, PrivateFormat.PKCS8, NoEncryption())
        _write(folder / f"{name}.key", key_pem, mode=0o600)
        _write(folder / f"{name}.pem", cert.public_bytes(Encoding.PEM), mode=0o644)
    _write(folder / CA_FILE, ca_cert.public_bytes(Encoding.PEM), mode=0o644)


def tls_settings(ca: Path, cert: Path, key: Path, *, router: bool) -> list[tuple[str, object]]:
    """The Zenoh 1.x settings for mutual TLS with ``cert`` and ``key`` under the CA ``ca``.

    The same certificate is offered when listening (a router, or a peer that
    listens on ``tls/``) and when connecting; with ``enable_mtls`` a listener
    demands a client certificate of ``ca`` and a connector presents its own.
    ``verify_name_on_connect`` checks the endpoint's host against the
    server's SubjectAlternativeName. Zenoh applies all of these to ``tls/``
    endpoints only; a ``tcp/`` endpoint stays plain.

    Args:
        ca: the CA certificate (``ca.pem``).
        cert: this identity's certificate.
        key: its private key (must not be readable by others).
        router: a router also closes each link when the certificate behind
            it expires.

    Returns:
        ``(key, value)`` pairs for ``zenoh.Config.insert_json5`` (values to
        be JSON-encoded).

    Raises:
        ValueError: a file is missing, or the key is readable by others,
            naming the file.
    """
    for path in (ca, cert, key):
        if not path.is_file():
            raise ValueError(f"{path}: missing (the TLS files of a credentials folder)")
    if key.stat().st_mode & 0o077:
        raise ValueError(f"{key}: private key readable by others; chmod 600 it")
    ca_file, cert_file, key_file = (str(path.absolute()) for path in (ca, cert, key))
    settings: list[tuple[str, object]] = [
        (f"{_TLS}/root_ca_certificate", ca_file),
        (f"{_TLS}/listen_certificate", cert_file),
        (f"{_TLS}/listen_private_key", key_file),
        (f"{_TLS}/connect_certificate", cert_file),
        (f"{_TLS}/connect_private_key", key_file),
        (f"{_TLS}/enable_mtls", True),
        (f"{_TLS}/verify_name_on_connect", True),
    ]
    if router:
        settings.append((f"{_TLS}/close_link_on_expiration", True))
    return settings
