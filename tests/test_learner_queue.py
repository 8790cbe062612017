"""The learner's queue of results waiting for its thread: bounded by count and by payload bytes, and
its byte count exact while Zenoh callbacks on several threads offer and the learner thread takes."""

from __future__ import annotations

import queue
import sys
import threading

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


@pytest.mark.parametrize("round_", range(6))  # (a lost update shows in a round or two of six, or more)
def test_the_byte_count_stays_exact_under_concurrent_offers_and_takes(round_):
    old = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)  # thread switches between almost every bytecode: a lost update would show
    try:
        q = _ResultQueue(64, 64 * 7)
        offered, refused, taken, seen = [0] * 4, [0] * 4, [], set()
        stop = threading.Event()

        def offer(k):
            for i in range(20000):
                if q.offer(("result", i, 7)) is None:
                    offered[k] += 1
                else:
                    refused[k] += 1
                seen.add(q.bytes)

        def take():
            n = 0
            while not stop.is_set() or q.qsize():
                try:
                    q.get(timeout=0.01)
                    n += 1
                except queue.Empty:
                    pass
            taken.append(n)

        consumer = threading.Thread(target=take)
        producers = [threading.Thread(target=offer, args=(k,)) for k in range(4)]
        consumer.start()
        for p in producers:
            p.start()
        for p in producers:
            p.join()
        stop.set()
        consumer.join()
    finally:
        sys.setswitchinterval(old)
    assert sum(offered) + sum(refused) == 80000 and sum(refused) > 0  # the bound was reached
    assert taken == [sum(offered)] and q.bytes == 0 and q.qsize() == 0
    assert min(seen) >= 0 and max(seen) <= q.max_bytes
