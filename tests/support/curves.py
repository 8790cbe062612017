"""Short learning curves of every registered task × every updater, through the commands users run.

``python -m support.curves record FILE`` (from ``tests/``) writes them; ``tests/test_curves_recorded.py``
runs them again and compares bit for bit with ``tests/data/curves.json``, recorded before the package
layout changed. Only the ``pi2`` commands are used (``pi2 run`` in one process, ``pi2 local`` as the
user starts it), so the check does not depend on where a module lives. OpenBLAS is pinned to its
Haswell kernels (``OPENBLAS_CORETYPE``): its kernels for other CPU families differ in the last bits.
"""

from __future__ import annotations

import csv
import hashlib
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

U, K, REUSE, SEED = 3, 6, 2, 5
ENV = {"OPENBLAS_CORETYPE": "Haswell", "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}
#: through `pi2 local`: every updater on one task, every task with PI² (a local run starts processes)
LOCAL_TASK = "viapoint-kin-10"


def _flags(task: str, algo: str) -> list[str]:
    return ["--task", task, "--algo", algo, "-U", str(U), "-K", str(K), "--reuse", str(REUSE), "--seed", str(SEED)]


TIMING = ("update_s", "wall", "workers")  # columns of `pi2 local` that say how, not what, it learned


def _read(out: Path) -> dict:
    theta = np.load(out / "theta.npy")
    with open(out / "curve.csv", newline="") as f:
        rows = list(csv.reader(f))
    keep = [k for k, name in enumerate(rows[0]) if name not in TIMING]
    return {"curve": "\n".join(",".join(r[k] for k in keep) for r in rows),
            "theta": hashlib.sha256(np.ascontiguousarray(theta, dtype="<f8").tobytes()).hexdigest()}


def in_process(cases: list[tuple[str, str]]) -> dict[str, dict]:
    """``pi2 run`` for each case, in this process (the CLI's own entry, one import of everything)."""
    from pi2_dist.cli import app

    got = {}
    with tempfile.TemporaryDirectory() as tmp:
        for task, algo in cases:
            out = Path(tmp) / f"{task}-{algo}"
            app(["run", *_flags(task, algo), "--out", str(out)], standalone_mode=False)
            got[f"{task} {algo}"] = _read(out)
    return got


def local_cases(tasks: list[str], algos: list[str]) -> list[tuple[str, str]]:
    return sorted({(LOCAL_TASK, a) for a in algos} | {(t, "pi2") for t in tasks})


def through_local(cases: list[tuple[str, str]], tmp: Path) -> dict[str, dict]:
    """``pi2 local`` (router, 2 worker processes, learner) for each case."""
    got = {}
    for task, algo in cases:
        out = tmp / f"local-{task}-{algo}"
        subprocess.run([sys.executable, "-m", "pi2_dist.cli", "local", *_flags(task, algo), "-W", "2", "--out",
                        str(out), "--no-progress"], check=True, env={**os.environ, **ENV}, capture_output=True,
                       timeout=300)
        got[f"{task} {algo}"] = _read(out)
    return got


def registered() -> tuple[list[str], list[str]]:
    """Task and updater names, as ``pi2 tasks`` and ``pi2 run --help`` know them (read in a child)."""
    code = ("import json; from pi2_dist.core import registry; from pi2_dist.optim.factory import algo_names; "
            "print(json.dumps([registry.names(), algo_names()]))")
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True,
                         env={**os.environ, **ENV})
    tasks, algos = json.loads(out.stdout)
    return tasks, algos


def main(argv: list[str]) -> None:
    if argv[:1] == ["inprocess"]:  # the child: cases as JSON on stdin, curves as JSON on stdout
        cases = [tuple(c) for c in json.loads(sys.stdin.read())]
        sys.stdout.flush()
        real = sys.stdout
        sys.stdout = sys.stderr  # the commands' own output must not mix with the JSON
        got = in_process(cases)
        sys.stdout = real
        print(json.dumps(got))
        return
    if argv[:1] == ["record"]:
        tasks, algos = registered()
        cases = [(t, a) for t in tasks for a in algos]
        rec = {"U": U, "K": K, "reuse": REUSE, "seed": SEED, "tasks": tasks, "algos": algos,
               "in_process": run_child(cases)}
        with tempfile.TemporaryDirectory() as tmp:
            rec["local"] = through_local(local_cases(tasks, algos), Path(tmp))
        Path(argv[1]).write_text(json.dumps(rec, indent=1, sort_keys=True) + "\n")
        return
    raise SystemExit("usage: python -m support.curves record FILE")


def run_child(cases: list[tuple[str, str]]) -> dict[str, dict]:
    """The in-process curves, computed in a child with the pinned environment."""
    here = Path(__file__).resolve().parent.parent
    out = subprocess.run([sys.executable, "-m", "support.curves", "inprocess"], input=json.dumps(cases),
                         capture_output=True, text=True, check=True, cwd=here, env={**os.environ, **ENV},
                         timeout=1200)
    return json.loads(out.stdout)


if __name__ == "__main__":
    main(sys.argv[1:])
