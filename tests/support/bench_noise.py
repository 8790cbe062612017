"""Micro-benchmark of the learner's noise and update: ``prefetch`` (ε regenerated from the seeds, the
update's cost-independent projections) and ``tell`` of PI² on ``viapoint-kin-2`` with noise held over
each rollout and no reuse, as the capacity probe of ``pi2 bench`` runs it, against the same work with
:func:`pi2_dist.core.noise.batch_noise_reference` (one rollout at a time) in place of the fast path.
Prints the median over 30 updates of each, µs per rollout.

Usage: ``cd tests && nice -n 10 ../.venv/bin/python -m support.bench_noise [--rollouts 10,100,250,1000]``
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from pi2_dist.core import noise, registry
from pi2_dist.optim.factory import make_optimizer


def per_rollout_us(K: int, *, reference: bool, updates: int = 30) -> float:
    task = registry.make("viapoint-kin-2")
    opt = make_optimizer("pi2", task, n_updates=updates + 10, n_rollouts=K, n_reuse=0, seed=0, noise_mode="rollout")
    if reference:
        opt.noise = lambda b: noise.batch_noise_reference(
            b.run_seed, b.update, [i for i in b.indices if i != noise.EVAL_INDEX], sigma=b.sigma,
            n_steps=opt.n_steps, n_basis=opt.theta.shape[1], mode=b.noise_mode)
    rng = np.random.default_rng(0)
    times = []
    for u in range(updates + 5):
        b = opt.ask()
        n = len(b.indices)
        q, phi = rng.random((n, task.layout.n_steps)), rng.random(n)
        t0 = time.perf_counter()
        opt.prefetch()
        opt.tell(b.update, q, phi)
        if u >= 5:
            times.append(time.perf_counter() - t0)
    return 1e6 * float(np.median(times)) / (K + 1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rollouts", default="10,100,250,1000")
    args = ap.parse_args()
    print("| rollouts per update | fast path, µs per rollout | reference, µs per rollout |")
    print("|---:|---:|---:|")
    for K in map(int, args.rollouts.split(",")):
        fast, ref = per_rollout_us(K, reference=False), per_rollout_us(K, reference=True)
        print(f"| {K} | {fast:.1f} | {ref:.1f} |")


if __name__ == "__main__":
    main()
