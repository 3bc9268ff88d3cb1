"""Who may say what on the bus: identities, their credentials, and the router's access control.

Every process that joins a stack's bus has an **identity** (:data:`IDENTITIES`):
each service is its own (``sensor_sim``, ``bof_estimator``, ``pvo_planner``,
``supervisor``, ``ros2_bridge``, ``viewer``), and the tools share three:
``sensors`` (real sensor publishers: the example driver, ``pvonav replay``),
``operator`` (``pvonav estop``, ``pvonav goal``) and ``observer`` (``pvonav
record``, ``echo``, ``hz``, ``list``). An identity may **put** only its own keys
(:attr:`Identity.puts`) and declare only its own liveliness token; everyone may
subscribe to the robot's keys. Two layers enforce this, each alone enough
against an outsider:

* **Zenoh itself**: one router authenticates every session (user and password
  on loopback, mutual TLS with one certificate per identity off-box) and
  applies a default-deny ACL generated here (:func:`access_control`). The
  services join it as *clients*: peers with gossip would reach each other
  directly and bypass the router's ACL.
* **Signatures** (:mod:`shared.envelope`): every message on a sealed key
  carries its producer's identity, session epoch, counter and an Ed25519
  signature, which the consumer checks against :func:`producers` and the
  public keys of ``trust.json``; a valid session of another identity still
  cannot steer. ``cmd_vel`` keeps its own HMAC with the robot's command key
  (:mod:`shared.command_gate`), which the robot side holds.

A credentials folder (``pvonav keys DIR``, or a fresh one per ``pvonav up``)::

    DIR/                      0700
      trust.json              every identity's Ed25519 public key (public)
      users.txt               the router's user:password dictionary (0600)
      command.key             the cmd_vel HMAC key (0600)
      <identity>/secret.json  that identity's password and signing key (0600)
      tls/ca.pem, tls/<identity>.pem, tls/<identity>.key   (with --tls)

Copy the folder to each host (or only what each host runs: ``trust.json``,
``command.key`` for the supervisor and the robot driver, and its identities'
``secret.json``). Ed25519 rather than per-service HMAC keys: a consumer holds
only public keys, so the estimator, which must check scans, cannot forge them.
"""

from __future__ import annotations

import json
import os
import secrets
import stat
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

from cryptography.hazmat.primitives.asymmetric.ed25519 import (
    Ed25519PrivateKey,
    Ed25519PublicKey,
)
from cryptography.hazmat.primitives.serialization import Encoding, PublicFormat

from shared.auth import new_key_file
from shared.keys import Keys

__all__ = [
    "IDENTITIES",
    "SERVICE_IDENTITY",
    "SHARED_IDENTITIES",
    "TRUST_FILE",
    "Credentials",
    "Identity",
    "access_control",
    "credentials_problem",
    "load_credentials",
    "make_credentials",
    "producers",
    "runtime_dir",
    "stack_credentials_dir",
    "zenoh_settings",
]

TRUST_FILE = "trust.json"
USERS_FILE = "users.txt"
SECRET_FILE = "secret.json"
COMMAND_KEY_FILE = "command.key"
_FORMAT_VERSION = 1

KeyOf = Callable[[Keys], str]


@dataclass(frozen=True, slots=True)
class Identity:
    """One identity: what it may put, and the liveliness token it may declare.

    Attributes:
        name: the Zenoh user name, the certificate's common name, the signer's name.
        puts: the keys it may publish on (functions of the robot's :class:`Keys`).
        token: the liveliness token name it declares (``alive/<token>``), or None.
        stats: whether it publishes service counters (``stats/<name>``).
        summary: who holds it.
    """

    name: str
    puts: tuple[KeyOf, ...]
    token: str | None
    stats: bool
    summary: str

    def put_keys(self, keys: Keys) -> tuple[str, ...]:
        out = [put(keys) for put in self.puts]
        if self.stats:
            out.append(keys.stats(self.name))
        return tuple(out)


def _k(name: str) -> KeyOf:
    return lambda keys: str(getattr(keys, name))


