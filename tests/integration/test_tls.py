"""Mutual TLS on the bus: the files :func:`shared.tls.make_tls` writes, and real Zenoh sessions.

A router session listens on ``tls/127.0.0.1:<free port>`` with the settings
of :func:`shared.trust.zenoh_settings` (mTLS, the users dictionary and the
default-deny ACL, which also matches each session by its certificate's common
name); clients join it with an identity's certificate, with none, with one of
another CA, over plain TCP, or to a router whose certificate names another host.
Multicast scouting is off, every session is closed in ``finally``, and every
wait is bounded by ``DEADLINE_S``: a put that must not be delivered is followed
by an allowed marker on the same link, and the test waits for the marker, not
for a while (only a session that may do nothing at all has no marker and
watches for one second).
"""

from __future__ import annotations

import contextlib
import datetime
import ipaddress
import json
import queue
import stat
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import cast

import pytest
import zenoh
from cryptography import x509
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.hazmat.primitives.serialization import load_pem_private_key
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from shared.keys import Keys
from shared.tls import VALIDITY, make_tls, tls_settings
from shared.trust import (
    IDENTITIES,
    access_control,
    load_credentials,
    make_credentials,
    zenoh_settings,
)

from .conftest import DEADLINE_S, free_port

pytestmark = pytest.mark.integration

Settings = Iterable[tuple[str, object]]


def _config(
    mode: str, *, listen: Iterable[str] = (), connect: Iterable[str] = (), settings: Settings = ()
) -> zenoh.Config:
    """A Zenoh config from Zenoh's defaults: ``mode``, endpoints, no multicast, bounded connect."""
    config = zenoh.Config()
    pairs: list[tuple[str, object]] = [
        ("mode", mode),
        ("listen/endpoints", list(listen)),
        ("connect/endpoints", list(connect)),
        ("scouting/multicast/enabled", False),
        ("scouting/gossip/enabled", False),
        # One try: a client the router refuses fails at once (zenoh.open raises), not after
        # retries; Zenoh bounds the try itself (TLS handshake, session open).
        ("connect/timeout_ms", 0),
        ("connect/exit_on_failure", True),
        *settings,
    ]
    for key, value in pairs:
        config.insert_json5(key, json.dumps(value))
    return config


def _password(creds: Path, identity: str) -> Settings:
    password = load_credentials(creds, identity).password
    return [("transport/auth/usrpwd/user", identity), ("transport/auth/usrpwd/password", password)]


def _refused(config: zenoh.Config) -> None:
    """``zenoh.open(config)`` raises (a session that opens anyway is closed, and fails the test)."""
    with pytest.raises(zenoh.ZError):
        session = zenoh.open(config)
        session.close()


@dataclass(frozen=True, slots=True)
class Router:
    session: zenoh.Session
    endpoint: str
    creds: Path
    keys: Keys

    def client(self, identity: str, *, endpoint: str | None = None) -> zenoh.Config:
        """The config of a client joining as ``identity``, as the services build it."""
        credentials = load_credentials(self.creds, identity)
        settings = zenoh_settings(credentials, keys=self.keys, router=False)
        return _config("client", connect=[endpoint or self.endpoint], settings=settings)


@pytest.fixture
def creds(tmp_path: Path) -> Path:
    return make_credentials(tmp_path / "creds", tls_hosts=["127.0.0.1"])


@contextlib.contextmanager
def _router(creds: Path, keys: Keys, *, only_certificates: bool = False) -> Iterator[Router]:
    """A router session on a free ``tls/`` loopback port with the stack's router settings.

    With ``only_certificates`` its ACL is :func:`access_control`'s rules and policies for
    the ``cert-<identity>`` subjects, each matching the common name alone: a session's
    rights then come from its certificate only.
    """
    endpoint = f"tls/127.0.0.1:{free_port()}"
    settings = list(zenoh_settings(load_credentials(creds, "router"), keys=keys, router=True))
    if only_certificates:
        acl = access_control(keys, tls=True)
        acl["subjects"] = [{"id": f"cert-{n}", "cert_common_names": [n]} for n in IDENTITIES]
        for policy in cast("list[dict[str, list[str]]]", acl["policies"]):
            policy["subjects"] = [
                n for n in policy["subjects"] if n.startswith("cert-") and n != "cert-router-link"
            ]
        settings = [(k, acl if k == "access_control" else v) for k, v in settings]
    session = zenoh.open(_config("router", listen=[endpoint], settings=settings))
    try:
        yield Router(session=session, endpoint=endpoint, creds=creds, keys=keys)
    finally:
        session.close()


