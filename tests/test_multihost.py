"""``deploy/test-multihost.sh``: routers, a learner and workers on separate network namespaces.

Runs only as root where ``ip netns add`` works (it needs no internet and touches nothing outside the
namespaces it creates); skips with the reason otherwise. About 45 s on two busy cores.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "deploy" / "test-multihost.sh"
SKIP = 77  # the script's "cannot run here" exit code


def _why_not() -> str | None:
    if not sys.platform.startswith("linux"):
        return "network namespaces are Linux-only"
    if os.geteuid() != 0:
        return "needs root for `ip netns` (run: sudo deploy/test-multihost.sh)"
    for tool in ("ip", "openssl", "bash"):
        if shutil.which(tool) is None:
            return f"needs {tool}"
    return None


def test_multihost_link_cut_and_rejoin_keep_the_curve():
    why = _why_not()
    if why:
        pytest.skip(f"multi-host test skipped: {why}")
    pi2 = Path(sys.executable).with_name("pi2")
    p = subprocess.Popen(["bash", str(SCRIPT)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         env={**os.environ, "PI2": str(pi2)})
    try:
        out, err = p.communicate(timeout=240)
    except subprocess.TimeoutExpired:
        p.terminate()  # SIGTERM: the script's trap stops its processes and deletes its namespaces
        out, err = p.communicate(timeout=60)
        pytest.fail(f"test-multihost.sh timed out:\n{out[-3000:]}\n{err[-2000:]}")
    if p.returncode == SKIP:
        pytest.skip(f"multi-host test skipped: {out.strip() or err.strip()}")
    assert p.returncode == 0, f"{out[-3000:]}\n{err[-2000:]}"
    assert "PASS: curves identical" in out
    assert "w2 rejoined" in out
