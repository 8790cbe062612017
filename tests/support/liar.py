"""A worker that lies about its own rollouts: ``python -m support.liar FROM FRACTION -- WORKER-ARGS``.

It is ``pi2 worker`` with the rollout function wrapped: from update FROM on, a deterministic FRACTION
of its noisy rollouts (chosen by a hash of update and index) report half their true state costs — a
worker making its rollouts look cheaper than they are, so they would pull θ towards them. The
noiseless evaluation rollout is reported truly (a lie there would change only the curve's reading,
not θ). Everything else — protocol, timing, tokens — is the real worker.
"""

from __future__ import annotations

import dataclasses
import hashlib
import sys


def lies(update: int, index: int, start: int, fraction: float) -> bool:
    if update < start or index < 0:
        return False
    h = hashlib.blake2b(f"{update}/{index}".encode(), digest_size=8).digest()
    return int.from_bytes(h, "little") / 2**64 < fraction


def main(argv: list[str]) -> None:
    start, fraction = int(argv[0]), float(argv[1])
    rest = argv[argv.index("--") + 1:]
    import numpy as np

    import pi2_dist.sim.execute as ex

    honest = ex.run_rollouts

    def lying(task, *, update, indices, **kw):
        res = honest(task, update=update, indices=indices, **kw)
        q = np.array(res.q, dtype=float, copy=True)
        told = 0
        for k, i in enumerate(indices):
            if lies(update, int(i), start, fraction):
                q[k] *= 0.5
                told += 1
        if told:
            print(f"LIE update {update}: {told} of {len(indices)} rollouts", file=sys.stderr, flush=True)
        return dataclasses.replace(res, q=q)

    ex.run_rollouts = lying  # what the worker's report_rollouts calls
    from pi2_dist.cli import main as cli

    sys.argv = ["pi2", "worker", *rest]
    cli()


if __name__ == "__main__":
    main(sys.argv[1:])
