"""Every key expression of the stack, in one place.

All keys live under ``<prefix>/<robot>/``; the defaults give ``pvonav/r0/...``.
A second robot, or a test that must not hear another test, takes another
robot name or prefix; nothing else in the stack spells a key.

=====================  ====================================  ==================
key                    message                               published by
=====================  ====================================  ==================
``sensor/scan``        :class:`~shared.messages.LaserScan`   sensor_sim
``sensor/odometry``    :class:`~shared.messages.Odometry`    sensor_sim
``sim/ground_truth``   :class:`~shared.messages.GroundTruth` sensor_sim only
``perception/grid``    :class:`~shared.messages.GridMsg`     bof_estimator (or
                                                             sensor_sim in
                                                             oracle modes)
``planner/proposal``   :class:`~shared.messages.Proposal`    pvo_planner
``planner/route``      :class:`~shared.messages.RouteMsg`    pvo_planner
``control/cmd_vel``    :class:`~shared.messages.Twist`       supervisor only
``control/estop``      :class:`~shared.messages.EStop`       an operator / tool
``supervisor/state``   :class:`~shared.messages.SupervisorState`  supervisor
``nav/goal``           :class:`~shared.messages.Goal`        an operator / tool /
                                                             ros2_bridge
``nav/status``         :class:`~shared.messages.NavStatus`   pvo_planner
``alive/<service>``    liveliness token (no payload)         every service
=====================  ====================================  ==================

Key expressions follow Zenoh's canonical form: chunks separated by ``/``, no
empty chunk, ``*`` (one chunk) and ``**`` (any number of chunks) only as whole
chunks. This module also holds a small pure-Python matcher for that subset so
the in-memory bus routes exactly as Zenoh does without importing it.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from functools import lru_cache
from types import MappingProxyType

from shared.messages import (
    EStop,
    Goal,
    GridMsg,
    GroundTruth,
    LaserScan,
    Message,
    NavStatus,
    Odometry,
    Proposal,
    RouteMsg,
    ServiceStats,
    SupervisorState,
    Twist,
)

__all__ = [
    "DEFAULT_PREFIX",
    "DEFAULT_ROBOT",
    "SERVICE_NAMES",
    "Keys",
    "key_expr_intersects",
    "validate_key",
    "validate_key_expr",
]

DEFAULT_PREFIX = "pvonav"
DEFAULT_ROBOT = "r0"

# The four services of the distributed stack; liveliness tokens are not
# limited to these (tools such as ``pvonav echo`` may declare their own).
SERVICE_NAMES: tuple[str, ...] = (
    "sensor_sim",
    "bof_estimator",
    "pvo_planner",
    "supervisor",
    "router",
    "ros2_bridge",
    "viewer",
)

# `#` and `?` are forbidden by Zenoh; `$` starts its sub-chunk wildcard DSL and
# `*` is a wildcard: neither may appear inside a name we build keys from.
_FORBIDDEN_CHARS = frozenset("*$#?")
_MAX_KEY_CHARS = 1024


def _chunk_problem(chunk: str) -> str | None:
    """Why ``chunk`` cannot be a verbatim chunk, or None if it can."""
    if not chunk:
        return "empty chunk (leading, trailing or doubled '/')"
    bad = sorted(set(chunk) & _FORBIDDEN_CHARS)
    if bad:
        return f"forbidden character(s) {''.join(bad)!r}"
    if chunk.startswith("@"):
        # Zenoh reserves '@' chunks (admin space); wildcards never match them.
        return "chunk starts with '@' (reserved by Zenoh)"
    if any(c.isspace() or not c.isprintable() for c in chunk):
        return "whitespace or control character"
    return None


def validate_key_expr(key_expr: str, *, wildcards_allowed: bool = True) -> str:
    """Check that ``key_expr`` is a canonical Zenoh key expression we accept.

    Accepted: verbatim chunks, and (when ``wildcards_allowed``) ``*`` and
    ``**`` as whole chunks in canonical order (``*/**``, never ``**/*`` or
    ``**/**``). Zenoh's ``$*`` sub-chunk DSL is refused: no key here needs it
    and the in-memory matcher does not implement it.

    Returns:
        ``key_expr`` unchanged.

    Raises:
        ValueError: naming the expression and what is wrong with it.
    """
    if not isinstance(key_expr, str):
        raise ValueError(f"key expression must be a str, got {type(key_expr).__name__}")
    if len(key_expr) > _MAX_KEY_CHARS:
        raise ValueError(f"key expression longer than {_MAX_KEY_CHARS} characters")
    chunks = key_expr.split("/")
    for i, chunk in enumerate(chunks):
        if chunk in {"*", "**"}:
            if not wildcards_allowed:
                raise ValueError(f"key {key_expr!r}: wildcard {chunk!r} not allowed here")
            if chunk == "**" and i + 1 < len(chunks) and chunks[i + 1] in {"*", "**"}:
                raise ValueError(
                    f"key {key_expr!r}: '**/{chunks[i + 1]}' is not canonical "
                    "(write '*/**' or '**')"
                )
            continue
        problem = _chunk_problem(chunk)
        if problem is not None:
            raise ValueError(f"key {key_expr!r}: {problem}")
    return key_expr


