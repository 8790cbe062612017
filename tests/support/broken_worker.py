"""docs/examples/worker.py broken on purpose in one way (``--break MODE``), for ``pi2 conformance``'s tests:

- ``unknown-task``: answers a ticket of a task it cannot run with a result of zeros instead of declining;
- ``before-job``: drops an assignment whose job it does not hold yet (no wait, no job query);
- ``cost``: mis-computes the via-point cost (its weight off by one part in 10¹²);
- ``sigterm``: ignores SIGTERM, so its token stays.

    python tests/support/broken_worker.py --break cost --connect tcp/127.0.0.1:7447 --id broken-0
"""

from __future__ import annotations

import signal
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "docs" / "examples"))

import numpy as np  # noqa: E402

import worker  # noqa: E402

MODES = ("unknown-task", "before-job", "cost", "sigterm")


class Broken(worker.Worker):
    mode = ""

    def decline(self, a: dict, why: str) -> None:
        if self.mode != "unknown-task":
            return super().decline(a, why)
        n = len(a["indices"])
        z = worker.arr(np.zeros(n))
        self.publish(a["run"], {"v": 1, "type": "result", "run": a["run"], "epoch": a["epoch"], "update": a["update"],
                                "worker": self.me, "ticket": a["ticket"], "indices": a["indices"],
                                "q": worker.arr(np.zeros((n, 1))), "phi": z, "status": ["ok"] * n,
                                "reason": [""] * n, "metrics": {}, "start": z, "end": z, "job": a["job"]})

    def job_of(self, a: dict):
        if self.mode == "before-job":
            with self.lock:
                if a["job"] not in self.jobs:
                    return None
        return super().job_of(a)

    def run(self) -> int:
        if self.mode == "sigterm":
            signal.signal(signal.SIGTERM, signal.SIG_IGN)  # (main's handler would stop it)
        return super().run()

    def execute(self, a: dict, p):
        m = self.models[a["run"]]
        if self.mode == "cost" and "via_weight" in m.P:
            m.P = {**m.P, "via_weight": m.P["via_weight"] * (1 + 1e-12)}
        return super().execute(a, p)


if __name__ == "__main__":
    args = sys.argv[1:]
    i = args.index("--break")
    Broken.mode = args[i + 1]
    if Broken.mode not in MODES:
        sys.exit(f"--break must be one of {MODES}")
    sys.exit(worker.main(args[:i] + args[i + 2:], cls=Broken))
