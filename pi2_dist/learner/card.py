"""The learner's side of the task card: a queryable on ``pi2/v1/run/<run>/card`` answering the run's
card (:mod:`pi2_dist.protocol.card`), encoded once when the run starts."""

from __future__ import annotations

import logging

import zenoh

from pi2_dist.core.task import Task
from pi2_dist.protocol import card, keys
from pi2_dist.transport.session import guarded


def serve(session: zenoh.Session, run: str, task: Task, log: logging.Logger):
    """Declare the run's card queryable; returns it (the caller undeclares it)."""
    data = card.encode(card.build(task, run))
    key = keys.card(run)

    def on_query(query: zenoh.Query) -> None:
        query.reply(key, data)

    return session.declare_queryable(key, guarded("card query", log)(on_query))