def validate_key(key: str) -> str:
    """Check a concrete key (no wildcards): what publishers and tokens use."""
    return validate_key_expr(key, wildcards_allowed=False)


@lru_cache(maxsize=4096)
def key_expr_intersects(a: str, b: str) -> bool:
    """Whether some concrete key matches both ``a`` and ``b``.

    Same answer as ``zenoh.KeyExpr(a).intersects(b)`` on the subset
    :func:`validate_key_expr` accepts (held against Zenoh in the tests).
    Both arguments must already be valid.
    """
    ca, cb = tuple(a.split("/")), tuple(b.split("/"))
    memo: dict[tuple[int, int], bool] = {}

    def meet(i: int, j: int) -> bool:
        if (i, j) in memo:
            return memo[i, j]
        if i == len(ca) and j == len(cb):
            result = True
        elif i < len(ca) and ca[i] == "**":
            # `**` matches nothing (skip it) or swallows one more chunk of b.
            result = meet(i + 1, j) or (j < len(cb) and meet(i, j + 1))
        elif j < len(cb) and cb[j] == "**":
            result = meet(i, j + 1) or (i < len(ca) and meet(i + 1, j))
        elif i == len(ca) or j == len(cb):
            result = False
        elif ca[i] == "*" or cb[j] == "*" or ca[i] == cb[j]:
            result = meet(i + 1, j + 1)
        else:
            result = False
        memo[i, j] = result
        return result

    return meet(0, 0)