IDENTITIES: Mapping[str, Identity] = {
    i.name: i
    for i in (
        Identity(
            "sensor_sim",
            # Grids too: with oracle input (perfect, gaussian) the simulator is the estimator.
            (_k("scan"), _k("odometry"), _k("ground_truth"), _k("grid")),
            "sensor_sim",
            True,
            "the simulator: the world, its laser and the robot's motion",
        ),
        Identity("bof_estimator", (_k("grid"),), "bof_estimator", True, "the BOF estimator"),
        Identity(
            "pvo_planner",
            (_k("proposal"), _k("route"), _k("nav_status")),
            "pvo_planner",
            True,
            "the PVO planner",
        ),
        Identity(
            "supervisor",
            (_k("cmd_vel"), _k("supervisor_state")),
            "supervisor",
            True,
            "the supervisor, the only source of velocity commands",
        ),
        Identity(
            "ros2_bridge",
            (_k("scan"), _k("odometry"), _k("goal")),
            "ros2_bridge",
            True,
            "the ROS 2 bridge: the robot's lidar, odometry and /goal_pose",
        ),
        Identity(
            "sensors",
            (_k("scan"), _k("odometry")),
            "example_publisher",
            False,
            "real sensor publishers: the example driver, pvonav replay",
        ),
        Identity(
            "operator", (_k("estop"), _k("goal")), None, False, "pvonav estop and pvonav goal"
        ),
        Identity("viewer", (_k("goal"),), "viewer", True, "pvonav view (goals set in Foxglove)"),
        Identity(
            "observer", (), "recorder", False, "pvonav record, echo, hz, list: they only listen"
        ),
        Identity(
            "router",
            # Another host's router: it carries that host's traffic, which the ACL checked
            # there and the signatures check here.
            (lambda keys: keys.all,),
            None,
            True,
            "a router of another host of the same stack",
        ),
    )
}

SHARED_IDENTITIES: frozenset[str] = frozenset({"sensors", "operator", "viewer", "observer"})
"""Identities several processes hold at once (tools, sensor drivers): their sessions live
side by side (:class:`shared.envelope.Verifier`); a service's new session supersedes the old."""

SERVICE_IDENTITY: Mapping[str, str] = {
    "sensor_sim": "sensor_sim",
    "bof_estimator": "bof_estimator",
    "pvo_planner": "pvo_planner",
    "supervisor": "supervisor",
    "ros2_bridge": "ros2_bridge",
    "viewer": "viewer",
    "router": "router",
}
"""The identity each service runs as by default (``--identity`` overrides it)."""


def producers(keys: Keys) -> dict[str, frozenset[str]]:
    """Every key of ``keys``' robot that identities put on, and who may put it."""
    out: dict[str, set[str]] = {}
    for identity in IDENTITIES.values():
        if identity.name == "router":
            continue
        for key in identity.put_keys(keys):
            out.setdefault(key, set()).add(identity.name)
    return {key: frozenset(names) for key, names in out.items()}


def access_control(keys: Keys, *, tls: bool) -> dict[str, object]:
    """The router's Zenoh ``access_control`` section: default deny, each identity its keys.

    Everyone authenticated may subscribe to the robot's keys and receive them;
    an identity may put only :meth:`Identity.put_keys` and declare only its
    token. With ``tls`` a session on a ``tls/`` link must prove the same
    identity twice: its user name and its certificate's common name.
    """
    everything = keys.all
    rules: list[dict[str, object]] = [
        {
            "id": "listen",
            "messages": [
                "declare_subscriber",
                "declare_liveliness_subscriber",
                "liveliness_query",
            ],
            "flows": ["ingress"],
            "permission": "allow",
            "key_exprs": [everything],
        },
        {
            "id": "hear",
            "messages": ["put", "liveliness_token", "reply", "declare_subscriber"],
            "flows": ["egress"],
            "permission": "allow",
            "key_exprs": [everything],
        },
    ]
    subjects: list[dict[str, object]] = []
    policies: list[dict[str, object]] = []
    for identity in IDENTITIES.values():
        own: list[str] = []
        puts = identity.put_keys(keys)
        if puts:
            rules.append(
                {
                    "id": f"put-{identity.name}",
                    "messages": ["put"],
                    "flows": ["ingress"],
                    "permission": "allow",
                    "key_exprs": list(puts),
                }
            )
            own.append(f"put-{identity.name}")
        tokens = [keys.liveliness(identity.token)] if identity.token else []
        if identity.name == "router":
            tokens = [keys.liveliness_all]
        if tokens:
            rules.append(
                {
                    "id": f"token-{identity.name}",
                    "messages": ["liveliness_token"],
                    "flows": ["ingress"],
                    "permission": "allow",
                    "key_exprs": tokens,
                }
            )
            own.append(f"token-{identity.name}")
        names = [f"user-{identity.name}"]
        if not tls:
            subjects.append({"id": f"user-{identity.name}", "usernames": [identity.name]})
        else:
            # Zenoh grants a session the rights of every subject it matches, and a subject
            # matches when all its properties do: the password alone counts on plain tcp
            # (loopback only), on tls/ links the certificate's CN must be the same identity,
            # so one identity's password and another's certificate get nothing.
            subjects.append(
                {
                    "id": f"user-{identity.name}",
                    "usernames": [identity.name],
                    "link_protocols": ["tcp"],
                }
            )
            subjects.append(
                {
                    "id": f"cert-{identity.name}",
                    "usernames": [identity.name],
                    "cert_common_names": [identity.name],
                }
            )
            names.append(f"cert-{identity.name}")
            if identity.name == "router":
                # A router that joins another authenticates it by its certificate only
                # (user and password prove the joiner to the joined, not the reverse).
                subjects.append({"id": "cert-router-link", "cert_common_names": ["router"]})
                names.append("cert-router-link")
        policies.append({"rules": ["listen", "hear", *own], "subjects": names})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