@pytest.fixture
def router(creds: Path, keys: Keys) -> Iterator[Router]:
    with _router(creds, keys) as opened:
        yield opened


# --- the files ---------------------------------------------------------------------------


def _mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def test_make_tls_writes_a_ca_certificate_and_a_key_and_certificate_per_identity(
    tmp_path: Path,
) -> None:
    folder = tmp_path / "tls"
    hosts = ["127.0.0.1", "robot.local", "::1", "Base-Station.example"]
    make_tls(folder, identities=["router", "pvo_planner"], hosts=hosts)

    assert _mode(folder) == 0o700
    names = sorted(p.name for p in folder.iterdir())
    # The CA's private key is not kept: ca.pem is the only CA file, and it holds no key.
    assert names == ["ca.pem", "pvo_planner.key", "pvo_planner.pem", "router.key", "router.pem"]
    assert b"PRIVATE KEY" not in (folder / "ca.pem").read_bytes()
    ca = x509.load_pem_x509_certificate((folder / "ca.pem").read_bytes())
    constraints = ca.extensions.get_extension_for_class(x509.BasicConstraints).value
    assert constraints.ca and constraints.path_length == 0
    assert ca.extensions.get_extension_for_class(x509.KeyUsage).value.key_cert_sign

    for identity in ("router", "pvo_planner"):
        key_file, cert_file = folder / f"{identity}.key", folder / f"{identity}.pem"
        assert _mode(key_file) == 0o600
        assert key_file.read_bytes().startswith(b"-----BEGIN PRIVATE KEY-----")  # PKCS#8
        key = load_pem_private_key(key_file.read_bytes(), password=None)
        assert isinstance(key, ec.EllipticCurvePrivateKey) and key.curve.name == "secp256r1"
        cert = x509.load_pem_x509_certificate(cert_file.read_bytes())
        assert cert.public_key() == key.public_key()
        cert.verify_directly_issued_by(ca)
        common_names = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
        assert [a.value for a in common_names] == [identity]
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        assert san.get_values_for_type(x509.IPAddress) == [
            ipaddress.ip_address("127.0.0.1"),
            ipaddress.ip_address("::1"),
        ]
        assert san.get_values_for_type(x509.DNSName) == ["robot.local", "base-station.example"]
        usage = cert.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
        assert set(usage) == {ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH}
        assert not cert.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
        now = datetime.datetime.now(datetime.UTC)
        assert cert.not_valid_before_utc <= now < cert.not_valid_after_utc
        assert abs(cert.not_valid_after_utc - now - VALIDITY) < datetime.timedelta(minutes=1)


def test_make_credentials_puts_every_identity_s_certificate_into_tls(creds: Path) -> None:
    for identity in IDENTITIES:
        tls = load_credentials(creds, identity).tls_files()
        assert tls == (
            creds / "tls" / "ca.pem",
            creds / "tls" / f"{identity}.pem",
            creds / "tls" / f"{identity}.key",
        )


@pytest.mark.parametrize(
    ("identities", "hosts", "problem"),
    [
        (["router"], [], "no TLS host"),
        ([], ["127.0.0.1"], "no identity"),
        (["ca"], ["127.0.0.1"], "cannot be a certificate's name"),
        (["../x"], ["127.0.0.1"], "cannot be a certificate's name"),
        (["router", "router"], ["127.0.0.1"], "repeated"),
        (["router"], ["bad host!"], "neither an IP address nor a DNS name"),
        (["router"], ["-x.example"], "neither an IP address nor a DNS name"),
    ],
)
def test_make_tls_refuses_bad_input(
    tmp_path: Path, identities: list[str], hosts: list[str], problem: str
) -> None:
    with pytest.raises(ValueError, match=problem):
        make_tls(tmp_path / "tls", identities=identities, hosts=hosts)
    assert not (tmp_path / "tls").exists()  # nothing written


def test_make_tls_refuses_a_non_empty_folder(tmp_path: Path) -> None:
    (tmp_path / "ca.pem").write_text("an older CA")
    with pytest.raises(ValueError, match=f"{tmp_path}: not empty"):
        make_tls(tmp_path, identities=["router"], hosts=["127.0.0.1"])
    assert (tmp_path / "ca.pem").read_text() == "an older CA"


