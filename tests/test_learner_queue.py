"""The learner's queue of results waiting for its thread: bounded by count and by payload bytes, the
bytes counted as events are queued and taken (under the queue's own lock, as ``queue.Queue`` keeps
its count)."""

from __future__ import annotations

import queue

import pytest

from pi2_dist.learner.distributed import _ResultQueue


def test_it_refuses_past_either_bound_and_frees_room_as_events_are_taken():
    q = _ResultQueue(3, 100)
    assert q.offer(("result", "a", 60)) is None
    assert "bytes" in q.offer(("result", "b", 41))  # 101 bytes: refused, nothing queued
    assert q.qsize() == 1 and q.bytes == 60
    assert q.offer(("result", "b", 40)) is None and q.bytes == 100
    assert q.get_nowait()[1] == "a" and q.bytes == 40
    assert q.offer(("decline", "c", 0)) is None and q.offer(("decline", "d", 0)) is None
    assert "3 events" in q.offer(("decline", "e", 0))  # the count bound
    assert [q.get(timeout=1)[1] for _ in range(3)] == ["b", "c", "d"] and q.bytes == 0
    with pytest.raises(queue.Empty):
        q.get_nowait()


def test_a_batch_taken_at_once_keeps_its_order_and_counts_against_both_bounds_until_handled():
    q = _ResultQueue(3, 100)
    assert q.offer(("result", "a", 30)) is None and q.offer(("result", "b", 50)) is None
    batch = q.take_all()
    assert [e[1] for e in batch] == ["a", "b"] and q.qsize() == 0 and q.take_all() == []
    assert "bytes" in q.offer(("result", "c", 21))  # 80 bytes in hand + 21 > 100
    assert q.offer(("result", "c", 20)) is None
    assert "3 events" in q.offer(("decline", "d", 0))  # 2 in hand + 1 waiting
    q.handled(batch)
    assert q.bytes == 20 and q.offer(("decline", "d", 0)) is None and q.offer(("decline", "e", 0)) is None
    assert [e[1] for e in q.take_all()] == ["c", "d", "e"]