# --- credentials on disk ---------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Credentials:
    """One identity's credentials, loaded from a credentials folder.

    Attributes:
        folder: the credentials folder.
        identity: whose these are.
        password: the Zenoh password of ``identity``.
        signing_key: its Ed25519 private key.
        public_keys: every identity's public key (``trust.json``).
    """

    folder: Path
    identity: str
    password: str
    signing_key: Ed25519PrivateKey
    public_keys: Mapping[str, Ed25519PublicKey]

    @property
    def users_file(self) -> Path:
        return self.folder / USERS_FILE

    @property
    def command_key_file(self) -> Path:
        return self.folder / COMMAND_KEY_FILE

    @property
    def tls_dir(self) -> Path:
        return self.folder / "tls"

    def tls_files(self) -> tuple[Path, Path, Path] | None:
        """(CA certificate, this identity's certificate, its key), if the folder has TLS."""
        ca = self.tls_dir / "ca.pem"
        cert = self.tls_dir / f"{self.identity}.pem"
        key = self.tls_dir / f"{self.identity}.key"
        return (ca, cert, key) if ca.is_file() and cert.is_file() and key.is_file() else None


def _private_file(path: Path, text: str) -> None:
    path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(text)
    path.chmod(0o600)


def _raw_public(key: Ed25519PublicKey) -> str:
    return key.public_bytes(Encoding.Raw, PublicFormat.Raw).hex()


def make_credentials(
    folder: Path, *, identities: Iterable[str] | None = None, tls_hosts: Iterable[str] = ()
) -> Path:
    """Write fresh credentials for ``identities`` (all of :data:`IDENTITIES` by default).

    ``folder`` is created 0700 (it must not exist or be empty). With
    ``tls_hosts`` (addresses or names the router is reached at) a CA and one
    certificate per identity are made too (:mod:`shared.tls`).

    Raises:
        ValueError: an unknown identity, or a non-empty folder.
    """
    names = list(IDENTITIES) if identities is None else list(identities)
    unknown = [n for n in names if n not in IDENTITIES]
    if unknown:
        raise ValueError(f"unknown identities {unknown}; known: {', '.join(IDENTITIES)}")
    if folder.exists() and any(folder.iterdir()):
        raise ValueError(f"{folder}: not empty; credentials go into a new folder")
    folder.mkdir(mode=0o700, parents=True, exist_ok=True)
    folder.chmod(0o700)
    public: dict[str, str] = {}
    users: list[str] = []
    for name in names:
        key = Ed25519PrivateKey.generate()
        password = secrets.token_urlsafe(24)
        seed = key.private_bytes_raw().hex()
        secret = {"identity": name, "password": password, "signing_key": seed}
        _private_file(folder / name / SECRET_FILE, json.dumps(secret, indent=2) + "\n")
        public[name] = _raw_public(key.public_key())
        users.append(f"{name}:{password}")
    trust = {"version": _FORMAT_VERSION, "identities": public}
    (folder / TRUST_FILE).write_text(json.dumps(trust, indent=2) + "\n")
    _private_file(folder / USERS_FILE, "\n".join(users) + "\n")
    new_key_file(folder / COMMAND_KEY_FILE)
    hosts = list(tls_hosts)
    if hosts:
        from shared.tls import make_tls  # noqa: PLC0415  # only --tls pays for x509

        make_tls(folder / "tls", identities=names, hosts=hosts)
    return folder


