"""The results table of issue 8: every fault scenario of the fault tests, run once beside its undisturbed
twin (the same scenario with ``fault=False``), measured and printed as markdown for docs/results.md.

    nice -n 10 .venv/bin/python scripts/faults_table.py [--only NAME ...] [--out DIR]

Scenarios: ``tests/support/scenarios.py`` (real `pi2` processes, real Zenoh on loopback). "Curve
identical" compares curve.csv's costs with the in-process runner's bit for bit; "updates lost" counts
updates missing from curve.csv; "rollouts lost / counted twice" compares rollouts.csv's
``(update, index)`` pairs with the batches the in-process run executed. "Time added" is the
learner's wall time minus the undisturbed twin's (noisy on a shared machine: one run each).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
sys.path.insert(0, str(ROOT))

from support import scenarios  # noqa: E402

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


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", nargs="*", choices=sorted(scenarios.SCENARIOS), help="run only these scenarios")
    ap.add_argument("--out", type=Path, default=None, help="keep the run directories and logs here")
    args = ap.parse_args(argv)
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
               "dropped": hit.meta.get("dropped", {}), "reassigned": hit.meta.get("reassigned", 0)}
        rows.append(row)
        print(json.dumps(row), f"({time.monotonic() - t0:.0f} s)", file=sys.stderr, flush=True)
    (base / "faults.json").write_text(json.dumps(rows, indent=1))
    print("| fault | what happened | updates lost | rollouts lost / counted twice | curve identical | "
          "time added (s) |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['fault']} | {r['happened']} | {r['updates_lost']} | {r['rollouts_lost']} / {r['doubled']} | "
              f"{'yes' if r['identical'] else '**no**'} | {r['added']:+.1f} ({r['calm_wall']:.1f} → {r['wall']:.1f}) |")
    print(f"\nrun directories and logs: {base}", file=sys.stderr)
    ok = all(r["identical"] and r["updates_lost"] == r["rollouts_lost"] == r["doubled"] == 0 for r in rows)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
