"""The cost of verification by recomputation in ``pi2 local``: the same run with checks off, at the
default rate and with every rollout checked, interleaved in rounds.

Each run is ``pi2 local`` through its Python API (as :mod:`.local`), long enough that the sampled
checks of the default rate (5 % of the rollouts) hit a steady share of the updates. Every worker
starts on probation (all its rollouts checked before their update is applied, on the learner while
no other worker is trusted), so the steady state is measured only from the update after the one at
which every worker was trusted and had rows in the update — the same window in every run of a round
(the latest such update of the round, at least the warm-up). A round in which some run never gets
there, or whose window is shorter than half the measured updates, or has an update some member
delivered nothing to, is reported and left out of the ratios (a worker sitting out part of a run
measures the scheduler, not verification); ``verify_lead`` updates more per run leave room for a
worker that joins in late. The probation phase (the updates up to the one at which every worker was
trusted) is reported on its own: the learner's ask → tell of those updates, against the same updates
of the run without checks. A trusted worker's sampled checks settle while later updates run; an
update "with a check" is one during which at least one check was settled (its rollouts compared).
"""

from __future__ import annotations

import logging
import math
import statistics
import tempfile
import time
from pathlib import Path

from pi2_dist.learner.distributed import LearnerConfig
from pi2_dist.learner.verify import PROBATION, RATE
from pi2_dist.supervisor.local import run_local as pi2_local

from .common import BenchConfig, Measurement, TimedTell, merge, record

# (name, rate, probation): what the section compares
MODES = (("off", 0.0, 0), ("default", RATE, PROBATION), ("all", 1.0, PROBATION))


class Trace:
    """Per ``tell`` (update): whether every worker was trusted by then, how many workers delivered rows
    to it (of how many members) and the verifier's counts (checks settled so far)."""

    def __init__(self, learner, timed: TimedTell) -> None:
        self.learner, self.timed = learner, timed
        self.trusted: list[bool] = []
        self.shared: list[bool] = []  # every member delivered rows to the update (as far as it has rows)
        self.checked: list[int] = []  # cumulative rollouts checked when each tell ran
        self.on_learner: list[int] = []  # cumulative rollouts recomputed on the learner
        learner.opt.tell = self

    def __call__(self, update, q, *a, **kw):
        out = self.timed(update, q, *a, **kw)
        lr = self.learner
        self.trusted.append(all(lr.verifier.trusted(n) for n in lr.sched.workers))
        done = lr.sched.done
        self.shared.append(len({r.worker for r in done.values()}) >= min(len(lr.sched.workers), len(done)))
        self.checked.append(lr.verifier.stats["checked"])
        self.on_learner.append(lr.verifier.stats["on_learner"])
        return out

    def trusted_at(self) -> int | None:
        """The first update whose tell ran with every worker trusted (its checks were the last of probation)."""
        return next((k for k, t in enumerate(self.trusted) if t), None)

    def steady_at(self) -> int | None:
        """The first update with every worker trusted and every worker's rows in it (None: never — a
        worker took no part in the run)."""
        return next((k for k, (t, s) in enumerate(zip(self.trusted, self.shared)) if t and s), None)


