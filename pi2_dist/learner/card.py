"""The learner's side of the task card: a queryable on ``pi2/v1/run/<run>/card`` answering the run's
card (:mod:`pi2_dist.protocol.card`), encoded once when the run starts. A task whose card cannot be
built (its ``Task.card()`` raises, or gives what the card's schema refuses) does not stop the run: the
queryable then answers with an error reply, and workers that need a card decline the run."""

from __future__ import annotations

import logging

import zenoh

from pi2_dist.core.task import Task
from pi2_dist.protocol import card, keys
from pi2_dist.transport.session import guarded


def serve(session: zenoh.Session, run: str, task: Task, log: logging.Logger):
    """Declare the run's card queryable; returns it (the caller undeclares it)."""
    key = keys.card(run)
    try:
        data, error = card.encode(card.build(task, run)), b""
    except Exception as e:  # noqa: BLE001 - a task's own code: say what, keep the run going
        log.warning("task %s has no task card (%s: %s): workers that need one will decline", task.name,
                    type(e).__name__, keys.printable(e))
        data, error = b"", f"task {task.name} has no task card".encode()

    def on_query(query: zenoh.Query) -> None:
        if data:
            query.reply(key, data)
        else:
            query.reply_err(error)

    return session.declare_queryable(key, guarded("card query", log)(on_query))
