"""Mailboxes between transport threads and the companion loop: per (peer, k) retention,
stale/duplicate drops, latest-per-peer with age, thread safety."""

from __future__ import annotations

import threading

import pytest

from estimator.mailbox import DropCounters, LatestMailbox, StepMailbox


def test_messages_are_kept_per_peer_and_step() -> None:
    box: StepMailbox[str] = StepMailbox(keep_steps=4)
    assert box.put(2, 10, "a")
    assert box.put(3, 10, "b")
    assert box.put(2, 11, "c")  # a peer one step ahead does not replace its step-10 message
    assert box.at(10) == {2: "a", 3: "b"}
    assert box.at(11) == {2: "c"}
    assert box.at(12) == {}


def test_old_steps_fall_out_of_the_window_and_late_ones_are_stale() -> None:
    drops = DropCounters()
    box: StepMailbox[int] = StepMailbox(keep_steps=3, drops=drops)
    for k in range(10):
        box.put(1, k, k)
    assert box.at(6) == {} and box.at(7) == {1: 7} and box.at(9) == {1: 9}
    box.forget_before(9)
    assert box.at(8) == {}
    assert not box.put(2, 8, 8)  # arrived after step 8 was fused
    assert drops.snapshot() == {"stale": 1}


def test_duplicates_are_dropped_and_the_first_kept() -> None:
    box: StepMailbox[str] = StepMailbox()
    assert box.put(4, 1, "first")
    assert not box.put(4, 1, "second")
    assert box.at(1) == {4: "first"}
    assert box.drops.snapshot() == {"duplicate": 1}


def test_newest_and_reset() -> None:
    box: StepMailbox[str] = StepMailbox()
    assert box.newest() is None
    box.put(3, 5, "x")
    box.put(2, 7, "y")
    box.put(3, 7, "z")
    assert box.newest() == (7, 2, "y")
    assert box.newest(sender=3) == (7, 3, "z")
    box.forget_before(100)
    box.reset()  # fleet time went back: old floors no longer apply
    assert box.put(1, 0, "again")


def test_keep_steps_must_be_positive() -> None:
    with pytest.raises(ValueError, match="keep_steps"):
        StepMailbox(keep_steps=0)


def test_latest_mailbox_reports_age_from_the_clock() -> None:
    now = [100.0]
    box: LatestMailbox[str] = LatestMailbox(clock=lambda: now[0])
    assert box.get(1) is None
    box.put(1, "p1")
    now[0] = 100.5
    box.put(2, "p2")
    now[0] = 101.25
    assert box.get(1) == ("p1", 1.25)
    assert box.fresh(1.0) == {2: "p2"}
    box.put(1, "p1b")
    assert box.get(1) == ("p1b", 0.0)
    box.discard(1)
    assert box.get(1) is None


def test_concurrent_puts_lose_nothing() -> None:
    box: StepMailbox[int] = StepMailbox(keep_steps=1000)
    drops = DropCounters()

    def writer(sender: int) -> None:
        for k in range(500):
            box.put(sender, k, k)
            drops.add("x")

    threads = [threading.Thread(target=writer, args=(s,)) for s in range(1, 5)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert all(box.at(k) == {1: k, 2: k, 3: k, 4: k} for k in range(500))
    assert drops.total() == 2000
