"""A minimal robot-style worker without pi2_dist: one rollout at a time, parameters from the learner.

    python docs/examples/robot_worker.py --connect tcp/127.0.0.1:7447 --id my-robot

It advertises ``kind=robot/concurrency=1/noise=params`` (no ``waves=1``: every ticket comes as an ``assign``
message), asks the learner for the explicit θ+ε of each rollout, integrates the DMP as docs/protocol.md
says, "executes" it (here: the card's model stands in for the robot; a real worker sends ``y, ẏ, ÿ`` to
its controller and records the signals the card's cost reads) and computes the cost from the card. Like
``pi2 worker --robot``, it keeps the measurements of the open update: a ticket issued again (a missed
deadline) is answered from them, without moving again. The protocol part is ``worker.py`` next to it.
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402

import worker  # noqa: E402


class RobotWorker(worker.Worker):
    def __init__(self, *a, **kw) -> None:
        super().__init__(*a, kind="robot", concurrency=1, waves=False, **kw)
        self.measured: dict[tuple, tuple] = {}  # (run, epoch, update, index) -> one rollout's row

    def execute(self, a: dict, p: np.ndarray):
        era = (a["run"], a["epoch"], a["update"])
        self.measured = {k: v for k, v in self.measured.items() if k[:3] == era}  # the open update only
        rows = []
        for k, i in enumerate(a["indices"]):
            row = self.measured.get((*era, i))
            if row is None:
                q, phi, status, mets = self.models[a["run"]].rollouts(p[k:k + 1])  # one movement
                row = self.measured[(*era, i)] = (q[0], phi[0], status[0], {m: v[0] for m, v in mets.items()})
                print("moved", a["update"], i, flush=True)
            rows.append(row)
        return (np.stack([r[0] for r in rows]), np.array([r[1] for r in rows]), [r[2] for r in rows],
                {m: np.array([r[3][m] for r in rows]) for m in rows[0][3]})


if __name__ == "__main__":
    sys.exit(worker.main(cls=RobotWorker))
