"""Key expressions: names, validation, the key -> message type map, the matcher."""

from __future__ import annotations

import pytest
import zenoh
from hypothesis import given, settings
from hypothesis import strategies as st

from shared import messages
from shared.keys import (
    SERVICE_NAMES,
    Keys,
    key_expr_intersects,
    validate_key,
    validate_key_expr,
)


def test_default_keys_spell_the_documented_topics() -> None:
    keys = Keys()
    assert keys.root == "pvonav/r0"
    assert keys.scan == "pvonav/r0/sensor/scan"
    assert keys.odometry == "pvonav/r0/sensor/odometry"
    assert keys.ground_truth == "pvonav/r0/sim/ground_truth"
    assert keys.grid == "pvonav/r0/perception/grid"
    assert keys.proposal == "pvonav/r0/planner/proposal"
    assert keys.route == "pvonav/r0/planner/route"
    assert keys.cmd_vel == "pvonav/r0/control/cmd_vel"
    assert keys.estop == "pvonav/r0/control/estop"
    assert keys.supervisor_state == "pvonav/r0/supervisor/state"
    assert keys.liveliness("supervisor") == "pvonav/r0/alive/supervisor"
    assert keys.liveliness_all == "pvonav/r0/alive/*"
    assert keys.all == "pvonav/r0/**"


def test_prefix_and_robot_are_used_everywhere() -> None:
    keys = Keys(prefix="lab/test", robot="bot7")
    data_keys = list(keys.message_types)
    assert len(data_keys) == 11 + len(SERVICE_NAMES)  # data keys and one stats key per service
    for key in [*data_keys, keys.liveliness("x"), keys.liveliness_all, keys.all]:
        assert key.startswith("lab/test/bot7/")


def test_every_key_is_a_valid_zenoh_key_expression() -> None:
    keys = Keys()
    for key in [*keys.message_types, *(keys.liveliness(s) for s in SERVICE_NAMES)]:
        validate_key(key)
        zenoh.KeyExpr(key)
    for expr in (keys.liveliness_all, keys.all):
        validate_key_expr(expr)
        zenoh.KeyExpr(expr)


@pytest.mark.parametrize(
    ("prefix", "robot", "complaint"),
    [
        ("", "r0", "non-empty"),
        ("pvonav", "", "non-empty"),
        ("/pvonav", "r0", "empty chunk"),
        ("pvonav/", "r0", "empty chunk"),
        ("a//b", "r0", "empty chunk"),
        ("pv*", "r0", "forbidden"),
        ("pvonav", "r$0", "forbidden"),
        ("pvonav", "r#", "forbidden"),
        ("pvonav", "r?", "forbidden"),
        ("pvonav", "a/b", "single chunk"),
        ("pvonav", "**", "forbidden"),
        ("@admin", "r0", "reserved"),
        ("pv onav", "r0", "whitespace"),
    ],
)
def test_bad_prefix_or_robot_is_refused_clearly(prefix: str, robot: str, complaint: str) -> None:
    with pytest.raises(ValueError, match=complaint):
        Keys(prefix=prefix, robot=robot)


@pytest.mark.parametrize("service", ["", "a/b", "*", "x$", "sp ace"])
def test_bad_service_name_is_refused(service: str) -> None:
    with pytest.raises(ValueError, match="service name"):
        Keys().liveliness(service)


def test_service_of_inverts_liveliness() -> None:
    keys = Keys(robot="r3")
    for service in SERVICE_NAMES:
        assert keys.service_of(keys.liveliness(service)) == service
    with pytest.raises(ValueError, match="not a liveliness key"):
        keys.service_of(keys.scan)
    with pytest.raises(ValueError, match="not a liveliness key"):
        Keys(robot="r4").service_of(keys.liveliness("supervisor"))


def test_message_type_for_covers_every_data_key_and_type() -> None:
    keys = Keys()
    assert keys.message_type_for(keys.scan) is messages.LaserScan
    assert keys.message_type_for(keys.odometry) is messages.Odometry
    assert keys.message_type_for(keys.ground_truth) is messages.GroundTruth
    assert keys.message_type_for(keys.grid) is messages.GridMsg
    assert keys.message_type_for(keys.proposal) is messages.Proposal
    assert keys.message_type_for(keys.cmd_vel) is messages.Twist
    assert keys.message_type_for(keys.estop) is messages.EStop
    assert keys.message_type_for(keys.supervisor_state) is messages.SupervisorState
    for service in SERVICE_NAMES:
        assert keys.message_type_for(keys.stats(service)) is messages.ServiceStats
    # Each message type travels on exactly one key, but for the per-service stats.
    tags = {t.type_tag for t in keys.message_types.values()}
    assert tags == set(messages.MESSAGE_TYPES)
    per_type = [t.type_tag for t in keys.message_types.values() if t is not messages.ServiceStats]
    assert len(per_type) == len(set(per_type))
    with pytest.raises(KeyError, match="known:"):
        keys.message_type_for(keys.liveliness("supervisor"))
    with pytest.raises(TypeError):
        keys.message_types[keys.scan] = messages.Twist  # type: ignore[index]


@pytest.mark.parametrize(
    "expr",
    ["a", "a/b", "a/*", "a/**", "*/**", "a/*/b/**", "**"],
)
def test_canonical_wildcard_expressions_are_accepted(expr: str) -> None:
    assert validate_key_expr(expr) == expr
    zenoh.KeyExpr(expr)  # and Zenoh agrees


@pytest.mark.parametrize(
    ("expr", "complaint"),
    [
        ("a/**/*", "not canonical"),
        ("a/**/**", "not canonical"),
        ("a*", "forbidden"),
        ("a/$*", "forbidden"),
        ("a//b", "empty chunk"),
        ("/a", "empty chunk"),
        ("a/", "empty chunk"),
        ("", "empty chunk"),
        ("a?b", "forbidden"),
        ("a#b", "forbidden"),
    ],
)
def test_malformed_expressions_are_refused(expr: str, complaint: str) -> None:
    with pytest.raises(ValueError, match=complaint):
        validate_key_expr(expr)


def test_concrete_keys_refuse_wildcards() -> None:
    with pytest.raises(ValueError, match="wildcard"):
        validate_key("a/*")
    with pytest.raises(ValueError, match="wildcard"):
        validate_key("a/**")


# Expressions over a small alphabet so that wildcards meet verbatim chunks often.
_chunks = st.sampled_from(["a", "b", "*", "**"])
_exprs = st.lists(_chunks, min_size=1, max_size=5).map("/".join)


def _canonical(expr: str) -> bool:
    try:
        validate_key_expr(expr)
    except ValueError:
        return False
    return True


@settings(max_examples=400, deadline=None)
@given(a=_exprs, b=_exprs)
def test_intersects_agrees_with_zenoh(a: str, b: str) -> None:
    if not (_canonical(a) and _canonical(b)):
        return
    assert key_expr_intersects(a, b) == zenoh.KeyExpr(a).intersects(zenoh.KeyExpr(b))


@settings(max_examples=200, deadline=None)
@given(expr=_exprs)
def test_what_we_accept_zenoh_accepts(expr: str) -> None:
    if _canonical(expr):
        zenoh.KeyExpr(expr)
