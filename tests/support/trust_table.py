"""How fast a lying worker is found, and whether the curve stays the honest one: real processes, real
Zenoh on loopback, printed as the markdown table of docs/results.md ("A lying worker").

    cd tests && nice -n 10 ../.venv/bin/python -m support.trust_table [--runs 5] [--updates 40] [--out DIR]

Each case runs a router, two honest workers and one liar (``tests/support/liar.py``: from update
FROM on, a fraction of its noisy rollouts report half their state costs) under ``pi2 learner`` at a
verification rate, ``--runs`` times (the learner's sampling is secret, so runs differ), and reads the
learner's log and run directory: the update at which the liar was quarantined, the rollbacks, and
whether curve.csv equals the in-process run bit for bit.
"""

from __future__ import annotations

import argparse
import re
import statistics
import sys
import tempfile
import time
from pathlib import Path


from support.fleet import KIN, Fleet, costs, reference  # noqa: E402

CASES = [  # (liar lies from update, on this fraction of its rollouts, --verify)
    (0, 1.0, "0.05"),
    (5, 1.0, "0.05"),
    (5, 0.3, "0.05"),
    (5, 0.3, "0.2"),
    (5, 0.3, "all"),
]


def one(tmp: Path, start: int, fraction: float, verify: str, updates: int, rollouts: int, seed: int) -> dict:
    f = Fleet(tmp)
    try:
        ep = f.router()
        for n in ("w0", "w1"):
            f.worker(n, ep)
        f.spawn("liar", [sys.executable, "-m", "support.liar", str(start), str(fraction), "--", "--connect", ep,
                         "--id", "liar"])
        f.workers_up("w0", "w1", "liar")
        out = tmp / "run"
        t0 = time.monotonic()
        f.learner("learner", ep, out, task=KIN, updates=updates, rollouts=rollouts, seed=seed,
                  extra=("--verify", verify))
        rc = f.wait("learner", 300)
        wall = time.monotonic() - t0
        log, liar = f.log("learner"), f.log("liar")
        if rc != 0:
            raise RuntimeError(f"learner exited {rc}:\n{log[-2000:]}")
        m = re.search(r"worker liar quarantined for the run at update (\d+)", log)
        rb = re.search(r"(\d+) rollbacks", log)
        lies = [int(u) for u in re.findall(r"LIE update (\d+)", liar)]
        want, _ = reference(KIN, updates, rollouts, seed)
        return {"caught": int(m.group(1)) if m else None, "rollbacks": int(rb.group(1)) if rb else 0,
                "first_lie": min(lies) if lies else None, "identical": tuple(costs(out)) == tuple(want),
                "wall": wall}
    finally:
        f.close()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--updates", type=int, default=40)
    ap.add_argument("--rollouts", type=int, default=10)
    ap.add_argument("--seed", type=int, default=21)
    ap.add_argument("--out", type=Path, default=None)
    a = ap.parse_args(argv)
    base = a.out or Path(tempfile.mkdtemp(prefix="pi2-trust-"))
    print("| liar lies from update | on this share of its rollouts | `--verify` | runs | quarantined "
          "| updates from its first lie to its quarantine (median, max) | rollbacks (total) | curve identical |")
    print("|---|---|---|---|---|---|---|---|")
    for start, fraction, verify in CASES:
        rs = [one(base / f"{start}-{fraction}-{verify}-{k}", start, fraction, verify, a.updates, a.rollouts, a.seed)
              for k in range(a.runs)]
        caught = [r for r in rs if r["caught"] is not None]
        delay = [r["caught"] - r["first_lie"] for r in caught if r["first_lie"] is not None]
        span = f"{statistics.median(delay):g}, {max(delay)}" if delay else "–"
        print(f"| {start} | {fraction:g} | {verify} | {len(rs)} | {len(caught)}/{len(rs)} | {span} "
              f"| {sum(r['rollbacks'] for r in rs)} | {sum(r['identical'] for r in rs)}/{len(rs)} |", flush=True)
    print(f"\n{a.updates} updates, K={a.rollouts}, task {KIN}, seed {a.seed}; two honest workers and the liar; "
          f"run directories in {base}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
