"""Two hosts on one machine: two network namespaces joined by one veth pair.

The system tests that need a second machine (a planner across a link, a
router that listens ``tls/`` on an address of its own) make them here, and
:mod:`tests.system.conftest` re-exports what they use. Every non-loopback
address lives on the veth, inside the namespaces; deleting the namespaces
deletes the veth with them, whatever the test did.

This module imports the standard library only: the monitors that run inside
a namespace are test modules run as scripts, which import it and must be
listening within a second (no torch, so not the conftest).

Needs root, ``ip netns`` (iproute2) and ``setpriv`` (util-linux):
:func:`netns_problem` says why not, for a skip.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import uuid
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass

PREFIX_LENGTH = 30  # one /30 for the veth: its two ends


def ip(*args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    """``ip *args`` (iproute2), output captured."""
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=10, check=check)


def netns_problem() -> str | None:
    """Why no network namespaces can be made here, or None if they can."""
    if os.geteuid() != 0:
        return "needs root to create network namespaces"
    if shutil.which("ip") is None:
        return "needs iproute2's `ip` for network namespaces"
    if shutil.which("setpriv") is None:
        return "needs util-linux's `setpriv` (children die with the test)"
    probe = f"pvo-probe-{uuid.uuid4().hex[:8]}"
    try:
        made = ip("netns", "add", probe, check=False)
    except (OSError, subprocess.TimeoutExpired) as error:
        return f"`ip netns add` failed: {error}"
    ip("netns", "del", probe, check=False)
    if made.returncode != 0:
        return f"`ip netns add` failed: {made.stderr.strip()}"
    return None


@dataclass(frozen=True, slots=True)
class NamespacePair:
    """Namespace ``a`` and ``b``, joined by ``veth_a`` (in ``a``, ``address_a``) and
    ``veth_b`` (in ``b``, ``address_b``)."""

    a: str
    b: str
    veth_a: str
    veth_b: str
    address_a: str
    address_b: str

    def set_link(self, *, up: bool) -> None:
        """B's end of the veth up or down: the link between the hosts cut or restored."""
        ip("-n", self.b, "link", "set", self.veth_b, "up" if up else "down")


def _remove(pair: NamespacePair) -> None:
    # A namespace's deletion destroys its end of the veth, and so the pair.
    for ns in (pair.a, pair.b):
        ip("netns", "del", ns, check=False)


@contextmanager
def namespace_pair(*, address_a: str, address_b: str) -> Iterator[NamespacePair]:
    """Two fresh namespaces, loopback up in each, the veth between them up with
    ``address_a`` and ``address_b`` (one /30); both deleted on exit."""
    tag = uuid.uuid4().hex[:8]
    pair = NamespacePair(
        a=f"pvoA-{tag}",
        b=f"pvoB-{tag}",
        veth_a=f"pva{tag}",
        veth_b=f"pvb{tag}",
        address_a=address_a,
        address_b=address_b,
    )
    _remove(pair)  # leftovers under these names
    try:
        for ns in (pair.a, pair.b):
            ip("netns", "add", ns)
            ip("-n", ns, "link", "set", "lo", "up")
        # Both ends are made inside their namespaces: no device ever sits in the root one.
        ip(
            "link", "add", pair.veth_a, "netns", pair.a,
            "type", "veth", "peer", "name", pair.veth_b, "netns", pair.b,
        )  # fmt: skip
        for ns, dev, address in (
            (pair.a, pair.veth_a, address_a),
            (pair.b, pair.veth_b, address_b),
        ):
            ip("-n", ns, "addr", "add", f"{address}/{PREFIX_LENGTH}", "dev", dev)
            ip("-n", ns, "link", "set", dev, "up")
        yield pair
    finally:
        _remove(pair)


def in_namespace(ns: str, argv: Sequence[str]) -> list[str]:
    """``argv`` run inside namespace ``ns``, killed by the kernel if the test process dies.

    ``ip netns exec`` execs in place, so the pid of a process started with this is the
    program's own.
    """
    return ["ip", "netns", "exec", ns, "setpriv", "--pdeathsig", "KILL", "--", *argv]