@dataclass(frozen=True, slots=True, kw_only=True)
class Keys:
    """Key expressions for one robot of one deployment.

    Attributes:
        prefix: deployment prefix, one or more verbatim chunks
            (``"pvonav"``, ``"lab/pvonav"``).
        robot: robot name, exactly one verbatim chunk.
    """

    prefix: str = DEFAULT_PREFIX
    robot: str = DEFAULT_ROBOT

    def __post_init__(self) -> None:
        if not isinstance(self.prefix, str) or not self.prefix:
            raise ValueError(f"Keys.prefix must be a non-empty str, got {self.prefix!r}")
        for chunk in self.prefix.split("/"):
            problem = _chunk_problem(chunk)
            if problem is not None:
                raise ValueError(f"Keys.prefix {self.prefix!r}: {problem}")
        if not isinstance(self.robot, str) or not self.robot:
            raise ValueError(f"Keys.robot must be a non-empty str, got {self.robot!r}")
        if "/" in self.robot:
            raise ValueError(f"Keys.robot {self.robot!r} must be a single chunk (no '/')")
        problem = _chunk_problem(self.robot)
        if problem is not None:
            raise ValueError(f"Keys.robot {self.robot!r}: {problem}")

    @property
    def root(self) -> str:
        """``<prefix>/<robot>``: the chunk every key of this robot starts with."""
        return f"{self.prefix}/{self.robot}"

    # --- data keys -----------------------------------------------------------

    @property
    def scan(self) -> str:
        return f"{self.root}/sensor/scan"

    @property
    def odometry(self) -> str:
        return f"{self.root}/sensor/odometry"

    @property
    def ground_truth(self) -> str:
        """Simulator only: what the world really is, for scoring and oracle runs."""
        return f"{self.root}/sim/ground_truth"

    @property
    def grid(self) -> str:
        return f"{self.root}/perception/grid"

    @property
    def proposal(self) -> str:
        return f"{self.root}/planner/proposal"

    @property
    def route(self) -> str:
        """The planner's global route (pvonav's rule), on every change."""
        return f"{self.root}/planner/route"

    @property
    def cmd_vel(self) -> str:
        """Velocity command to the robot; the supervisor is its only publisher."""
        return f"{self.root}/control/cmd_vel"

    @property
    def estop(self) -> str:
        return f"{self.root}/control/estop"

    @property
    def supervisor_state(self) -> str:
        return f"{self.root}/supervisor/state"

    @property
    def goal(self) -> str:
        """Where to go (:class:`Goal`); the planner follows the latest at once."""
        return f"{self.root}/nav/goal"

    @property
    def nav_status(self) -> str:
        """The planner's navigation status (:class:`NavStatus`)."""
        return f"{self.root}/nav/status"

    def stats(self, service: str) -> str:
        """One service's counters (:class:`ServiceStats`), ``<root>/stats/<service>``."""
        if service not in SERVICE_NAMES:
            raise ValueError(f"unknown service {service!r}; known: {', '.join(SERVICE_NAMES)}")
        return f"{self.root}/stats/{service}"

    @property
    def stats_all(self) -> str:
        """Matches every service's counters."""
        return f"{self.root}/stats/*"

    # --- liveliness and wildcards ---------------------------------------------

    def liveliness(self, service: str) -> str:
        """Liveliness token key of one service, ``<root>/alive/<service>``."""
        if not isinstance(service, str) or "/" in service:
            raise ValueError(f"service name {service!r} must be a single chunk (no '/')")
        problem = _chunk_problem(service)
        if problem is not None:
            raise ValueError(f"service name {service!r}: {problem}")
        return f"{self.root}/alive/{service}"

    @property
    def liveliness_all(self) -> str:
        """Matches every service's liveliness token."""
        return f"{self.root}/alive/*"

    @property
    def all(self) -> str:
        """Matches every key of this robot."""
        return f"{self.root}/**"

    def service_of(self, liveliness_key: str) -> str:
        """Service name of a liveliness key built by :meth:`liveliness`."""
        head = f"{self.root}/alive/"
        service = liveliness_key.removeprefix(head)
        if service == liveliness_key or not service or "/" in service:
            raise ValueError(f"{liveliness_key!r} is not a liveliness key under {head!r}")
        return service

    # --- decoding by key -------------------------------------------------------

    @property
    def message_types(self) -> Mapping[str, type[Message]]:
        """Read-only map from every data key to the message type it carries."""
        return MappingProxyType(
            {
                self.scan: LaserScan,
                self.odometry: Odometry,
                self.ground_truth: GroundTruth,
                self.grid: GridMsg,
                self.proposal: Proposal,
                self.route: RouteMsg,
                self.cmd_vel: Twist,
                self.estop: EStop,
                self.supervisor_state: SupervisorState,
                self.goal: Goal,
                self.nav_status: NavStatus,
                **{self.stats(service): ServiceStats for service in SERVICE_NAMES},
            }
        )

    def message_type_for(self, key: str) -> type[Message]:
        """Message type carried on ``key`` (for ``pvonav echo KEY``).

        Raises:
            KeyError: ``key`` is not one of this robot's data keys (the error
                lists the known ones).
        """
        types = self.message_types
        try:
            return types[key]
        except KeyError:
            known = ", ".join(sorted(types))
            raise KeyError(f"{key!r} is not a data key of {self.root!r}; known: {known}") from None
