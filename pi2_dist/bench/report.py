"""Run every measurement of ``pi2 bench`` in one process, one after the other on the same cores, and
turn them into the report (a JSON-able dict), the table and the scaling plot."""

from __future__ import annotations

import logging
import math
import os
import platform
import statistics
import time
from collections.abc import Callable

from pi2_dist.core import registry

from . import baselines, wire
from .common import BenchConfig, merge

log = logging.getLogger("pi2.bench")

SECTIONS = ("raw", "local", "pool", "ray", "latency", "wire", "capacity", "scaling", "work", "verify", "fleet")


def machine() -> dict:
    """What the numbers were measured on."""
    import mujoco
    import numpy

    cpu = platform.processor() or ""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    try:
        import ray

        ray_v = ray.__version__
    except Exception:
        ray_v = None
    return {"cpu": cpu, "cores": os.cpu_count(), "load_avg": list(os.getloadavg()), "python": platform.python_version(),
            "numpy": numpy.__version__, "mujoco": mujoco.__version__, "zenoh": _version("eclipse-zenoh"),
            "ray": ray_v, "platform": platform.platform(), "time_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}


def _version(dist: str) -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version(dist)
    except PackageNotFoundError:
        return "?"


def run_bench(cfg: BenchConfig, *, say: Callable[[str], None] = print, scaling: tuple[int, ...] = ()) -> dict:
    """All sections of ``cfg.sections`` → the report dict (see ``docs/performance.md``)."""
    from .capacity import run_capacity
    from .local import run_local
    from .raw import run_raw, run_sim_only
    from .verify import Section as VerifySection
    from .work import learner_work

    sec = set(cfg.sections)
    task = registry.make(cfg.task)
    lay = task.layout
    rep: dict = {"machine": machine(), "config": cfg.to_dict(),
                 "task": {"name": cfg.task, "describe": task.describe(), "params": lay.n_dof * lay.n_basis,
                          "n_steps": lay.n_steps, "rollouts_per_update": cfg.rollouts - cfg.reuse + 1}}
    thr: dict = {}
    curves: dict = {}
    notes: list[str] = []
    rounds: dict[str, list] = {}  # mode -> its Measurement of every round

    def keep(m, r: int) -> None:
        rounds.setdefault(m.mode, []).append(m)
        curves.setdefault(m.mode, m.costs)
        s = m.summary()
        say(f"  [{r + 1}/{cfg.rounds}] {m.mode:6s} {m.rollouts_per_s:10.1f} rollouts/s   update "
            f"{s['update_ms_median']:8.3f} ms   tell {s['tell_ms_median']:.3f} ms")

    say(f"pi2 bench: {cfg.task} ({task.describe()}), W={cfg.workers}, K={cfg.rollouts}, reuse={cfg.reuse}, "
        f"U={cfg.updates}+{cfg.warmup} warm-up, {cfg.rounds} interleaved rounds")
    if "raw" in sec:
        thr["sim_only"] = run_sim_only(cfg).summary()
        say(f"  sim_only  {thr['sim_only']['rollouts_per_s']:10.1f} rollouts/s   (one batch of 64, no learner)")
    wire_counts: dict = {}
    pool_runner = ray_runner = None
    lat_rounds: dict[str, list] = {}
    ver = VerifySection(cfg, say) if "verify" in sec else None
    try:
        if "pool" in sec:
            pool_runner = baselines.PoolRunner(cfg.workers)
        if "ray" in sec:
            why = baselines.ray_available()
            if why:
                notes.append(why)
                say("  " + why)
            else:
                ray_runner = baselines.RayRunner(cfg.workers)
        kw = dict(task_name=cfg.tiny_task, rollouts=cfg.tiny_rollouts, reuse=0, updates=cfg.tiny_updates)
        for r in range(cfg.rounds):  # interleaved, so that a change of load hits every mode alike
            if "raw" in sec:
                keep(run_raw(cfg), r)
            if "local" in sec:
                m, wc = run_local(cfg, monitor="wire" in sec and r == 0)
                wire_counts = wc or wire_counts
                keep(m, r)
            if ver is not None:
                ver.round(r)
            if pool_runner is not None:
                keep(pool_runner.run(cfg), r)
            if ray_runner is not None:
                keep(ray_runner.run(cfg), r)
            if "latency" in sec:
                for mode, fn in (("raw", lambda: run_raw(cfg, **kw, threads=1)),
                                 ("local", lambda: run_local(cfg, **kw)[0]),
                                 ("pool", (lambda: pool_runner.run(cfg, **kw)) if pool_runner else None),
                                 ("ray", (lambda: ray_runner.run(cfg, **kw)) if ray_runner else None)):
                    if fn is not None:
                        m = fn()
                        lat_rounds.setdefault(mode, []).append(m)
                        say(f"  [{r + 1}/{cfg.rounds}] {mode:6s} tiny-task update {m.summary()['update_ms_median']:8.3f} ms")
    finally:
        if ray_runner is not None:
            ray_runner.close()
        if pool_runner is not None:
            pool_runner.close()
    for mode, ms in rounds.items():
        thr[mode] = merge(ms).summary()
        thr[mode]["rounds_rollouts_per_s"] = [round(m.rollouts_per_s, 2) for m in ms]
    if "raw" in rounds:
        thr["limit_rollouts_per_s"] = thr["raw"]["rollouts_per_s"]
        for mode in ("local", "pool", "ray"):
            if mode in rounds:  # the ratio within each round, then its median: robust to load drift
                per = [a.rollouts_per_s / b.rollouts_per_s for a, b in zip(rounds[mode], rounds["raw"])]
                thr[mode]["vs_raw_by_round"] = [round(x, 4) for x in per]
                thr[mode]["vs_raw_median"] = round(statistics.median(per), 4)
    if lat_rounds:
        lat = {}
        for mode, ms in lat_rounds.items():
            lat[mode] = merge(ms).summary()
            lat[mode]["rounds_update_ms"] = [m.summary()["update_ms_median"] for m in ms]
        rep["latency"] = lat
    rep["throughput"] = thr
    if ver is not None:
        rep["verify"] = ver.report()
    if "wire" in sec:
        w = {"measured": wire.per_rollout(wire_counts) if wire_counts else {},
             "result_B_per_rollout_codec": round(wire.result_bytes(task, metrics=1), 1), **wire.eps_design(task)}
        rep["wire"] = w
        say(f"bytes per rollout: {w['measured'].get('total_B', float('nan'))} on the wire "
            f"(result {w['measured'].get('result_B', '?')}); a design shipping ε: {w['eps_B']} "
            f"(D·B = {w['params']}, N = {w['n_steps']})")
    if "scaling" in sec and scaling:
        say(f"scaling of pi2 local on {cfg.task}:")
        pts = []
        for W in scaling:
            m, _ = run_local(cfg, workers=W)
            s = m.summary()
            pts.append({"workers": W, "rollouts_per_s": s["rollouts_per_s"], "update_ms": s["update_ms_median"]})
            say(f"  W={W:3d} {s['rollouts_per_s']:10.1f} rollouts/s   update {s['update_ms_median']:.3f} ms")
        rep["scaling"] = pts
    if "fleet" in sec:
        from .fleet import run_fleet

        say(f"fleet: {cfg.fleet_seeds} seeds of {cfg.fleet_algo}, {cfg.fleet_concurrent} runs at once, against "
            f"{cfg.fleet_seeds_sequential} one at a time, {cfg.fleet_updates} updates, W={cfg.workers}")
        rep["fleet"] = run_fleet(cfg, say=say)
    if "capacity" in sec:
        say(f"learner capacity: fake workers, {1e3 * cfg.fake_rollout_s:g} ms per rollout, "
            f"{cfg.fake_processes} processes:")
        pts = []
        extra_w = min(100, max(cfg.fake_workers))
        runs = [(W, 1) for W in cfg.fake_workers] + [(extra_w, pw) for pw in cfg.fake_per_worker if pw > 1]
        for W, pw in runs:
            try:
                p = run_capacity(cfg, W, per_worker=pw)
            except Exception as e:  # report the point as failed, keep the rest of the bench
                log.exception("capacity point W=%d failed", W)
                p = {"workers": W, "rollouts_per_result": pw, "error": f"{type(e).__name__}: {e}"}
            if "error" not in p:  # the learner thread's whole CPU: a run of its own, without the parts' clock reads
                try:
                    light = run_capacity(cfg, W, per_worker=pw, parts=False)
                except Exception as e:
                    log.exception("capacity point W=%d (the learner thread's whole CPU) failed", W)
                    light = {"error": f"{type(e).__name__}: {e}"}
                if light.get("joined") == p["joined"]:
                    p["thread_cpu_per_result_us"] = light["thread_cpu_per_result_us"]
                    p["absorb_per_s_thread"] = light["absorb_per_s_thread"]
                else:  # (failed, or fewer fake workers joined: not the same point)
                    p["absorb_per_s_thread"] = float("nan")
                    p["thread_error"] = light.get("error", f"{light.get('joined')} of {W} fake workers joined")
            pts.append(p)
            if "error" in p:
                say(f"  W={W:4d} failed: {p['error']}")
            else:
                say(f"  W={W:4d} x{pw:<3d} update {p['update_ms']:8.2f} ms (ideal {p['fake_rollout_ms'] * -(-p['rollouts_per_update'] // W):g}); CPU "
                    f"{p['cpu_per_result_us']:.1f} us/result → {p['absorb_per_s_cpu']:.0f} results/s (whole thread "
                    f"{p['absorb_per_s_thread']:.0f}/s); burst absorbed at {p['absorb_per_s_wall']:.0f}/s")
        rep["capacity"] = pts
    if "work" in sec:
        big = learner_work(50, 10, 10, 250)
        here = learner_work(lay.n_dof, lay.n_basis, cfg.rollouts, lay.n_steps, reuse=cfg.reuse)
        rep["work"] = {"50x10_K10_N250": big, "task": here}
        say(f"learner's own work (tell): {big['tell_ms']:.2f} ms for 50 DOF x 10 kernels, K=10, N=250; "
            f"{here['tell_ms']:.3f} ms for {cfg.task}")
    eq = list(curves)
    if len(eq) > 1:
        ref = curves[eq[0]]
        rep["curves_equal"] = {k: curves[k] == ref for k in eq}
    rep["machine"]["load_avg_end"] = list(os.getloadavg())
    rep["notes"] = notes
    rep["targets"] = targets(rep)
    return rep


def _get(d: dict, *path, default=float("nan")):
    for p in path:
        if not isinstance(d, dict) or p not in d:
            return default
        d = d[p]
    return d


def targets(rep: dict) -> list[dict]:
    """The targets, with the measured value and whether it is met."""
    thr = rep.get("throughput", {})
    lim = thr.get("limit_rollouts_per_s", _get(thr, "raw", "rollouts_per_s"))
    local = _get(thr, "local", "rollouts_per_s")
    out = []

    def add(name, value, goal, ok):
        out.append({"target": name, "value": value, "goal": goal, "met": bool(ok) if value == value else None})

    r = _get(thr, "local", "vs_raw_median", default=local / lim if lim == lim and lim else float("nan"))
    add("pi2 local / raw limit (median of rounds)", round(r, 4), ">= 0.90", r >= 0.9)
    ray_r = _get(thr, "ray", "rollouts_per_s")
    add("pi2 local / Ray throughput", round(local / ray_r, 3) if ray_r == ray_r else float("nan"), ">= 1", local >= ray_r)
    lat = rep.get("latency", {})
    lr, ll = _get(lat, "ray", "update_ms_median"), _get(lat, "local", "update_ms_median")
    add("Ray / pi2 local update latency (tiny task)", round(lr / ll, 3) if ll == ll and lr == lr else float("nan"),
        ">= 5", lr / ll >= 5 if ll == ll and lr == lr else False)
    caps = [p for p in rep.get("capacity", []) if "absorb_per_s_cpu" in p]
    for pw in sorted({p.get("rollouts_per_result", 1) for p in caps}):
        best = max(p["absorb_per_s_cpu"] for p in caps if p.get("rollouts_per_result", 1) == pw)
        add(f"learner absorbs rollouts/s, {pw} per result message (its CPU)", best, ">= 20000", best >= 20000)
        whole = max((p["absorb_per_s_thread"] for p in caps if p.get("rollouts_per_result", 1) == pw
                     and math.isfinite(p.get("absorb_per_s_thread", math.nan))),
                    default=math.nan)  # (a point whose second run failed is left out)
        add(f"the same, the learner thread's whole CPU ({pw} per result message)", whole, ">= 20000", whole >= 20000)
    w = rep.get("work", {})
    if w:
        big = w["50x10_K10_N250"]["tell_ms"]
        add("learner work, 50x10 K=10 N=250 (ms)", big, "<= 20", big <= 20)
    frac = _get(thr, "local", "tell_fraction")
    add("learner work / update wall (this task)", frac, "<= 0.05", frac <= 0.05)
    v = rep.get("verify", {})
    if v:
        c = _get(v, "default", "cost_median")
        add("verification cost at the default rate, past probation (1 - rollouts/s vs off, median of rounds)", c,
            "<= 0.10", c <= 0.10)
        w = _get(v, "default", "cost_within_run_pooled")
        add("the same, against the run's own unchecked updates (pooled)", w, "<= 0.10", w <= 0.10)
    fl = rep.get("fleet", {})
    if fl:
        c = fl["median"]["concurrent_of_limit"]
        add(f"{fl['concurrent']} concurrent runs / simulator batch limit (median of rounds)", round(c, 4), ">= 0.90",
            c >= 0.9)
        add("their curves equal one run at a time", fl["curves_equal"], "bit for bit", fl["curves_equal"])
    wr = rep.get("wire", {})
    if wr:
        add("result bytes per rollout depend on D·B", "no (q is (n,N))", "independent", True)
    return out


def table(rep: dict) -> str:
    """Markdown table of one report (the rows of ``docs/performance.md``)."""
    thr = rep.get("throughput", {})
    lines = [f"**{rep['task']['name']}** — {rep['task']['describe']}; W={rep['config']['workers']}, "
             f"K={rep['config']['rollouts']}, reuse={rep['config']['reuse']} "
             f"({rep['task']['rollouts_per_update']} rollouts simulated per update)", ""]
    if thr:
        lines += ["| mode | rollouts/s | vs raw (median of rounds) | update ms (median) | learner tell ms |",
                  "|---|---:|---:|---:|---:|"]
    lim = thr.get("limit_rollouts_per_s", _get(thr, "raw", "rollouts_per_s"))
    for k in ("sim_only", "raw", "local", "pool", "ray"):
        if k in thr:
            s = thr[k]
            ratio = s.get("vs_raw_median", s["rollouts_per_s"] / lim)
            lines.append(f"| {k} | {s['rollouts_per_s']:.1f} | {ratio:.1%} | "
                         f"{s['update_ms_median']:.3f} | {s['tell_ms_median']:.3f} |")
    ver = rep.get("verify")
    if ver:
        lines += ([""] if thr else []) + [verify_table(rep)]
    lat = rep.get("latency")
    if lat:
        lines += ["", f"Update latency, tiny task {rep['config']['tiny_task']} (K={rep['config']['tiny_rollouts']}):", "",
                  "| mode | median ms | p90 ms |", "|---|---:|---:|"]
        for k, s in lat.items():
            lines.append(f"| {k} | {s['update_ms_median']:.3f} | {s['update_ms_p90']:.3f} |")
    if rep.get("targets"):
        lines += ["", "| target | measured | goal | met |", "|---|---:|---:|:-:|"]
        for t in rep["targets"]:
            lines.append(f"| {t['target']} | {t['value']} | {t['goal']} | {'yes' if t['met'] else ('no' if t['met'] is False else '—')} |")
    return "\n".join(lines)


def _median_of(rows: list[dict], key: str):
    vals = [r[key] for r in rows if r.get(key) is not None]
    return statistics.median(vals) if vals else "?"


def verify_table(rep: dict) -> str:
    """Rollouts/s of ``pi2 local`` with verification off, at the default rate and with every rollout
    checked (steady state, past probation), and the probation phase."""
    v = rep["verify"]
    off = v["off"]["rollouts_per_s"]
    out_ = v.get("rounds_left_out") or []
    lines = [f"Verification (pi2 local, {v['updates_per_run']} updates per run, measured past probation"
             + (f"; {len(out_)} of {len(v['off']['rounds_rollouts_per_s'])} rounds left out, a worker idle in "
                f"some run: rounds {[r + 1 for r in out_]}" if out_ else "") + "):", "",
             "| verification | rollouts/s | vs off (median of rounds) | update ms (median) | rollouts checked "
             "(on the learner) | updates in which a check settled |", "|---|---:|---:|---:|---:|---:|"]
    for name, label in (("off", "off (`--verify off --probation 0`)"),
                        ("default", f"default (`--verify {v['rate']:g}`, probation {v['probation']})"),
                        ("all", f"all (`--verify all`, probation {v['probation']})")):
        s = v[name]
        ratio = s.get("vs_off_median", s["rollouts_per_s"] / off if off else float("nan"))
        share = s["updates_with_a_check"] / max(s["updates_measured"], 1)
        lines.append(f"| {label} | {s['rollouts_per_s']:.1f} | {ratio:.1%} | {s['update_ms_median']:.3f} | "
                     f"{s['rollouts_checked']} ({s['rollouts_recomputed_on_learner']}) | "
                     f"{s['updates_with_a_check']} of {s['updates_measured']} ({share:.0%}) |")
    p = v["probation_phase"]
    lines += ["", f"Probation phase (the first {p['updates_median']:g} updates, up to the one at which every worker "
                  f"was trusted; median of the {p.get('rounds_counted', '?')} rounds with every worker at work in "
                  f"them; learner's ask → tell summed): {p['default_ms_median']:.1f} ms at the default rate, {p['all_ms_median']:.1f} ms "
                  f"with all checked, {p['off_ms_median']:.1f} ms without checks (default minus off by round: "
                  f"{min(p['extra_ms_by_round']):+.0f} to {max(p['extra_ms_by_round']):+.0f} ms); at the default rate "
                  f"{_median_of(p['rounds'], 'default_checked')} rollouts checked in it, "
                  f"{_median_of(p['rounds'], 'default_on_learner')} of them recomputed on the learner."]
    d = v["default"]
    if d.get("update_ms_median_with_check") is not None and d.get("update_ms_median_without_check") is not None:
        lines += ["", f"At the default rate a check settled in {d['share_of_updates_with_a_check']:.0%} of the updates: "
                      f"{d['update_ms_median_with_check']:.3f} ms (median; mean {d['update_ms_mean_with_check']:.3f}) "
                      f"against {d['update_ms_median_without_check']:.3f} ms (mean "
                      f"{d['update_ms_mean_without_check']:.3f}) for those without; the run's time against its own "
                      f"unchecked updates (same load, interleaved at random): cost "
                      f"{d.get('cost_within_run_pooled', float('nan')):.1%} pooled, by round "
                      f"{d.get('cost_within_run_by_round')}; per-round ratios to off: "
                      f"{d['vs_off_by_round']} (all: {v['all']['vs_off_by_round']}). Curves equal across "
                      f"the settings: {all(v['curves_equal'].values())}."]
    return "\n".join(lines)


def plot(reports: list[dict], path) -> None:
    """Scaling figure: rollouts/s of ``pi2 local`` vs real workers, update latency vs fake workers."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 4))
    for rep in reports:
        pts = rep.get("scaling") or []
        if pts:
            a.plot([p["workers"] for p in pts], [p["rollouts_per_s"] for p in pts], "o-", label=rep["task"]["name"])
            lim = rep.get("throughput", {}).get("limit_rollouts_per_s")
            if lim:
                a.axhline(lim, ls=":", color=a.lines[-1].get_color(), label=f"{rep['task']['name']}: in-process limit")
    a.set_xlabel("worker processes (pi2 local, 1 thread each; 2 cores)")
    a.xaxis.get_major_locator().set_params(integer=True)
    a.set_ylabel("rollouts/s")
    a.set_yscale("log")
    a.set_title("throughput (dotted: in-process limit)")
    if a.get_legend_handles_labels()[0]:
        a.legend(fontsize=8)
    for rep in reports:
        caps = [p for p in rep.get("capacity", []) if "update_ms" in p and p.get("rollouts_per_result", 1) == 1]
        if caps:
            xs = [p["workers"] for p in caps]
            b.plot(xs, [p["update_ms"] for p in caps], "o-", label=f"update latency ({rep['task']['name']} run)")
            b.plot(xs, [p["fake_rollout_ms"] * -(-p["rollouts_per_update"] // p["workers"]) for p in caps], "k:",
                   label="ideal: the fake rollouts of one worker")
    b.set_xscale("log")
    b.set_yscale("log")
    b.set_xlabel("fake workers (≤ 100 Zenoh sessions)")
    b.set_ylabel("update latency, ms")
    b.set_title("learner: broadcast → last result → new θ")
    if b.get_legend_handles_labels()[0]:
        b.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
