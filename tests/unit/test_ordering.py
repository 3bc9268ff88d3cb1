"""seq must increase per producer; a restarted producer (seq back, stamp later) is let in."""

from __future__ import annotations

import pytest

from shared.messages import CodecError
from shared.ordering import SeqOrder


def test_increasing_seqs_are_accepted_and_repeats_refused() -> None:
    order = SeqOrder(what="GridMsg")
    assert not order.check(seq=0, stamp_ns=100)
    assert not order.check(seq=1, stamp_ns=200)
    with pytest.raises(CodecError, match=r"GridMsg.seq: 1 not after 1"):
        order.check(seq=1, stamp_ns=200)
    with pytest.raises(CodecError, match="not after"):
        order.check(seq=0, stamp_ns=150)  # late delivery of an old one


def test_a_restarted_producer_is_let_in_at_once() -> None:
    order = SeqOrder(what="LaserScan")
    for seq in range(291):
        order.check(seq=seq, stamp_ns=1_000 + seq)
    # The producer restarts: seq 0 again, stamped after everything before.
    assert order.check(seq=0, stamp_ns=5_000)
    assert order.restarts == 1
    assert not order.check(seq=1, stamp_ns=5_100)
    # Its predecessor's messages, replayed or late, stay refused.
    with pytest.raises(CodecError):
        order.check(seq=290, stamp_ns=1_290)
    with pytest.raises(CodecError):
        order.check(seq=1, stamp_ns=5_100)


def test_forget_starts_again() -> None:
    order = SeqOrder(what="Twist")
    order.check(seq=10, stamp_ns=10)
    order.forget()
    assert not order.check(seq=0, stamp_ns=0)
