"""Sealed messages (shared/envelope.py) and the bus that seals and opens them (secure_bus.py).

Every way a message can be wrong is tried against the verifier: each bit
flipped, truncation, the wrong identity, an untrusted key, a replay, an old
epoch, an epoch stamped before the current one; and the restart it must let
through. The SecureBus tests run on the in-memory bus.
"""

from __future__ import annotations

from pathlib import Path

import pytest
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from shared.auth import AuthError
from shared.bus import InMemoryBus, MemoryNetwork, Sample
from shared.envelope import RETIRED_EPOCHS, Origin, Sealer, Verifier
from shared.keys import Keys
from shared.ordering import SeqBaseline
from shared.secure_bus import SecureBus
from shared.trust import load_credentials, make_credentials, producers

KEY = "pvonav/r0/planner/proposal"


class FakeWall:
    def __init__(self, start_ns: int = 1_000_000_000) -> None:
        self.ns = start_ns

    def __call__(self) -> int:
        self.ns += 1_000
        return self.ns


@pytest.fixture
def planner_key() -> Ed25519PrivateKey:
    return Ed25519PrivateKey.generate()


def verifier_for(key: Ed25519PrivateKey, **more: Ed25519PrivateKey) -> Verifier:
    public = {"pvo_planner": key.public_key(), **{n: k.public_key() for n, k in more.items()}}
    return Verifier(public, {KEY: frozenset({"pvo_planner"})})


def test_a_sealed_message_opens_with_its_payload_and_origin(
    planner_key: Ed25519PrivateKey,
) -> None:
    sealer = Sealer("pvo_planner", planner_key, wall_ns=FakeWall())
    opened = verifier_for(planner_key).open(KEY, sealer.seal(KEY, b"payload"))
    assert opened.payload == b"payload"
    assert opened.origin == Origin(identity="pvo_planner", epoch=sealer.epoch.hex())
    assert opened.counter == 0


