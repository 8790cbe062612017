"""A holder of one worker's credential posing as other workers: ``python -m support.forger CONFIG RUN
VICTIM SECONDS`` opens a session with the Zenoh config CONFIG (its own identity) and, for SECONDS,

- declares liveliness tokens under VICTIM's id (other capabilities) and a wildcard token, and withdraws
  and re-declares them over and over (a learner that believed them would drop or change VICTIM);
- publishes forged results under VICTIM's key for run RUN with ticket numbers 1…200, and the same
  under ghost ids it never declared.

It prints ``up:`` once its session is open and ``sent N`` at the end (the puts it made; on a secured
router they are dropped at the router by the access control).
"""

from __future__ import annotations

import sys
import time

import numpy as np
import zenoh

from pi2_dist.protocol import codec, keys


def main(argv: list[str]) -> None:
    config, run, victim, seconds = argv[0], argv[1], argv[2], float(argv[3])
    s = zenoh.open(zenoh.Config.from_file(config))
    print("up:", flush=True)
    sent, tokens = 0, 0
    pubs = {w: s.declare_publisher(keys.result(run, w), congestion_control=zenoh.CongestionControl.BLOCK)
            for w in (victim, "ghost-a", "ghost-b")}
    t_end = time.monotonic() + seconds
    ticket = 1
    while time.monotonic() < t_end:
        toks = [s.liveliness().declare_token(f"{keys.PREFIX}/worker/{victim}/kind=sim/concurrency=1/tasks=nothing"
                                             "/noise=seed")]
        try:
            toks.append(s.liveliness().declare_token(f"{keys.PREFIX}/worker/**"))
        except zenoh.ZError:
            pass
        tokens += len(toks)
        for w, pub in pubs.items():
            n = 2
            msg = codec.Result(run, "e" * 16, 0, w, ticket, (-1, 0), np.zeros((n, 10)), np.zeros(n), ("ok",) * n,
                               ("",) * n, {}, np.zeros(n), np.ones(n))
            pub.put(codec.encode(msg))
            sent += 1
        ticket = ticket % 200 + 1
        time.sleep(0.01)
        for t in toks:
            t.undeclare()
    for p in pubs.values():
        p.undeclare()
    print(f"sent {sent} tokens {tokens}", flush=True)
    s.close()


if __name__ == "__main__":
    main(sys.argv[1:])
