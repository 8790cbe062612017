"""Soak: `pi2 local` runs back to back for a while, workers SIGKILLed and restarted at random every few
seconds; every run must finish with no rollout lost or doubled and the in-process (calm) curve, bit
for bit.

    nice -n 10 .venv/bin/python scripts/soak.py --minutes 20 --out /tmp/soak

Each run is ``pi2 local --task T --workers W ...``; a "chaos" loop picks a random live worker (one of
`pi2 local`'s own worker processes, found by the log file it holds open, or a replacement started
here), SIGKILLs it and, after a short random pause, starts a replacement ``pi2 worker`` on the run's
local router. When a run ends its curve is compared with the in-process runner's (same seed), and
``rollouts.csv`` with the batches the in-process run executed: every ``(update, index)`` exactly once.
The learner verifies as ``pi2 local`` does by default (``--verify`` sets another rate): every worker,
each replacement included, starts on probation; the checks each run made are read from its closing
log line (``N rollouts checked (M recomputed here), K mismatches, quarantined …``). Prints a markdown
summary and writes ``summary.json`` in ``--out``.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import random
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

PI2 = [sys.executable, "-m", "pi2_dist.cli"]
CLOSING = re.compile(r"(\d+) rollouts checked \((\d+) recomputed here\), (\d+) mismatches, quarantined (.+?), "
                     r"(\d+) rollbacks")


def children(pid: int) -> list[int]:
    out = []
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                stat = Path(f"/proc/{d}/stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                out.append(int(d))
    return out


def holds(pid: int, needle: str) -> bool:
    try:
        return any(needle in os.readlink(f"/proc/{pid}/fd/{fd}") for fd in os.listdir(f"/proc/{pid}/fd"))
    except OSError:
        return False


def alive(pid: int) -> bool:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] not in ("Z", "X")


def reference(task: str, updates: int, rollouts: int, seed: int):
    """In-process curve costs and the number of rollouts of each update."""
    from pi2_dist.core import registry
    from pi2_dist.optim.factory import make_optimizer
    from pi2_dist.sim.execute import run_batch

    t = registry.make(task)
    opt = make_optimizer("pi2", t, n_updates=updates, n_rollouts=rollouts, n_reuse=min(5, rollouts - 1), seed=seed,
                         noise_mode="rollout", annealing="linear")
    sizes = {}
    while not opt.done:
        b = opt.ask()
        sizes[b.update] = tuple(b.indices)
        r = run_batch(t, b)
        opt.tell(b.update, r.q, r.phi, r.status, r.metrics)
    return [row.cost for row in opt.curve], sizes


def one_run(args, seed: int, out: Path, rng: random.Random, deadline_at: float) -> dict:
    run_dir = out / f"run-s{seed}"
    log = open(out / f"local-s{seed}.log", "w")
    t0 = time.monotonic()
    local = subprocess.Popen([*PI2, "local", "--task", args.task, "--workers", str(args.workers), "--updates",
                              str(args.updates), "--rollouts", str(args.rollouts), "--seed", str(seed), "--out",
                              str(run_dir), "--no-progress", "--restarts", "0",  # the chaos loop replaces workers itself
                              *(["--verify", args.verify] if args.verify is not None else [])],
                             stdout=log, stderr=subprocess.STDOUT,
                             stdin=subprocess.DEVNULL, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    ours: list[subprocess.Popen] = []
    kills = restarts = 0
    ep = run_id = None
    next_kill = time.monotonic() + rng.uniform(args.kill_min, args.kill_max)
    pending_restarts: list[float] = []
    n = 0
    try:
        while local.poll() is None:
            time.sleep(0.05)
            if ep is None:
                m = re.search(r"local router on (tcp/\S+);", (out / f"local-s{seed}.log").read_text())
                if m and (run_dir / "config.toml").exists():
                    ep = m.group(1)
                    run_id = re.search(r'run_id = "([^"]+)"', (run_dir / "config.toml").read_text()).group(1)
                continue
            now = time.monotonic()
            for at in [a for a in pending_restarts if a <= now]:
                pending_restarts.remove(at)
                n += 1
                ours.append(subprocess.Popen([*PI2, "worker", "--connect", ep, "--id", f"soak-{seed}-{n}", "--run",
                                              run_id, "-q"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                             stdin=subprocess.DEVNULL))
                restarts += 1
            if now >= next_kill:
                next_kill = now + rng.uniform(args.kill_min, args.kill_max)
                locals_ = [p for p in children(local.pid) if alive(p) and holds(p, "/logs/worker-")]
                cands = locals_ + [p.pid for p in ours if p.poll() is None]
                if cands:
                    victim = rng.choice(cands)
                    try:
                        os.kill(victim, signal.SIGKILL)
                        kills += 1
                        pending_restarts.append(now + rng.uniform(args.restart_min, args.restart_max))
                    except ProcessLookupError:
                        pass
            if time.monotonic() > deadline_at + args.grace:
                raise RuntimeError("run did not finish within the grace period")
    finally:
        if local.poll() is None:
            local.kill()
        local.wait(30)
        for p in ours:
            if p.poll() is None:
                p.kill()
        for p in ours:
            p.wait(10)
        for p in children(local.pid):  # nothing may outlive a run
            try:
                os.kill(p, signal.SIGKILL)
            except ProcessLookupError:
                pass
    wall = time.monotonic() - t0
    want, batches = reference(args.task, args.updates, args.rollouts, seed)
    rows = list(csv.DictReader(open(run_dir / "rollouts.csv")))
    got_keys = [(int(r["update"]), int(r["index"])) for r in rows]
    expected = {(u, i) for u, idx in batches.items() for i in idx}
    curve = list(csv.DictReader(open(run_dir / "curve.csv")))
    costs = [float(r["cost"]) for r in curve]
    import numpy as np

    from pi2_dist.learner import checkpoint

    _, meta = checkpoint.load(run_dir)
    closing = CLOSING.findall((out / f"local-s{seed}.log").read_text(errors="replace"))
    checked, here, mism, quar, rb = closing[-1] if closing else (-1, -1, -1, "?", -1)
    return {
        "seed": seed, "returncode": local.returncode, "wall_s": round(wall, 1), "updates": len(curve) - 1,
        "rollouts": len(rows), "lost": len(expected - set(got_keys)), "doubled": len(got_keys) - len(set(got_keys)),
        "extra": len(set(got_keys) - expected), "kills": kills, "restarts": restarts,
        "reassigned": int(meta.get("reassigned", 0)), "dropped": meta.get("dropped", {}),
        "identical": bool(np.array_equal(np.array(costs), np.array(want), equal_nan=True) and len(costs) == len(want)),
        "final_cost": costs[-1] if costs else None, "calm_final_cost": want[-1],
        "closing_line": bool(closing), "checked": int(checked), "on_learner": int(here), "mismatches": int(mism),
        "quarantined": quar, "rollbacks": int(rb),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=20.0)
    ap.add_argument("--task", default="viapoint-10")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--updates", type=int, default=300)
    ap.add_argument("--rollouts", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0, help="seed of the first run (then +1 per run)")
    ap.add_argument("--kill-min", type=float, default=2.0)
    ap.add_argument("--kill-max", type=float, default=6.0)
    ap.add_argument("--restart-min", type=float, default=0.2)
    ap.add_argument("--restart-max", type=float, default=3.0)
    ap.add_argument("--grace", type=float, default=300.0, help="seconds a run may go past --minutes")
    ap.add_argument("--verify", default=None, metavar="RATE|all|off", help="pi2 local's --verify (default: its own, 0.05)")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    rng = random.Random(args.seed)
    t0 = time.monotonic()
    end = t0 + 60 * args.minutes
    runs = []
    seed = args.seed
    while time.monotonic() < end:
        r = one_run(args, seed, args.out, rng, end)
        runs.append(r)
        print(json.dumps(r), flush=True)
        seed += 1
        (args.out / "summary.json").write_text(json.dumps({"args": {k: str(v) for k, v in vars(args).items()},
                                                           "runs": runs}, indent=1))
    tot = {k: sum(r[k] for r in runs) for k in ("updates", "rollouts", "lost", "doubled", "extra", "kills",
                                                "restarts", "reassigned", "checked", "on_learner", "mismatches",
                                                "rollbacks")}
    ok = all(r["returncode"] == 0 and r["identical"] and r["lost"] == r["doubled"] == r["extra"] == 0 for r in runs)
    quarantined = [f"{r['seed']}: {r['quarantined']}" for r in runs if r["quarantined"] not in ("none", "?")]
    print(f"\n## Soak: {len(runs)} `pi2 local` runs of {args.task} (W={args.workers}, U={args.updates}, "
          f"K={args.rollouts}) in {(time.monotonic() - t0) / 60:.1f} min, a worker SIGKILLed every "
          f"{args.kill_min:g}-{args.kill_max:g} s and restarted {args.restart_min:g}-{args.restart_max:g} s later\n")
    print("| runs | updates completed | rollouts | workers killed | restarted | rollouts reassigned | "
          "rollouts lost | counted twice | curves identical to the calm run |")
    print("|---|---|---|---|---|---|---|---|---|")
    print(f"| {len(runs)} | {tot['updates']} | {tot['rollouts']} | {tot['kills']} | {tot['restarts']} | "
          f"{tot['reassigned']} | {tot['lost']} | {tot['doubled']} | "
          f"{sum(r['identical'] for r in runs)}/{len(runs)} |")
    print(f"\nverification ({args.verify or 'default'}): {tot['checked']} rollouts checked, {tot['on_learner']} of them "
          f"recomputed on the learner, {tot['mismatches']} mismatches, {tot['rollbacks']} rollbacks; quarantined: "
          f"{', '.join(quarantined) or 'none'}; closing line in {sum(r['closing_line'] for r in runs)}/{len(runs)} logs")
    print(f"\nper run: wall {min(r['wall_s'] for r in runs)}-{max(r['wall_s'] for r in runs)} s; final cost == calm "
          f"final cost in {sum(r['final_cost'] == r['calm_final_cost'] for r in runs)}/{len(runs)} runs; "
          f"{'PASS' if ok else 'FAIL'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