def test_every_single_bit_flip_is_refused(planner_key: Ed25519PrivateKey) -> None:
    sealed = Sealer("pvo_planner", planner_key).seal(KEY, b"velocity 2 m/s")
    for bit in range(len(sealed) * 8):
        forged = bytearray(sealed)
        forged[bit // 8] ^= 1 << (bit % 8)
        with pytest.raises(AuthError):
            verifier_for(planner_key).open(KEY, bytes(forged))


def test_truncated_unsealed_and_empty_messages_are_refused(
    planner_key: Ed25519PrivateKey,
) -> None:
    sealed = Sealer("pvo_planner", planner_key).seal(KEY, b"x")
    for data in (b"", b"PVS1", sealed[:20], sealed[:-2], b"\x92\x01\x02", b"PVS1\xff"):
        with pytest.raises(AuthError):
            verifier_for(planner_key).open(KEY, data)


def test_a_message_sealed_for_another_key_is_refused(planner_key: Ed25519PrivateKey) -> None:
    other = "pvonav/r1/planner/proposal"
    sealed = Sealer("pvo_planner", planner_key).seal(other, b"x")
    with pytest.raises(AuthError, match="does not verify"):
        verifier_for(planner_key).open(KEY, sealed)


def test_an_identity_that_may_not_put_the_key_is_refused_even_if_trusted(
    planner_key: Ed25519PrivateKey,
) -> None:
    observer = Ed25519PrivateKey.generate()
    sealed = Sealer("observer", observer).seal(KEY, b"x")
    with pytest.raises(AuthError, match="may not publish"):
        verifier_for(planner_key, observer=observer).open(KEY, sealed)


def test_a_forger_with_its_own_key_under_the_planner_s_name_is_refused(
    planner_key: Ed25519PrivateKey,
) -> None:
    sealed = Sealer("pvo_planner", Ed25519PrivateKey.generate()).seal(KEY, b"x")
    with pytest.raises(AuthError, match="does not verify"):
        verifier_for(planner_key).open(KEY, sealed)


def test_a_key_nobody_may_put_is_refused(planner_key: Ed25519PrivateKey) -> None:
    sealed = Sealer("pvo_planner", planner_key).seal("pvonav/r0/other", b"x")
    with pytest.raises(AuthError, match="no identity may publish"):
        verifier_for(planner_key).open("pvonav/r0/other", sealed)


def test_a_replay_or_reordering_within_an_epoch_is_refused(
    planner_key: Ed25519PrivateKey,
) -> None:
    sealer = Sealer("pvo_planner", planner_key, wall_ns=FakeWall())
    first, second = sealer.seal(KEY, b"1"), sealer.seal(KEY, b"2")
    verifier = verifier_for(planner_key)
    verifier.open(KEY, second)
    with pytest.raises(AuthError, match="not after"):
        verifier.open(KEY, first)
    with pytest.raises(AuthError, match="not after"):
        verifier.open(KEY, second)


def test_a_restarted_producer_is_taken_at_once_and_its_old_session_refused(
    planner_key: Ed25519PrivateKey,
) -> None:
    wall = FakeWall()
    old = Sealer("pvo_planner", planner_key, wall_ns=wall)
    captured = [old.seal(KEY, f"old {i}".encode()) for i in range(5)]
    verifier = verifier_for(planner_key)
    for message in captured[:3]:
        verifier.open(KEY, message)
    new = Sealer("pvo_planner", planner_key, wall_ns=wall)
    assert verifier.open(KEY, new.seal(KEY, b"new 0")).counter == 0
    for message in captured:  # even the ones never delivered before
        with pytest.raises(AuthError, match="superseded"):
            verifier.open(KEY, message)
    assert verifier.open(KEY, new.seal(KEY, b"new 1")).payload == b"new 1"


def test_a_session_never_seen_but_older_than_the_current_one_is_refused(
    planner_key: Ed25519PrivateKey,
) -> None:
    wall = FakeWall()
    earlier = Sealer("pvo_planner", planner_key, wall_ns=wall)
    capture = earlier.seal(KEY, b"captured yesterday")
    current = Sealer("pvo_planner", planner_key, wall_ns=wall)
    verifier = verifier_for(planner_key)
    verifier.open(KEY, current.seal(KEY, b"now"))
    with pytest.raises(AuthError, match="before the newest message"):
        verifier.open(KEY, capture)


def test_the_memory_of_superseded_epochs_is_bounded(planner_key: Ed25519PrivateKey) -> None:
    wall = FakeWall()
    verifier = verifier_for(planner_key)
    first = Sealer("pvo_planner", planner_key, wall_ns=wall)
    verifier.open(KEY, first.seal(KEY, b"x"))
    for _ in range(10 * RETIRED_EPOCHS):
        verifier.open(KEY, Sealer("pvo_planner", planner_key, wall_ns=wall).seal(KEY, b"x"))
    stream = verifier._streams[(KEY, "pvo_planner")]
    assert len(stream.retired) == RETIRED_EPOCHS


def test_a_stamp_far_ahead_is_refused_and_locks_nobody_out(
    planner_key: Ed25519PrivateKey,
) -> None:
    now = [5_000_000_000_000]
    verifier = Verifier(
        {"pvo_planner": planner_key.public_key()},
        {KEY: frozenset({"pvo_planner"})},
        wall_ns=lambda: now[0],
    )
    ahead = Sealer("pvo_planner", planner_key, wall_ns=lambda: now[0] + 3_600_000_000_000)
    with pytest.raises(AuthError, match="ahead of this clock"):
        verifier.open(KEY, ahead.seal(KEY, b"from the future"))
    honest = Sealer("pvo_planner", planner_key, wall_ns=lambda: now[0])
    assert verifier.open(KEY, honest.seal(KEY, b"now")).payload == b"now"
    within = Sealer("pvo_planner", planner_key, wall_ns=lambda: now[0] + 500_000_000)
    assert verifier.open(KEY, within.seal(KEY, b"half a second ahead")).counter == 0


def test_sessions_of_a_shared_identity_live_side_by_side() -> None:
    operator = Ed25519PrivateKey.generate()
    estop = "pvonav/r0/control/estop"
    wall = FakeWall()
    verifier = Verifier(
        {"operator": operator.public_key()},
        {estop: frozenset({"operator"})},
        concurrent=frozenset({"operator"}),
    )
    first, second = (
        Sealer("operator", operator, wall_ns=wall),
        Sealer("operator", operator, wall_ns=wall),
    )
    early = second.seal(estop, b"second, sealed first")
    verifier.open(estop, first.seal(estop, b"first"))
    verifier.open(estop, early)  # a little older than the first's: another live session
    for _ in range(3):  # interleaved, each in its own order
        verifier.open(estop, first.seal(estop, b"engage"))
        verifier.open(estop, second.seal(estop, b"engage"))
    with pytest.raises(AuthError, match="not after"):
        verifier.open(estop, early)


def test_the_seq_baseline_starts_again_with_a_new_session_only() -> None:
    order = SeqBaseline("GridMsg.seq")
    a, b = Origin("bof_estimator", "aa"), Origin("bof_estimator", "bb")
    order.accept(10, a)
    with pytest.raises(ValueError, match=r"GridMsg\.seq: 3 not after 10"):
        order.check(3, a)
    order.check(0, b)  # a restarted estimator: no refusal
    order.accept(0, b)
    order.check(1, b)
    unsealed = SeqBaseline("LaserScan.seq")
    unsealed.accept(5, None)
    with pytest.raises(ValueError, match="not after"):
        unsealed.check(5, None)


# --- the bus -------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def creds_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_credentials(tmp_path_factory.mktemp("trust") / "creds")


def test_the_secure_bus_seals_what_it_puts_and_hands_on_only_what_verifies(
    creds_dir: Path,
) -> None:
    keys = Keys(prefix="pvonav", robot="r0")
    network = MemoryNetwork()
    refused: list[tuple[str, str]] = []
    planner = SecureBus(InMemoryBus(network), load_credentials(creds_dir, "pvo_planner"), keys)
    estimator = SecureBus(InMemoryBus(network), load_credentials(creds_dir, "bof_estimator"), keys)
    supervisor = SecureBus(
        InMemoryBus(network),
        load_credentials(creds_dir, "supervisor"),
        keys,
        on_refused=lambda key, error: refused.append((key, str(error))),
    )
    raw = InMemoryBus(network)
    got: list[Sample] = []
    with planner, estimator, supervisor, raw:
        supervisor.subscribe(keys.proposal, got.append)
        with planner.publisher(keys.proposal) as good, estimator.publisher(keys.proposal) as bad:
            good.put(b"from the planner")
            bad.put(b"from the estimator")
        with raw.publisher(keys.proposal) as unsealed:
            unsealed.put(b"raw bytes")
        with (
            supervisor.subscriber(keys.proposal) as mailbox,
            planner.publisher(keys.proposal) as again,
        ):
            again.put(b"pulled")
            pulled = mailbox.recv(timeout_s=1.0)
    assert [s.payload for s in got] == [b"from the planner", b"pulled"]
    assert got[0].origin is not None and got[0].origin.identity == "pvo_planner"
    assert pulled is not None and pulled.payload == b"pulled"
    assert [k for k, _ in refused] == [keys.proposal, keys.proposal]
    assert "may not publish" in refused[0][1] and "not sealed" in refused[1][1]


def test_cmd_vel_passes_the_secure_bus_as_it_came(creds_dir: Path) -> None:
    keys = Keys(prefix="pvonav", robot="r0")
    network = MemoryNetwork()
    sim = SecureBus(InMemoryBus(network), load_credentials(creds_dir, "sensor_sim"), keys)
    supervisor = SecureBus(InMemoryBus(network), load_credentials(creds_dir, "supervisor"), keys)
    got: list[bytes] = []
    with sim, supervisor:
        sim.subscribe(keys.cmd_vel, lambda s: got.append(s.payload))
        with supervisor.publisher(keys.cmd_vel) as pub:
            pub.put(b"PVC2 sealed elsewhere")
    assert got == [b"PVC2 sealed elsewhere"]


def test_every_key_a_service_publishes_has_a_producer_and_cmd_vel_only_the_supervisor() -> None:
    keys = Keys(prefix="p", robot="r")
    table = producers(keys)
    assert table[keys.cmd_vel] == {"supervisor"}
    assert table[keys.proposal] == {"pvo_planner"}
    assert table[keys.grid] == {"bof_estimator", "sensor_sim"}
    assert table[keys.estop] == {"operator"}
    assert table[keys.ground_truth] == {"sensor_sim"}
    for key in (keys.scan, keys.odometry, keys.supervisor_state, keys.goal, keys.nav_status):
        assert key in table
    assert not any("observer" in who or "router" in who for who in table.values())
