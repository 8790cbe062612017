"""Markdown of saved ``pi2 bench`` reports (the measured part of ``docs/performance.md``), and the paper
estimate of a large deployment from the measured per-result cost."""

from __future__ import annotations

import math

from .report import table
from .timeline import SEGMENTS


def segments_table(rep: dict) -> str:
    """Median time of each step of one update of ``pi2 local`` (main task and tiny task)."""
    cols = [(name, d) for name, d in (("this task", rep.get("throughput", {}).get("local")),
                                      (rep["config"]["tiny_task"], rep.get("latency", {}).get("local"))) if d]
    if not cols or not any(f"seg_{k}" in d for _, d in cols for k, _ in SEGMENTS):
        return ""
    lines = ["| step of one pi2 local update (median ms) | " + " | ".join(n for n, _ in cols) + " |",
             "|---|" + "---:|" * len(cols)]
    for k, label in SEGMENTS:
        lines.append(f"| {label} | " + " | ".join(f"{d.get('seg_' + k, float('nan')):.3f}" for _, d in cols) + " |")
    lines.append("| **update (job → new θ)** | " + " | ".join(f"{d['update_ms_median']:.3f}" for _, d in cols) + " |")
    return "\n".join(lines)


def estimate(rep: dict, *, workers: int = 1000, machines: int = 50, rollouts_per_s: float = 20.0) -> dict:
    """The learner's load with ``workers`` workers on ``machines`` machines (one router each, all connected
    to a router beside the learner), each worker running ``rollouts_per_s``, from the capacity points.

    Per result message the learner pays decode + scheduler + assignment (measured at the smallest
    fake-worker count with more than one worker, where the scheduler's per-ticket scans are small);
    per rollout it pays its share of ``tell`` (measured at the largest K). With ``r`` rollouts per
    message the learner's core is busy ``total · (c_msg / r + c_rollout)`` of every second.
    """
    caps = [p for p in rep.get("capacity", []) if "decode_us" in p and p.get("rollouts_per_result", 1) == 1]
    if not caps:
        return {}
    small = min((p for p in caps if p["workers"] > 1), key=lambda p: p["workers"], default=caps[0])
    big = max(caps, key=lambda p: p["rollouts_per_update"])
    c_msg = 1e-6 * (small["decode_us"] + small["accept_us"] + small["assign_put_us"])
    c_roll = 1e-3 * big["tell_ms"] / big["rollouts_per_update"]
    scan = 1e-6 * max(big["accept_us"] - small["accept_us"], 0.0) / max(big["workers"] - small["workers"], 1)
    total = workers * rollouts_per_s
    out = {"workers": workers, "machines": machines, "rollouts_per_s": total, "c_msg_us": round(1e6 * c_msg, 2),
           "c_rollout_us": round(1e6 * c_roll, 2), "scan_us_per_worker": round(1e6 * scan, 4)}
    for r in (1, 5, 20):
        busy = total * (c_msg / r + c_roll)
        busy_scan = busy + (total / r) * scan * workers  # if the scheduler's cost per result grows with W
        out[f"learner_busy_r{r}"] = round(busy, 3)
        out[f"learner_busy_r{r}_with_scan"] = round(busy_scan, 3)
    res_b = rep.get("wire", {}).get("measured", {}).get("result_B") or rep.get("wire", {}).get("result_B_per_rollout_codec")
    if res_b:
        out["result_MB_per_s"] = round(total * res_b / 1e6, 2)
    if rep.get("wire", {}).get("eps_B"):
        out["eps_design_MB_per_s"] = round(total * rep["wire"]["eps_B"] / 1e6, 1)
    return out


