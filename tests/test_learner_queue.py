"""The learner's queue of results waiting for its thread: bounded by count and by payload bytes, the
bytes counted as events are queued and taken (under the queue's own lock, as ``queue.Queue`` keeps
its count)."""

from __future__ import annotations

import queue
import threading
import time

import pytest

from pi2_dist.learner.distributed import _ResultQueue, _take_all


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


def test_taking_everything_at_once_keeps_the_order_frees_the_bytes_and_wakes_a_waiting_put():
    q = _ResultQueue(2, 100)
    assert q.offer(("result", "a", 30)) is None and q.offer(("result", "b", 50)) is None
    assert _take_all(q) == [("result", "a", 30), ("result", "b", 50)] and q.bytes == 0 and q.qsize() == 0
    assert _take_all(q) == []
    control = queue.Queue(maxsize=1)  # the liveliness queue is a plain one: a put blocked on its bound
    control.put("up")
    done = threading.Event()

    def put_second() -> None:
        control.put("down", timeout=5)
        done.set()

    t = threading.Thread(target=put_second)
    t.start()
    time.sleep(0.2)  # the second put is waiting for room
    assert not done.is_set()
    assert _take_all(control) == ["up"]
    assert done.wait(5) and _take_all(control) == ["down"]
    t.join()
