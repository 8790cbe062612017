"""``pi2 status``: the fleet at a glance, read from the status queryables of its workers and learners.

One :func:`snapshot` sends two queries, ``pi2/v1/status/run/*`` and ``pi2/v1/status/worker/*``
(target ALL, consolidation NONE; apart, as a secured router judges a query by its key expression),
and lists the worker tokens on the network; each reply is decoded and checked
(:mod:`pi2_dist.protocol.status`), and one whose key does not name the sender it describes is
refused. A worker with a token but no status reply (an older or foreign worker) is listed with what
its token says. Per worker, the runs' views are merged in: missed deadlines (summed over runs),
probation and quarantine (by any run).
"""

from __future__ import annotations

import time

import zenoh

from pi2_dist.protocol import keys
from pi2_dist.protocol import status as st
from pi2_dist.protocol.codec import CodecError

QUERY_TIMEOUT = 2.0
MAX_REPLIES = 8192  # replies buffered per query (a FIFO channel: Zenoh waits when it is full)


def snapshot(session: zenoh.Session, timeout: float = QUERY_TIMEOUT) -> dict:
    """Workers and runs on the network now, as plain data (what ``pi2 status --json`` prints)."""
    workers: dict[str, dict] = {}
    runs: dict[str, dict] = {}
    refused = 0
    pending = [session.get(k, zenoh.handlers.FifoChannel(MAX_REPLIES), target=zenoh.QueryTarget.ALL,
                           consolidation=zenoh.ConsolidationMode.NONE, timeout=timeout)
               for k in (keys.STATUS_RUNS, keys.STATUS_WORKERS)]
    for reply in (r for replies in pending for r in replies):
        if reply.ok is None:
            continue
        try:
            if len(reply.ok.payload) > st.MAX_STATUS_BYTES:  # told from its length, before a copy
                raise CodecError("status", f"status reply of {len(reply.ok.payload)} bytes")
            m = st.decode(reply.ok.payload.to_bytes())
            if isinstance(m, st.WorkerStatus):
                if str(reply.ok.key_expr) != keys.worker_status(m.worker):
                    raise CodecError("status", f"worker status of {m.worker} on {keys.printable(reply.ok.key_expr)}")
                workers[m.worker] = _worker(m)
            else:
                if str(reply.ok.key_expr) != keys.run_status(m.run):
                    raise CodecError("status", f"run status of {m.run} on {keys.printable(reply.ok.key_expr)}")
                runs[m.run] = _run(m)
        except CodecError:
            refused += 1
    for reply in session.liveliness().get(keys.WORKERS, timeout=timeout):
        if reply.ok is None:
            continue
        try:
            caps = keys.parse_worker_token(str(reply.ok.key_expr))
        except keys.InvalidName:
            continue
        if caps.worker not in workers:
            workers[caps.worker] = {"worker": caps.worker, "kind": caps.kind, "host": None, "threads": None,
                                    "concurrency": caps.concurrency, "tasks": list(caps.tasks), "executed": None,
                                    "rollouts_per_s": None, "busy": None, "queued": None, "runs": [],
                                    "uptime_s": None, "status": "token only"}
    for w in workers.values():
        w.update(missed=0, probation=[], quarantined=[], serving=[])
    for r in runs.values():
        for name in r["workers"]:
            if name in workers:
                workers[name]["serving"].append(r["run"])
        for name, n in r["missed"].items():
            if name in workers:
                workers[name]["missed"] += n
        for key in ("probation", "quarantined"):
            for name in r[key]:
                if name in workers:
                    workers[name][key].append(r["run"])
    return {"time": time.time(), "workers": [workers[k] for k in sorted(workers)],
            "runs": [runs[k] for k in sorted(runs)], "refused": refused}


def _worker(m: st.WorkerStatus) -> dict:
    return {"worker": m.worker, "kind": m.kind, "host": m.host, "threads": m.threads, "concurrency": m.concurrency,
            "tasks": list(m.tasks), "executed": m.executed, "rollouts_per_s": m.rollouts_per_s, "busy": m.busy,
            "queued": m.queued, "runs": list(m.runs), "uptime_s": m.uptime_s, "status": "up"}


def _run(m: st.RunStatus) -> dict:
    return {"run": m.run, "task": m.task, "algo": m.algo, "state": m.state, "update": m.update, "updates": m.updates,
            "rollouts": m.rollouts, "elapsed_s": m.elapsed_s, "eta_s": m.eta_s, "cost": m.cost, "sigma": m.sigma,
            "via_error": m.via_error, "workers": list(m.workers), "missed": dict(m.missed),
            "probation": list(m.probation), "quarantined": list(m.quarantined), "reassigned": m.reassigned,
            "rollouts_per_s": m.rollouts_per_s}


def _num(x, fmt: str, none: str = "—") -> str:
    return none if x is None else format(x, fmt)


def _table(title: str, columns, names: tuple[str, ...]):
    """A borderless table; every column but the ``names`` ones (which shrink first) keeps its header's width."""
    from rich.table import Table

    t = Table(title=title, title_justify="left", box=None, pad_edge=False)
    for col, just in columns:
        t.add_column(col, justify=just, no_wrap=True, overflow="ellipsis", min_width=None if col in names else len(col))
    return t


def render(snap: dict):
    """The snapshot as two rich tables (workers, runs) in one renderable; fits 80 columns for a
    handful of runs (longer names are cut with an ellipsis)."""
    from rich.console import Group
    from rich.text import Text

    wt = _table(f"workers ({len(snap['workers'])})",
                (("worker", "left"), ("kind", "left"), ("thr", "right"), ("rollouts/s", "right"), ("busy", "right"),
                 ("queue", "right"), ("missed", "right"), ("serving", "left"), ("trust", "left")),
                ("worker", "serving"))
    for w in snap["workers"]:
        trust = ("quarantined" if w["quarantined"] else "probation" if w["probation"] else
                 "?" if w["status"] != "up" else "ok")
        name = w["worker"] if not w["host"] else f"{w['worker']}@{w['host']}"
        busy = "—" if w["busy"] is None else f"{100 * w['busy']:.0f}%"
        wt.add_row(*map(Text, (name, w["kind"], _num(w["threads"], "d"), _num(w["rollouts_per_s"], ".1f"), busy,
                               _num(w["queued"], "d"), str(w["missed"]), ",".join(w["serving"]) or "—", trust)))
    rt = _table(f"runs ({len(snap['runs'])})",
                (("run", "left"), ("task", "left"), ("updater", "left"), ("update", "right"), ("cost", "right"),
                 ("via cm", "right"), ("rollouts/s", "right"), ("workers", "right"), ("ETA", "right")),
                ("run", "task"))
    for r in snap["runs"]:
        eta = ("done" if r["state"] == "done" else "waiting" if r["state"] == "waiting" else "—"
               if r["eta_s"] is None else f"{r['eta_s']:.0f} s" if r["eta_s"] < 600 else f"{r['eta_s'] / 60:.0f} min")
        rt.add_row(*map(Text, (r["run"], r["task"], r["algo"], f"{r['update']}/{r['updates']}", _num(r["cost"], ".4g"),
                               _num(None if r["via_error"] is None else 100 * r["via_error"], ".2f"),
                               _num(r["rollouts_per_s"], ".0f"), str(len(r["workers"])), eta)))
    foot = Text(time.strftime("%H:%M:%S", time.localtime(snap["time"]))
                + (f"  ({snap['refused']} status replies refused)" if snap["refused"] else ""), style="dim")
    return Group(wt, Text(""), rt, foot)