def capacity_table(rep: dict) -> str:
    caps = rep.get("capacity") or []
    if not caps:
        return ""
    lines = ["| fake workers | sessions | rollouts/result | update ms (median) | ideal ms | decode µs | scheduler µs "
             "| ticket µs (in the job up to 16, else assign) | tell ms | learner CPU µs/rollout | rollouts/s (its CPU) | rollouts/s (whole thread) | burst absorbed /s |",
             "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for p in caps:
        if "error" in p:
            lines.append(f"| {p['workers']} | | {p.get('rollouts_per_result', 1)} | failed: {p['error']} ||||||||||")
            continue
        ideal = p["fake_rollout_ms"] * math.ceil(p["rollouts_per_update"] / p["workers"])
        lines.append(f"| {p['workers']} | {p.get('sessions', p['workers'])} | {p.get('rollouts_per_result', 1)} | "
                     f"{p['update_ms']:.2f} | {ideal:g} | {p['decode_us']:.1f} | {p['accept_us']:.1f} | "
                     f"{p['assign_put_us']:.1f} | {p['tell_ms']:.2f} | {p['cpu_per_result_us']:.1f} | "
                     f"{p['absorb_per_s_cpu']:.0f} | {p.get('absorb_per_s_thread', float('nan')):.0f} | "
                     f"{p['absorb_per_s_wall']:.0f} |")
    return "\n".join(lines)


def render(reports: list[dict]) -> str:
    """Sections per report: machine, table, wire, learner work, capacity, scaling, estimate."""
    out = []
    for rep in reports:
        m = rep["machine"]
        out += [f"### {rep['task']['name']}", "",
                f"Machine: {m['cpu']}, {m['cores']} cores; Python {m['python']}, numpy {m['numpy']}, MuJoCo "
                f"{m['mujoco']}, Zenoh {m['zenoh']}, Ray {m['ray']}; {m['time_utc']}; load average "
                f"{m['load_avg'][0]:.2f} at start, {m.get('load_avg_end', [float('nan')])[0]:.2f} at the end.", "",
                table(rep), ""]
        thr = rep.get("throughput", {})
        if "local" in thr and thr["local"].get("worker_busy_ms_median") is not None:
            out += [f"pi2 local, per update (median): workers busy {thr['local']['worker_busy_ms_median']:.3f} ms, "
                    f"messaging + learner {thr['local']['messaging_and_learner_ms_median']:.3f} ms; "
                    f"per-round ratios to raw: {thr['local'].get('vs_raw_by_round')}.", ""]
        st = segments_table(rep)
        if st:
            out += [st, ""]
        if rep.get("curves_equal"):
            out += [f"Learning curves equal bit for bit across modes: {rep['curves_equal']}.", ""]
        w = rep.get("wire")
        if w:
            mw = w.get("measured", {})
            out += [f"Bytes per rollout on the wire: {mw.get('total_B')} (results {mw.get('result_B')}, assignments "
                    f"{mw.get('assign_B')}, job broadcast fanned out to the workers {mw.get('job_fanout_B')}; one job "
                    f"is {mw.get('job_B_per_update')} B per update). A design shipping ε would send {w['eps_B']} B "
                    f"per rollout (θ+ε of D·B = {w['params']} parameters × N = {w['n_steps']} steps).", ""]
        wk = rep.get("work")
        if wk:
            b = wk["50x10_K10_N250"]
            out += [f"Learner's own work per update (tell: noise regeneration + PI² update + reuse): "
                    f"{b['tell_ms']:.2f} ms (min {b['tell_ms_min']:.2f}) for 50 DOF × 10 kernels, K=10, N=250 "
                    f"(noise alone {b['noise_ms']:.2f} ms); {wk['task']['tell_ms']:.3f} ms for {rep['task']['name']}.", ""]
        ct = capacity_table(rep)
        if ct:
            out += ["Learner capacity (fake workers over the real protocol):", "", ct, ""]
        sc = rep.get("scaling")
        if sc:
            out += ["| workers | rollouts/s | update ms |", "|---:|---:|---:|"]
            out += [f"| {p['workers']} | {p['rollouts_per_s']:.1f} | {p['update_ms']:.3f} |" for p in sc]
            out.append("")
        est = estimate(rep)
        if est:
            out += [f"Estimate, {est['workers']} workers on {est['machines']} machines at 20 rollouts/s each "
                    f"({est['rollouts_per_s']:.0f} rollouts/s): learner per message {est['c_msg_us']} µs, per rollout "
                    f"{est['c_rollout_us']} µs; its core busy {est['learner_busy_r1']:.2f} (1 rollout per result), "
                    f"{est['learner_busy_r5']:.2f} (5), {est['learner_busy_r20']:.2f} (20) of each second; with "
                    f"the scheduler's measured growth per worker ({est['scan_us_per_worker']} µs per result per "
                    f"worker) {est['learner_busy_r1_with_scan']:.2f} / "
                    f"{est['learner_busy_r5_with_scan']:.2f} / {est['learner_busy_r20_with_scan']:.2f}. Results "
                    f"{est.get('result_MB_per_s')} MB/s into the learner's router; an ε design "
                    f"{est.get('eps_design_MB_per_s')} MB/s out of it.", ""]
    return "\n".join(out)