def test_tls_settings_are_zenoh_s_mtls_keys(creds: Path) -> None:
    ca, cert, key = (
        creds / "tls" / "ca.pem",
        creds / "tls" / "router.pem",
        creds / "tls" / "router.key",
    )
    client = dict(tls_settings(ca, cert, key, router=False))
    assert client == {
        "transport/link/tls/root_ca_certificate": str(ca),
        "transport/link/tls/listen_certificate": str(cert),
        "transport/link/tls/listen_private_key": str(key),
        "transport/link/tls/connect_certificate": str(cert),
        "transport/link/tls/connect_private_key": str(key),
        "transport/link/tls/enable_mtls": True,
        "transport/link/tls/verify_name_on_connect": True,
    }
    routed = dict(tls_settings(ca, cert, key, router=True))
    assert routed == {**client, "transport/link/tls/close_link_on_expiration": True}
    # Zenoh 1.x takes every one of them (an unknown key raises).
    config = _config("router", settings=routed.items())
    tls = json.loads(config.get_json("transport/link/tls"))
    assert tls["enable_mtls"] is True and tls["root_ca_certificate"] == str(ca)


def test_tls_settings_refuse_a_missing_file_or_an_exposed_key(creds: Path) -> None:
    ca, cert, key = (
        creds / "tls" / "ca.pem",
        creds / "tls" / "router.pem",
        creds / "tls" / "router.key",
    )
    with pytest.raises(ValueError, match=f"{creds / 'tls' / 'nobody.pem'}: missing"):
        tls_settings(ca, creds / "tls" / "nobody.pem", key, router=False)
    key.chmod(0o640)
    with pytest.raises(ValueError, match=f"{key}: private key readable by others"):
        tls_settings(ca, cert, key, router=False)


# --- real sessions -----------------------------------------------------------------------


def _heard(received: queue.Queue[tuple[str, bytes]], *, until: bytes) -> list[tuple[str, bytes]]:
    """Every sample received up to and including the first whose payload is ``until``."""
    out: list[tuple[str, bytes]] = []
    while True:
        sample = received.get(timeout=DEADLINE_S)
        out.append(sample)
        if sample[1] == until:
            return out


def test_a_client_with_its_certificate_puts_its_keys_and_no_other(router: Router) -> None:
    keys = router.keys
    received: queue.Queue[tuple[str, bytes]] = queue.Queue()
    observer = zenoh.open(router.client("observer"))
    try:
        subscriber = observer.declare_subscriber(
            keys.all, lambda s: received.put((str(s.key_expr), s.payload.to_bytes()))
        )
        planner = zenoh.open(router.client("pvo_planner"))
        try:
            # The planner's proposal reaches the observer through the router, once the
            # observer's subscription has reached the router: put until one arrives.
            for _ in range(int(DEADLINE_S / 0.01)):
                planner.put(keys.proposal, b"route")
                try:
                    if received.get(timeout=0.01) == (keys.proposal, b"route"):
                        break
                except queue.Empty:
                    pass
            else:
                pytest.fail("the planner's proposal never reached the observer")
            # Its cmd_vel is dropped by the router's ACL; the proposal after it still arrives.
            planner.put(keys.cmd_vel, b"forbidden")
            planner.put(keys.proposal, b"marker")
            heard = _heard(received, until=b"marker")
            assert (keys.cmd_vel, b"forbidden") not in heard
            assert heard[-1] == (keys.proposal, b"marker")
        finally:
            planner.close()
        subscriber.undeclare()
    finally:
        observer.close()


def _certificate(router: Router, identity: str) -> Settings:
    tls = router.creds / "tls"
    return tls_settings(
        tls / "ca.pem", tls / f"{identity}.pem", tls / f"{identity}.key", router=False
    )


def _delivered(router: Router, settings: Settings, *, marker: str, checks: list[str]) -> set[str]:
    """Which of ``checks`` a client with ``settings`` gets through to the router's subscriber.

    The client puts on ``marker`` (a key it may put) until one arrives, then once on each
    of ``checks``, then the marker again: the router handles one link's messages in order,
    so once the last marker arrives, a check that has not is not coming.
    """
    received: queue.Queue[tuple[str, bytes]] = queue.Queue()
    subscriber = router.session.declare_subscriber(
        router.keys.all, lambda s: received.put((str(s.key_expr), s.payload.to_bytes()))
    )
    try:
        client = zenoh.open(_config("client", connect=[router.endpoint], settings=settings))
        try:
            for _ in range(int(DEADLINE_S / 0.01)):
                client.put(marker, b"warm-up")
                try:
                    if received.get(timeout=0.01) == (marker, b"warm-up"):
                        break
                except queue.Empty:
                    pass
            else:
                pytest.fail(f"the client's put on {marker} never reached the router")
            for key in checks:
                client.put(key, b"check")
            client.put(marker, b"marker")
            heard = _heard(received, until=b"marker")
            return {key for key, payload in heard if payload == b"check"}
        finally:
            client.close()
    finally:
        subscriber.undeclare()


