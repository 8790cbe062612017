"""Learning rates of the policy-gradient baselines, chosen by the sweep of docs/results.md §4
(``pi2 sweep``; seeds 100–102, disjoint from the 10 table seeds 0–9). Each method gets its best
setting on each arm (never tuned down). The MuJoCo arms ``viapoint-d`` have smaller sweeps of their
own (viapoint-2: 3 seeds, both rules; viapoint-10: 2 seeds, normalized; viapoint-50: 1 seed,
normalized — CPU). A task without an entry falls back to its kinematic twin, then to DEFAULTS.
"""

from __future__ import annotations

#: task → algo → optimizer keyword arguments (sweep of 2026-12-13: 7–9 rates per step rule, 3 seeds,
#: 100 updates, K = 10; the grid is in docs/results.md §4)
TUNED: dict[str, dict[str, dict]] = {
    "viapoint-kin-2": {"reinforce": {"alpha": 0.01, "step": "plain"},
                       "enac": {"alpha": 3e-5, "step": "plain"}},
    "viapoint-kin-10": {"reinforce": {"alpha": 0.4, "step": "normalized"},
                        "enac": {"alpha": 0.4, "step": "normalized"}},
    "viapoint-kin-50": {"reinforce": {"alpha": 1e-3, "step": "plain"},
                        "enac": {"alpha": 1e-3, "step": "plain"}},
    # MuJoCo arms: their own (smaller) sweeps — the kinematic plain rates do not transfer (eNAC at
    # α = 3e-5 reached 1 cm on 3/10 seeds of viapoint-2 and diverged on some)
    "viapoint-2": {"reinforce": {"alpha": 0.15, "step": "normalized"},
                   "enac": {"alpha": 3e-6, "step": "plain"}},
    "viapoint-10": {"reinforce": {"alpha": 0.25, "step": "normalized"},
                    "enac": {"alpha": 0.25, "step": "normalized"}},
    "viapoint-50": {"reinforce": {"alpha": 0.7, "step": "normalized"},
                    "enac": {"alpha": 0.4, "step": "normalized"}},
}

#: used when a task has no sweep entry
DEFAULTS: dict[str, dict] = {
    "reinforce": {"alpha": 0.4, "step": "normalized"},
    "enac": {"alpha": 0.4, "step": "normalized"},
}


def tuned_params(task: str, algo: str) -> dict:
    """Tuned settings of ``algo`` on ``task`` (falls back to the kinematic twin, then DEFAULTS)."""
    for name in (task, task.replace("viapoint-", "viapoint-kin-", 1)):
        if algo in TUNED.get(name, {}):
            return dict(TUNED[name][algo])
    return dict(DEFAULTS.get(algo, {}))
