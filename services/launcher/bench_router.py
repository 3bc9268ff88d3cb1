"""One router for several robots' stacks (``pvonav bench --scale``'s robots cases).

``pvonav up``'s router carries one robot's keys: its access control
(:func:`shared.trust.access_control`) lets each identity put that robot's
keys only. :class:`SharedRouter` applies the same rules with each rule's
keys for every robot's prefix (:func:`merged_access_control`), on
127.0.0.1, with credentials made for the run; every robot's services join
it as clients with the same identities, as a robot's would.
"""

from __future__ import annotations

import subprocess
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import cast

from services.launcher.stack_endpoints import free_port
from shared.bus import Declaration, ZenohBus
from shared.keys import Keys
from shared.secure_bus import SecureBus
from shared.trust import access_control, load_credentials, make_credentials, zenoh_settings
from shared.zenoh_config import ZenohOptions, build_zenoh_config

__all__ = ["SharedRouter", "merged_access_control"]


def merged_access_control(keys: Sequence[Keys]) -> dict[str, object]:
    """:func:`shared.trust.access_control` for several robots: each rule's keys for all."""
    tables = [access_control(k, tls=False) for k in keys]
    rules: list[dict[str, object]] = []
    for i, rule in enumerate(cast(list[dict[str, object]], tables[0]["rules"])):
        exprs: list[str] = []
        for table in tables:
            exprs += cast(list[str], cast(list[dict[str, object]], table["rules"])[i]["key_exprs"])
        rules.append({**rule, "key_exprs": list(dict.fromkeys(exprs))})
    return {**tables[0], "rules": rules}


class SharedRouter:
    """A router on 127.0.0.1 for several robots' stacks, with credentials made for the run.

    ``buses[i]`` is the router's session seen with robot ``i``'s keys (its
    seals checked as that robot's services would); every one shares one
    Zenoh session, closed with the router.
    """

    def __init__(self, keys: Sequence[Keys], *, credentials_dir: Path) -> None:
        self.keys = tuple(keys)
        self.credentials_dir = credentials_dir
        self.port = free_port()
        self.buses: list[SecureBus] = []
        self._alive: list[set[str]] = [set() for _ in self.keys]
        self._cond = threading.Condition()
        self._inner: ZenohBus | None = None
        self._watches: list[Declaration] = []

    def __enter__(self) -> SharedRouter:
        make_credentials(self.credentials_dir)
        router = load_credentials(self.credentials_dir, "router")
        settings = tuple(
            (name, merged_access_control(self.keys) if name == "access_control" else value)
            for name, value in zenoh_settings(router, keys=self.keys[0], router=True)
        )
        options = ZenohOptions(
            mode="router", listen=(f"tcp/127.0.0.1:{self.port}",), settings=settings
        )
        self._inner = ZenohBus(build_zenoh_config(options))
        try:
            for i, keys in enumerate(self.keys):
                bus = SecureBus(self._inner, router, keys)
                self.buses.append(bus)
                self._watches.append(bus.watch_liveliness(keys.liveliness_all, self._watcher(i)))
        except BaseException:
            self.__exit__()
            raise
        return self

    def __exit__(self, *_exc: object) -> None:
        for watch in self._watches:
            watch.close()
        if self._inner is not None:
            self._inner.close()

    def _watcher(self, index: int) -> Callable[[str, bool], None]:
        keys = self.keys[index]

        def on_token(key: str, alive: bool) -> None:
            with self._cond:
                (self._alive[index].add if alive else self._alive[index].discard)(
                    keys.service_of(key)
                )
                self._cond.notify_all()

        return on_token

    def missing(self, services: Sequence[str]) -> list[str]:
        """``r<i>/<service>`` of every robot's service not holding its token now."""
        with self._cond:
            return [
                f"r{i}/{s}"
                for i, alive in enumerate(self._alive)
                for s in services
                if s not in alive
            ]

    def wait_alive(
        self,
        services: Sequence[str],
        *,
        timeout_s: float,
        processes: Mapping[str, subprocess.Popen[bytes]],
    ) -> bool:
        """Whether every robot's ``services`` hold their tokens within ``timeout_s``; False
        at once if one of ``processes`` exits."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while not all(set(services) <= alive for alive in self._alive):
                left = deadline - time.monotonic()
                if left <= 0 or any(p.poll() is not None for p in processes.values()):
                    return False
                self._cond.wait(min(left, 0.2))
        return True
