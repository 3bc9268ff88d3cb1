"""Which signed e-stop releases the supervisor accepts: fresh ones, each once.

Pure: the caller passes the wall-clock time. A release is signed with the command
key (the node checks the signature); a signature alone does not stop a replay of a
sniffed release minutes later, so a release must also be

* fresh: its stamp within ``max_stamp_age_s`` of now, either way (the stamp is in
  the sender's wall clock, like every other message's);
* new: its ``nonce`` (random per message, ``shared.auth.new_nonce``) never accepted
  before.
  Nonces are remembered for as long as a release carrying them could still be
  fresh (twice ``max_stamp_age_s``), so the memory stays small however many come.

Anyone may still engage the e-stop: an engage only stops the robot.
"""

from __future__ import annotations

from collections import OrderedDict

from shared.auth import NONCE_BYTES
from shared.clock import NS_PER_S
from shared.messages import EStop

__all__ = ["ReleaseGuard"]


class ReleaseGuard:
    """Accepts each fresh signed release once (see the module doc).

    Args:
        max_stamp_age_s: the freshness window, as the supervisor's for proposals.
    """

    def __init__(self, *, max_stamp_age_s: float) -> None:
        self._max_age_ns = round(max_stamp_age_s * NS_PER_S)
        self._seen: OrderedDict[str, int] = OrderedDict()  # nonce -> when accepted (wall)

    def check(self, release: EStop, *, wall_ns: int) -> str | None:
        """Why ``release`` is refused, or None (it is then remembered as accepted)."""
        if release.engaged:
            raise ValueError("ReleaseGuard.check: an engage is not a release")
        self._forget(wall_ns)
        age_ns = wall_ns - release.stamp_ns
        if age_ns > self._max_age_ns:
            return f"e-stop release {age_ns / 1e6:.0f} ms old: stale (a replay?)"
        if -age_ns > self._max_age_ns:
            return f"e-stop release stamped {-age_ns / 1e6:.0f} ms in the future"
        if len(release.nonce) < 2 * NONCE_BYTES:
            return "e-stop release without a nonce"
        if release.nonce in self._seen:
            return "e-stop release replayed (nonce already used)"
        self._seen[release.nonce] = wall_ns
        return None

    def _forget(self, wall_ns: int) -> None:
        horizon_ns = wall_ns - 2 * self._max_age_ns
        while self._seen and next(iter(self._seen.values())) < horizon_ns:
            self._seen.popitem(last=False)

    @property
    def remembered(self) -> int:
        """Nonces held now (bounded by the releases of ``2 * max_stamp_age_s``)."""
        return len(self._seen)