def probation_updates(cfg: BenchConfig, workers: int) -> int:
    """Updates a worker needs to deliver ``PROBATION`` rollouts at an even share, plus slack."""
    per_worker = max(1, (cfg.rollouts - cfg.reuse + 1) // workers)
    return math.ceil(PROBATION / per_worker) + 2


def run_one(cfg: BenchConfig, mode: str, rate: float, probation: int, updates: int) -> dict:
    """One ``pi2 local`` run of ``updates`` updates with these verification settings: the per-update
    timing (cycle between tell returns, the learner's ask → tell), its trace and the curve."""
    holder: dict = {}
    with tempfile.TemporaryDirectory(prefix="pi2-bench-verify-") as tmp:
        lcfg = LearnerConfig(task=cfg.task, updates=updates, rollouts=cfg.rollouts, seed=cfg.seed,
                             out=Path(tmp) / "run", reuse=cfg.reuse, noise="rollout", annealing="linear",
                             progress=False, verify=rate, probation=probation,
                             run_id=f"bench-verify-{mode}-{time.time_ns() % 10**8}")

        def on_learner(learner) -> None:
            timed = TimedTell(learner.opt)
            holder["learner"], holder["timed"] = learner, timed
            holder["trace"] = Trace(learner, timed)
            settled = getattr(learner, "_settled", None)
            if settled is not None:  # the end of the run: the last update's checks still out are settled

                def settled_w(*a, **kw):
                    done = settled(*a, **kw)
                    if done:
                        holder["settled"] = time.perf_counter()
                    return done

                learner._settled = settled_w

        pi2_log = logging.getLogger("pi2")
        level = pi2_log.level
        pi2_log.setLevel(logging.WARNING)
        t0 = time.perf_counter()
        try:
            curve = pi2_local(lcfg, workers=cfg.workers, threads=1, on_learner=on_learner)
        finally:
            pi2_log.setLevel(level)
        wall = time.perf_counter() - t0
    learner, timed, trace = holder["learner"], holder["timed"], holder["trace"]
    return {"mode": mode, "rate": rate, "probation": probation, "wall": wall, "timed": timed, "trace": trace,
            "update_s": {int(u): float(e["update_s"]) for u, e in learner.timing.items()},
            "stats": dict(learner.verifier.stats), "costs": [r.cost for r in curve],
            "quarantined": learner.verifier.quarantined_workers(), "settled": holder.get("settled")}


def measure(run: dict, start: int) -> Measurement:
    """The updates from ``start`` on of one run as a :class:`Measurement` (cycles between tell returns)."""
    timed, tr = run["timed"], run["trace"]
    m = Measurement(f"verify_{run['mode']}", note=f"pi2 local, verify={run['rate']:g}, probation={run['probation']}")
    for k in range(max(start, 1), len(timed.ends)):
        record(m, k, start, timed.rows[k], timed.ends[k] - timed.ends[k - 1], timed.times[k])
    m.costs = run["costs"]
    # the checks still out after the last update are part of the run: the time until they are settled
    # counts in the throughput (with no checks out it is the last update's bookkeeping, in every mode)
    tail = run["settled"] - timed.ends[-1] if run.get("settled") and timed.ends else 0.0
    m.seconds += max(tail, 0.0)
    checked = [tr.checked[k] - tr.checked[k - 1] for k in range(max(start, 1), len(tr.checked))]
    here = [tr.on_learner[k] - tr.on_learner[k - 1] for k in range(max(start, 1), len(tr.on_learner))]
    unshared = sum(1 for k in range(max(start, 1), len(tr.shared)) if not tr.shared[k])
    with_check = [dt for dt, c in zip(m.update_s, checked) if c]
    without = [dt for dt, c in zip(m.update_s, checked) if not c]
    m.breakdown = {
        "updates_measured": len(m.update_s),
        "updates_not_shared": unshared,  # updates of the window some member delivered nothing to
        "rollouts_checked": sum(checked),
        "rollouts_recomputed_on_learner": sum(here),
        "updates_with_a_check": len(with_check),
        "update_ms_median_with_check": round(1e3 * statistics.median(with_check), 3) if with_check else None,
        "update_ms_median_without_check": round(1e3 * statistics.median(without), 3) if without else None,
        "update_ms_mean_with_check": round(1e3 * statistics.fmean(with_check), 4) if with_check else None,
        "update_ms_mean_without_check": round(1e3 * statistics.fmean(without), 4) if without else None,
        "settle_tail_ms": round(1e3 * tail, 3),
    }
    # the checks fall on random updates (the learner's secret draw), so within one run the updates in which
    # no check settled are a control group under the same load: the run's time had it checked nothing
    # (the tail stays out of it: counted as verification's, which overstates it by the last bookkeeping, < 1 ms)
    m.breakdown["seconds_if_unchecked"] = round(len(m.update_s) * statistics.fmean(without), 6) if without else None
    return m


class Section:
    """The section's rounds (:meth:`round`, called inside ``pi2 bench``'s interleaved rounds) and the
    report part (:meth:`report`)."""

    def __init__(self, cfg: BenchConfig, say=print) -> None:
        self.cfg, self.say = cfg, say
        self.updates = cfg.warmup + probation_updates(cfg, cfg.workers) + cfg.verify_lead + cfg.verify_updates
        self.per: dict[str, list[Measurement]] = {name: [] for name, _, _ in MODES}
        self.stats: dict[str, list[dict]] = {name: [] for name, _, _ in MODES}
        self.prob: list[dict] = []
        self.curves: dict[str, list] = {}
        self.quarantined: dict[str, dict] = {}
        self.left_out: list[int] = []  # rounds in which some run did not have every worker at work

    def round(self, r: int) -> None:
        """One run of every mode, in an order rotated by round (drift within a round hits each alike)."""
        cfg, say = self.cfg, self.say
        order = MODES[r % len(MODES):] + MODES[: r % len(MODES)]
        runs = {name: run_one(cfg, name, rate, p, self.updates) for name, rate, p in order}
        at = {name: run["trace"].steady_at() for name, run in runs.items()}
        never = [n for n, a in at.items() if a is None]
        # the steady state: from the update after every worker of every run of the round was trusted and
        # had rows in one update; a round whose window is shorter than half the measured updates, or in
        # which a member delivered nothing to some update of the window, is reported and left out of the
        # ratios
        start = max([cfg.warmup] + [a + 1 for a in at.values() if a is not None])
        for name, run in runs.items():
            self.per[name].append(measure(run, start))
        unshared = {n: m[-1].breakdown["updates_not_shared"] for n, m in self.per.items()}
        short = self.updates - start < cfg.verify_updates / 2
        if never or short or any(unshared.values()):
            self.left_out.append(r)
            say(f"  [{r + 1}/{cfg.rounds}] left out of the ratios: "
                + (f"never every worker trusted and at work in {never}; " if never else "")
                + (f"window only updates {start}-{self.updates}; " if short else "")
                + f"updates of the window a member delivered nothing to: {unshared}")
            self.curves.setdefault(name, run["costs"])
            self.stats[name].append(run["stats"])
            if run["quarantined"]:
                self.quarantined[name] = run["quarantined"]
        # the probation phase: ask -> tell of the updates up to the one at which the default run's workers
        # were all trusted, in every run (the same updates); it counts only if every run had every worker
        # at work in them
        tr = runs["default"]["trace"]
        n = (tr.trusted_at() if tr.trusted_at() is not None else len(tr.trusted) - 1) + 1
        clean = all(all(run["trace"].shared[:n]) for run in runs.values())
        self.prob.append({"updates": n, "steady_at": at, "window_from": start, "clean": clean,
                          **{f"{name}_s": round(sum(run["update_s"].get(u, 0.0) for u in range(n)), 6)
                             for name, run in runs.items()},
                          "default_checked": tr.checked[n - 1], "default_on_learner": tr.on_learner[n - 1]})
        ms = {n: self.per[n][-1] for n in self.per}
        p = self.prob[-1]
        off = ms["off"].rollouts_per_s or float("nan")
        say(f"  [{r + 1}/{cfg.rounds}] verify " + "  ".join(f"{n} {m.rollouts_per_s:7.1f}" for n, m in ms.items())
            + f" rollouts/s (updates {start}-{self.updates}); default/off "
            f"{ms['default'].rollouts_per_s / off:.3f}, all/off "
            f"{ms['all'].rollouts_per_s / off:.3f}; probation phase ({p['updates']} updates) "
            f"{1e3 * p['default_s']:.1f} ms, {1e3 * p['off_s']:.1f} ms without checks"
            + (f"; default against its own unchecked updates {1 - d.breakdown['seconds_if_unchecked'] / d.seconds:.1%}"
               if (d := ms["default"]).breakdown["seconds_if_unchecked"] and d.seconds > 0 else ""))

    def report(self) -> dict:
        """Rollouts/s and counts over the rounds in which every run had every worker at work (all rounds
        if there is none such); the per-round ratios of every round."""
        per, prob = self.per, self.prob
        out: dict = {"updates_per_run": self.updates, "rate": RATE, "probation": PROBATION}
        keep = [r for r in range(len(per["off"])) if r not in self.left_out] or list(range(len(per["off"])))
        out["rounds_left_out"] = self.left_out
        out["rounds_in_ratios"] = keep
        for name in per:
            ms = [per[name][r] for r in keep]
            s = merge(ms).summary()
            s["rounds_rollouts_per_s"] = [round(m.rollouts_per_s, 2) for m in per[name]]
            for key in ("updates_measured", "updates_not_shared", "rollouts_checked", "rollouts_recomputed_on_learner",
                        "updates_with_a_check", "seconds_if_unchecked"):
                vals = [m.breakdown[key] for m in ms if m.breakdown[key] is not None]
                s[key] = round(sum(vals), 6) if vals else None  # totals over the rounds kept
            s["run_stats"] = self.stats[name]
            out[name] = s
        for name in ("default", "all"):
            ratios = [a.rollouts_per_s / b.rollouts_per_s for a, b in zip(per[name], per["off"])]
            out[name]["vs_off_by_round"] = [round(x, 4) for x in ratios]
            kept = [ratios[r] for r in keep]
            out[name]["vs_off_median"] = round(statistics.median(kept), 4)
            out[name]["cost_median"] = round(1.0 - statistics.median(kept), 4)
            within = [1.0 - m.breakdown["seconds_if_unchecked"] / m.seconds for r, m in enumerate(per[name])
                      if r in keep and m.breakdown["seconds_if_unchecked"] is not None and m.seconds > 0]
            if within:  # the control group of the run's own unchecked updates (same load, interleaved)
                out[name]["cost_within_run_by_round"] = [round(x, 4) for x in within]
                out[name]["cost_within_run_median"] = round(statistics.median(within), 4)
                ms = [per[name][r] for r in keep]
                pooled = sum(m.breakdown["seconds_if_unchecked"] or 0.0 for m in ms)
                out[name]["cost_within_run_pooled"] = round(1.0 - pooled / sum(m.seconds for m in ms), 4)
            out[name]["share_of_updates_with_a_check"] = round(
                out[name]["updates_with_a_check"] / max(out[name]["updates_measured"], 1), 4)
        prob = [p for p in prob if p["clean"]] or prob
        out["probation_phase"] = {
            "rounds_counted": len(prob),
            "updates_median": statistics.median(p["updates"] for p in prob),
            **{f"{n}_ms_median": round(1e3 * statistics.median(p[f"{n}_s"] for p in prob), 3) for n in per},
            "extra_ms_by_round": [round(1e3 * (p["default_s"] - p["off_s"]), 3) for p in prob], "rounds": self.prob}
        ref = self.curves.get("off")
        out["curves_equal"] = {k: v == ref for k, v in self.curves.items()}
        out["quarantined"] = self.quarantined
        d, pr = out["default"], out["probation_phase"]
        self.say(f"verification cost at the default rate past probation: {d['cost_median']:.1%} (rounds "
                 f"{d['vs_off_by_round']}, {len(keep)} of them in the median; against the run's own unchecked updates "
                 f"{d.get('cost_within_run_pooled', float('nan')):.1%}); all: {out['all']['cost_median']:.1%}; probation phase "
                 f"{pr['updates_median']:g} updates, {statistics.median(pr['extra_ms_by_round']):+.1f} ms")
        return out
