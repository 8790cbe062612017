"""The fault table of docs/results.md §5: every fault scenario beside its undisturbed twin.

Each scenario of the fault tests runs once with its fault and once as its undisturbed twin (the same
scenario with ``fault=False``), measured and printed as markdown.

    cd tests && nice -n 10 ../.venv/bin/python -m support.faults_table [--only NAME ...] [--out DIR] [--verify RATE|all|off]

Scenarios: ``tests/support/scenarios.py`` (real `pi2` processes, real Zenoh on loopback). "Curve
identical" compares curve.csv's costs with the in-process runner's bit for bit; "updates lost" counts
updates missing from curve.csv; "rollouts lost / counted twice" compares rollouts.csv's
``(update, index)`` pairs with the batches the in-process run executed. "Time added" is the
learner's wall time minus the undisturbed twin's (noisy on a shared machine: one run each).
"Rollouts checked" is what the learner's closing log line says (``N rollouts checked (M recomputed
here), …``): the scenarios run the learner with its default verification unless ``--verify`` gives
another rate, which is then passed to every ``pi2 learner`` and ``pi2 local`` of both runs (a resumed
learner keeps it: it is part of the run's config.toml).
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
import tempfile
import time
import types
from pathlib import Path


from support import fleet, scenarios  # noqa: E402

LABELS = {
    "worker_sigkill": "worker SIGKILLed mid-run",
    "worker_sigstop": "worker frozen (SIGSTOP) past `--deadline 1`, then SIGCONT",
    "worker_joins_mid_update": "worker joins mid-update",
    "learner_sigkill_resume": "learner SIGKILLed mid-update, `pi2 learner --resume`",
    "router_restart": "router SIGKILLed, restarted on the same port after 1 s",
    "diverging_rollouts": "simulation diverges (NaN state) in some rollouts",
    "never_delivers": "worker accepts assignments, never answers (`--deadline 1`)",
    "hostile_peer": "hostile peer: corrupted copies of every message, garbage replies held 2 s, fake worker",
}


CLOSING = re.compile(r"(\d+) rollouts checked \((\d+) recomputed here\), (\d+) mismatches, quarantined (.+?), "
                     r"(\d+) rollbacks")


def verification(logs: dict[str, str]) -> dict | None:
    """The counts of the learner's closing line (the resumed learner's when there is one; ``pi2 local``'s
    output for the scenarios that run it), or None when no learner logged one."""
    for name in ("resumed", "learner", "local"):
        m = CLOSING.findall(logs.get(name, ""))
        if m:
            checked, here, mism, quar, rb = m[-1]
            return {"checked": int(checked), "on_learner": int(here), "mismatches": int(mism),
                    "quarantined": quar, "rollbacks": int(rb), "log": name}
    return None


def pass_verify(rate: str) -> None:
    """Every learner the scenarios start gets ``--verify rate``: ``pi2 learner`` through
    :meth:`support.fleet.Fleet.learner`, ``pi2 local`` through the scenarios' ``subprocess.run``."""
    learner = fleet.Fleet.learner

    def learner_with(self, name, ep, out, *, extra=(), **kw):
        return learner(self, name, ep, out, extra=(*extra, "--verify", rate), **kw)

    fleet.Fleet.learner = learner_with

    def run(cmd, *a, **kw):
        if "local" in cmd:
            cmd = [*cmd, "--verify", rate]
        return subprocess.run(cmd, *a, **kw)

    scenarios.subprocess = types.SimpleNamespace(run=run, PIPE=subprocess.PIPE, DEVNULL=subprocess.DEVNULL,
                                                 Popen=subprocess.Popen, TimeoutExpired=subprocess.TimeoutExpired)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", nargs="*", choices=sorted(scenarios.SCENARIOS), help="run only these scenarios")
    ap.add_argument("--out", type=Path, default=None, help="keep the run directories and logs here")
    ap.add_argument("--verify", default=None, metavar="RATE|all|off",
                    help="the learners' --verify (default: theirs, 0.05)")
    args = ap.parse_args(argv)
    if args.verify is not None:
        pass_verify(args.verify)
    base = args.out or Path(tempfile.mkdtemp(prefix="pi2-faults-"))
    names = args.only or list(scenarios.SCENARIOS)
    rows = []
    for name in names:
        fn = scenarios.SCENARIOS[name]
        t0 = time.monotonic()
        calm = fn(base / name / "calm", fault=False)
        hit = fn(base / name / "fault", fault=True)
        a = hit.audit
        row = {"scenario": name, "fault": LABELS.get(name, hit.name), "happened": hit.happened,
               "updates_lost": a["updates_lost"], "rollouts_lost": a["lost"], "doubled": a["doubled"] + a["extra"],
               "identical": a["identical"] and calm.audit["identical"], "wall": round(hit.wall, 2),
               "calm_wall": round(calm.wall, 2), "added": round(hit.wall - calm.wall, 2),
               "dropped": hit.meta.get("dropped", {}), "reassigned": hit.meta.get("reassigned", 0),
               "verify": args.verify or "default", "checks": verification(hit.logs),
               "calm_checks": verification(calm.logs)}
        rows.append(row)
        print(json.dumps(row), f"({time.monotonic() - t0:.0f} s)", file=sys.stderr, flush=True)
    (base / "faults.json").write_text(json.dumps(rows, indent=1))
    print(f"verification: {args.verify or 'the learners default'}\n")
    print("| fault | what happened | updates lost | rollouts lost / counted twice | curve identical | "
          "time added (s) | rollouts checked (on the learner), mismatches |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        c = r["checks"]
        checks = (f"{c['checked']} ({c['on_learner']}), {c['mismatches']}"
                  + (f"; quarantined {c['quarantined']}" if c["quarantined"] != "none" else "") if c else "?")
        print(f"| {r['fault']} | {r['happened']} | {r['updates_lost']} | {r['rollouts_lost']} / {r['doubled']} | "
              f"{'yes' if r['identical'] else '**no**'} | {r['added']:+.1f} ({r['calm_wall']:.1f} → {r['wall']:.1f}) | "
              f"{checks} |")
    print(f"\nrun directories and logs: {base}", file=sys.stderr)
    ok = all(r["identical"] and r["updates_lost"] == r["rollouts_lost"] == r["doubled"] == 0 for r in rows)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