def test_the_acl_matches_the_certificate_s_common_name(creds: Path, keys: Keys) -> None:
    # Rights by certificate alone, so a password of another identity changes nothing: what
    # passes is what the certificate's common name (as Zenoh reads it) is allowed.
    with _router(creds, keys, only_certificates=True) as router:
        planner = [*_certificate(router, "pvo_planner"), *_password(creds, "operator")]
        checks = [keys.goal, keys.cmd_vel]
        assert _delivered(router, planner, marker=keys.proposal, checks=checks) == set()
        operator = [*_certificate(router, "operator"), *_password(creds, "pvo_planner")]
        checks = [keys.proposal, keys.cmd_vel]
        assert _delivered(router, operator, marker=keys.goal, checks=checks) == set()


def test_a_certificate_and_a_password_of_different_identities_grant_nothing(
    router: Router,
) -> None:
    keys = router.keys
    received: queue.Queue[str] = queue.Queue()
    subscriber = router.session.declare_subscriber(
        keys.all, lambda s: received.put(str(s.key_expr))
    )
    mixed = [*_certificate(router, "pvo_planner"), *_password(router.creds, "operator")]
    try:
        client = zenoh.open(_config("client", connect=[router.endpoint], settings=mixed))
        try:
            # Nothing this session does is allowed, so there is no marker to wait for: it
            # puts for a second (an allowed put arrives within milliseconds) and nothing may
            # arrive.
            for _ in range(100):
                client.put(keys.goal, b"goal")
                client.put(keys.proposal, b"proposal")
                with contextlib.suppress(queue.Empty):
                    pytest.fail(f"{received.get(timeout=0.01)} got through")
        finally:
            client.close()
    finally:
        subscriber.undeclare()


def test_a_client_without_a_certificate_cannot_open_a_session(router: Router) -> None:
    # Plain TLS: it checks the router's certificate against the CA but presents none,
    # with the right password; the router demands a client certificate.
    settings = [
        ("transport/link/tls/root_ca_certificate", str(router.creds / "tls" / "ca.pem")),
        ("transport/link/tls/verify_name_on_connect", True),
        *_password(router.creds, "pvo_planner"),
    ]
    _refused(_config("client", connect=[router.endpoint], settings=settings))


def test_a_client_with_a_certificate_of_another_ca_cannot_open_a_session(
    router: Router, tmp_path: Path
) -> None:
    other = tmp_path / "other"
    make_tls(other, identities=["pvo_planner"], hosts=["127.0.0.1"])
    own = router.creds / "tls"
    password = _password(router.creds, "pvo_planner")
    # It trusts the stack's CA (so it accepts the router) and has the right password,
    # but its certificate (same common name) is of another CA: the router refuses it.
    foreign_cert = tls_settings(
        own / "ca.pem", other / "pvo_planner.pem", other / "pvo_planner.key", router=False
    )
    _refused(_config("client", connect=[router.endpoint], settings=[*foreign_cert, *password]))
    # Trusting only the other CA, it refuses the stack's router.
    foreign_all = tls_settings(
        other / "ca.pem", other / "pvo_planner.pem", other / "pvo_planner.key", router=False
    )
    _refused(_config("client", connect=[router.endpoint], settings=[*foreign_all, *password]))


def test_a_plain_tcp_client_cannot_talk_to_the_tls_endpoint(router: Router) -> None:
    tcp = "tcp/" + router.endpoint.removeprefix("tls/")
    _refused(router.client("pvo_planner", endpoint=tcp))


def test_a_router_whose_certificate_does_not_name_the_host_is_refused(
    tmp_path: Path, keys: Keys
) -> None:
    creds = make_credentials(tmp_path / "creds", tls_hosts=["robot.invalid"])
    endpoint = f"tls/127.0.0.1:{free_port()}"
    settings = zenoh_settings(load_credentials(creds, "router"), keys=keys, router=True)
    session = zenoh.open(_config("router", listen=[endpoint], settings=settings))
    try:
        planner = zenoh_settings(load_credentials(creds, "pvo_planner"), keys=keys, router=False)
        _refused(_config("client", connect=[endpoint], settings=planner))
        # The same client without the name check opens: the name was the only problem.
        unchecked = [*planner, ("transport/link/tls/verify_name_on_connect", False)]
        zenoh.open(_config("client", connect=[endpoint], settings=unchecked)).close()
    finally:
        session.close()
