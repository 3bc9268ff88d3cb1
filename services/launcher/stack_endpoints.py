"""Where a stack's router listens and what it may join: free ports, loopback, the endpoints
``pvonav up`` checks before it starts any process. Pure, but for the port probes."""

from __future__ import annotations

import errno
import ipaddress
import socket
from collections.abc import Sequence

from services.launcher.stack_file import tcp_address

__all__ = [
    "WILDCARDS",
    "free_port",
    "is_loopback",
    "listen_problem",
    "port_in_use",
    "router_endpoints",
    "tls_beyond_loopback",
]

WILDCARDS = ("0.0.0.0", "::")
"""The addresses that listen on every interface."""


def free_port() -> int:
    """A TCP port free on 127.0.0.1 right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


def port_in_use(port: int) -> bool:
    """Whether a socket already holds TCP ``port`` on 127.0.0.1 (the router could not listen).

    The probe sets ``SO_REUSEADDR``, as Zenoh's listener does, so a port left
    in TIME_WAIT by a stack that just stopped does not count as in use.
    """
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return True
        return False


def is_loopback(endpoint: str) -> bool:
    """Whether ``endpoint`` is reachable from this machine only (127.0.0.0/8, ::1, localhost)."""
    address = tcp_address(endpoint)
    if address is None:
        return False
    host = address[0]
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def listen_problem(endpoint: str) -> str | None:
    """Why a router could not listen on ``endpoint`` here (port taken, address not on this
    machine), or None; only ``tcp/HOST:PORT`` endpoints are probed.

    The probe sets ``SO_REUSEADDR``, as Zenoh's listener does (see :func:`port_in_use`).
    """
    address = tcp_address(endpoint)
    if address is None:
        return None
    host, port = address
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    except socket.gaierror as error:
        return f"cannot resolve {host!r}: {error.strerror}"
    family, _, _, _, sockaddr = infos[0]
    with socket.socket(family, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(sockaddr)
        except OSError as error:
            if error.errno == errno.EADDRINUSE:
                return f"port {port} is in use"
            if error.errno == errno.EADDRNOTAVAIL:
                return f"{host} is not an address of this machine"
            return f"cannot bind {host}:{port}: {error.strerror}"
    return None


def router_endpoints(port: int, listen: Sequence[str]) -> tuple[str, tuple[str, ...]]:
    """The loopback endpoint of this machine's services and tools, and every endpoint the
    router listens on: ``listen`` and that loopback one, unless a listener on every
    interface (``0.0.0.0``, ``::``) at the same port already covers it."""
    local = f"tcp/127.0.0.1:{port}"
    covered = False
    for endpoint in listen:
        address = tcp_address(endpoint)
        if address is not None and address[1] == port and address[0] in (*WILDCARDS, "127.0.0.1"):
            covered = True
    return local, tuple(listen) if covered else (local, *listen)


def tls_beyond_loopback(endpoints: Sequence[str]) -> tuple[str, ...]:
    """``tcp/`` endpoints beyond loopback as ``tls/`` ones (same address and port)."""
    return tuple(
        e if is_loopback(e) or not e.startswith("tcp/") else "tls/" + e[4:] for e in endpoints
    )