def credentials_problem(folder: Path) -> str | None:
    """Why ``folder`` is not a safe credentials folder (None if it is)."""
    try:
        info = folder.stat()
    except OSError as error:
        return f"{folder}: {error.strerror or error}"
    if not stat.S_ISDIR(info.st_mode):
        return f"{folder}: not a folder"
    if info.st_uid != os.getuid():
        return f"{folder}: owned by uid {info.st_uid}, not by this user"
    if info.st_mode & 0o077:
        return f"{folder}: readable by others (mode {info.st_mode & 0o777:o}); chmod 700 it"
    if not (folder / TRUST_FILE).is_file():
        return f"{folder}: no {TRUST_FILE} (make one with `pvonav keys {folder}`)"
    return None


def _load_public_keys(path: Path) -> dict[str, Ed25519PublicKey]:
    try:
        data = json.loads(path.read_text())
        identities = data["identities"]
        if data.get("version") != _FORMAT_VERSION or not isinstance(identities, dict):
            raise ValueError(f"version {data.get('version')!r}, expected {_FORMAT_VERSION}")
        return {
            str(name): Ed25519PublicKey.from_public_bytes(bytes.fromhex(str(hexkey)))
            for name, hexkey in identities.items()
        }
    except (OSError, ValueError, KeyError, TypeError) as error:
        raise ValueError(f"{path}: not a pvonav trust file: {error}") from None


def load_credentials(folder: Path, identity: str) -> Credentials:
    """``identity``'s credentials from ``folder``.

    Raises:
        ValueError: the folder is unsafe or incomplete, or holds no such
            identity, naming the file and what is wrong.
    """
    problem = credentials_problem(folder)
    if problem is not None:
        raise ValueError(problem)
    if identity not in IDENTITIES:
        raise ValueError(f"unknown identity {identity!r}; known: {', '.join(IDENTITIES)}")
    public = _load_public_keys(folder / TRUST_FILE)
    path = folder / identity / SECRET_FILE
    try:
        if path.stat().st_mode & 0o077:
            raise ValueError("readable by others; chmod 600 it")
        secret = json.loads(path.read_text())
        password = str(secret["password"])
        key = Ed25519PrivateKey.from_private_bytes(bytes.fromhex(str(secret["signing_key"])))
    except FileNotFoundError:
        raise ValueError(
            f"{path}: missing: {folder} holds no credentials for {identity!r}"
        ) from None
    except (OSError, ValueError, KeyError, TypeError) as error:
        raise ValueError(f"{path}: {error}") from None
    if identity not in public or _raw_public(public[identity]) != _raw_public(key.public_key()):
        raise ValueError(f"{path}: its key is not the one {folder / TRUST_FILE} trusts")
    return Credentials(
        folder=folder, identity=identity, password=password, signing_key=key, public_keys=public
    )


def runtime_dir() -> Path:
    """This user's private runtime folder for pvonav (0700): ``$XDG_RUNTIME_DIR/pvonav``,
    else ``/tmp/pvonav-<uid>``; refused if another user owns it."""
    base = os.environ.get("XDG_RUNTIME_DIR")
    path = Path(base) / "pvonav" if base else Path(f"/tmp/pvonav-{os.getuid()}")
    path.mkdir(mode=0o700, parents=True, exist_ok=True)
    info = path.stat()
    if info.st_uid != os.getuid() or info.st_mode & 0o077:
        raise ValueError(
            f"{path}: not private to this user (uid {info.st_uid}, mode {info.st_mode & 0o777:o})"
        )
    return path


def stack_credentials_dir(port: int) -> Path:
    """Where a local ``pvonav up`` on router port ``port`` keeps its credentials, so that
    the tools on this machine find them by themselves."""
    return runtime_dir() / f"up-{port}"


def zenoh_settings(
    credentials: Credentials, *, keys: Keys, router: bool
) -> tuple[tuple[str, object], ...]:
    """The Zenoh settings for a session of ``credentials.identity``.

    A client proves its identity with its user and password (and, where its
    folder has TLS files, its certificate on ``tls/`` endpoints). A router also
    checks everyone else's: the users dictionary and the default-deny
    :func:`access_control` for ``keys``' robot.
    """
    settings: list[tuple[str, object]] = [
        ("transport/auth/usrpwd/user", credentials.identity),
        ("transport/auth/usrpwd/password", credentials.password),
    ]
    tls = credentials.tls_files()
    if tls is not None:
        from shared.tls import tls_settings  # noqa: PLC0415

        settings.extend(tls_settings(*tls, router=router))
    if router:
        settings.append(("transport/auth/usrpwd/dictionary_file", str(credentials.users_file)))
        settings.append(("access_control", access_control(keys, tls=tls is not None)))
    return tuple(settings)
