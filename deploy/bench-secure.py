"""What security costs: query/reply round trips through a router, plain TCP vs TLS + usrpwd + ACL.

A router process on 127.0.0.1 (plain, then secured with throwaway certificates); a "learner"
session answers ``pi2/v1/run/bench/job`` queries with a payload, a "worker" session asks N times.
Prints the median and 90th percentile round trip and the time to open a client session.

    .venv/bin/python deploy/bench-secure.py [N] [PAYLOAD_BYTES]
"""

from __future__ import annotations

import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import zenoh

from pi2_dist.protocol import keys
from pi2_dist.transport.secure import client_config, make_certs, router_config
from pi2_dist.transport.session import free_port

ROUTER = "import sys, zenoh\ns = zenoh.open(zenoh.Config.from_file(sys.argv[1]))\nprint('up', flush=True)\nsys.stdin.read()\ns.close()\n"


def bench(router_conf: dict, learner_conf: dict, worker_conf: dict, tmp: Path, n: int, size: int) -> dict:
    path = tmp / "router.json5"
    path.write_text(json.dumps(router_conf))
    r = subprocess.Popen([sys.executable, "-c", ROUTER, str(path)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    assert r.stdout.readline().strip() == "up"
    try:
        t0 = time.perf_counter()
        learner = zenoh.open(zenoh.Config.from_json5(json.dumps(learner_conf)))
        t_open = time.perf_counter() - t0
        worker = zenoh.open(zenoh.Config.from_json5(json.dumps(worker_conf)))
        key, payload = keys.job("bench"), bytes(size)
        q = learner.declare_queryable(key, lambda query: query.reply(key, payload))
        time.sleep(0.5)
        rtt = []
        for _ in range(n):
            t = time.perf_counter()
            replies = [x for x in worker.get(key, consolidation=zenoh.ConsolidationMode.NONE, timeout=5.0) if x.ok]
            rtt.append(time.perf_counter() - t)
            assert len(replies) == 1
        q.undeclare()
        worker.close()
        learner.close()
    finally:
        r.stdin.close()
        r.wait(10)
    rtt.sort()
    return {"open_ms": t_open * 1e3, "median_ms": statistics.median(rtt) * 1e3, "p90_ms": rtt[int(0.9 * n)] * 1e3}


def main() -> None:
    n = int(sys.argv[1]) if len(sys.argv) > 1 else 500
    size = int(sys.argv[2]) if len(sys.argv) > 2 else 1024
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        ep = f"tcp/127.0.0.1:{free_port()}"
        plain_client = {"mode": "client", "connect": {"endpoints": [ep]}, "scouting": {"multicast": {"enabled": False}}}
        plain = bench({"mode": "router", "listen": {"endpoints": [ep]}, "scouting": {"multicast": {"enabled": False}}},
                      plain_client, plain_client, tmp, n, size)
        certs = make_certs(tmp / "certs", workers=("bench",))
        ep = f"tls/127.0.0.1:{free_port()}"
        secured = bench(router_config(certs, listen=[ep]), client_config("learner", certs, connect=[ep]),
                        client_config("worker", certs, connect=[ep], worker="bench"), tmp, n, size)
    print(f"{n} query/reply round trips of {size} B through a router on 127.0.0.1")
    print(f"{'':<28}{'open client':>12}{'median':>10}{'p90':>10}")
    for name, r in (("plain TCP", plain), ("TLS + usrpwd + ACL", secured)):
        print(f"{name:<28}{r['open_ms']:>10.1f}ms{r['median_ms']:>8.3f}ms{r['p90_ms']:>8.3f}ms")


if __name__ == "__main__":
    main()
