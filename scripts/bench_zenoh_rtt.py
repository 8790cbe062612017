"""Round trip of a 700-byte message through a Zenoh router on loopback, with Python callbacks at both
ends: put → router → a subscriber that puts it back → router → back. The floor under every hop of
the service. Variants: session.put, a declared publisher, express publishers, and the
``transport/unicast/lowlatency`` transport (QoS off) on router and clients.

    .venv/bin/python scripts/bench_zenoh_rtt.py [--n 300]
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import statistics
import threading
import time

import zenoh

from pi2_dist.transport.session import free_port, make_config

BLOCK = zenoh.CongestionControl.BLOCK


def _conf(mode: str, ep: str, lowlatency: bool, listen: bool = False) -> zenoh.Config:
    c = make_config(mode, **({"listen": [ep]} if listen else {"connect": [ep]}))
    if lowlatency:
        c.insert_json5("transport/unicast/lowlatency", "true")
        c.insert_json5("transport/unicast/qos/enabled", "false")
    return c


def _router(ep: str, lowlatency: bool) -> None:
    session = zenoh.open(_conf("router", ep, lowlatency, listen=True))  # kept referenced: open while we sleep
    time.sleep(3600)
    session.close()


def _echo(ep: str, lowlatency: bool, express: bool) -> None:
    s = zenoh.open(_conf("client", ep, lowlatency))
    pub = s.declare_publisher("rtt/back", congestion_control=BLOCK, express=express)
    sub = s.declare_subscriber("rtt/go", lambda smp: pub.put(smp.payload.to_bytes()))
    time.sleep(3600)
    sub.undeclare()


def measure(variant: str, n: int) -> tuple[float, float]:
    lowlatency, express = variant == "lowlatency", variant == "express"
    ctx = mp.get_context("spawn")
    ep = f"tcp/127.0.0.1:{free_port()}"
    procs = [ctx.Process(target=_router, args=(ep, lowlatency), daemon=True)]
    procs[0].start()
    time.sleep(1.0)
    procs.append(ctx.Process(target=_echo, args=(ep, lowlatency, express), daemon=True))
    procs[1].start()
    s = zenoh.open(_conf("client", ep, lowlatency))
    ev = threading.Event()
    sub = s.declare_subscriber("rtt/back", lambda smp: ev.set())
    pub = s.declare_publisher("rtt/go", congestion_control=BLOCK, express=express)
    time.sleep(1.5)
    payload, rtts = b"x" * 700, []
    try:
        for _ in range(n):
            ev.clear()
            t0 = time.perf_counter()
            if variant == "put":
                s.put("rtt/go", payload, congestion_control=BLOCK)
            else:
                pub.put(payload)
            if ev.wait(1.0):
                rtts.append(time.perf_counter() - t0)
            time.sleep(0.005)  # an idle gap, as between updates
    finally:
        sub.undeclare()
        pub.undeclare()
        s.close()
        for p in procs:
            p.terminate()
            p.join()
    rtts.sort()
    return 1e6 * statistics.median(rtts), 1e6 * rtts[int(0.9 * len(rtts))]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=300)
    args = ap.parse_args()
    print("| variant | median µs | p90 µs |\n|---|---:|---:|")
    for v in ("put", "publisher", "express", "lowlatency"):
        med, p90 = measure(v, args.n)
        print(f"| {v} | {med:.0f} | {p90:.0f} |", flush=True)


if __name__ == "__main__":
    main()
