"""The example task package ``examples/obstacle_arm``, as a user gets it: installed from its own
``pyproject.toml`` (pip, offline, into an empty directory), its task is registered through its entry
point, passes ``pi2 check-task`` and its own tests, learns through ``pi2 local`` (router, 2 worker
processes, learner) and renders its video with ``pi2 render`` (``MUJOCO_GL=osmesa``: Debian's
libosmesa6, which CI installs)."""

from __future__ import annotations

import csv
import ctypes.util
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from support.install import env_with, pi2, pip_install

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "obstacle_arm"


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    site = tmp_path_factory.mktemp("site")
    pip_install(site, EXAMPLE)
    assert (site / "pi2_obstacle_arm" / "arm.xml").is_file()  # the model travels as package data
    return site


def test_installed_it_is_registered_and_passes_check_task_and_its_tests(site):
    env = env_with(site)
    p = pi2(["check-task", "arm-obstacle", "--json"], env)
    assert p.returncode == 0, p.stdout + p.stderr
    report = json.loads(p.stdout)
    assert report["ok"] and report["checks"][0]["detail"].startswith("pi2_obstacle_arm.task.ObstacleArm")
    t = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", str(EXAMPLE / "tests")],
                       cwd=site, env=env, capture_output=True, text=True, timeout=300)
    assert t.returncode == 0 and "3 passed" in t.stdout, t.stdout + t.stderr
    assert "arm-obstacle" not in pi2(["tasks"], env_with()).stdout  # not installed: not registered


@pytest.fixture(scope="module")
def run_dir(site, tmp_path_factory):
    """10 updates of ``pi2 local`` (router, 2 worker processes, learner) on the installed task."""
    out = tmp_path_factory.mktemp("arm") / "run"
    p = pi2(["local", "--task", "arm-obstacle", "--workers", "2", "--updates", "10", "--rollouts", "10",
             "--seed", "0", "--out", out, "--no-progress"], env_with(site))
    assert p.returncode == 0, p.stderr[-3000:]
    return out


def test_it_learns_through_pi2_local(run_dir):
    with open(run_dir / "curve.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [int(r["update"]) for r in rows] == list(range(11))
    first, last = rows[0], rows[-1]
    assert float(first["clearance"]) < -0.02 < 0.02 < float(last["clearance"])  # through the post, then around it
    assert float(last["cost"]) < 0.01 * float(first["cost"])


def test_its_video_renders(site, run_dir, tmp_path):
    if not (os.environ.get("MUJOCO_GL") or ctypes.util.find_library("OSMesa") or ctypes.util.find_library("EGL")):
        pytest.skip("no offscreen GL backend: install libosmesa6 (MUJOCO_GL=osmesa) or an EGL driver")
    gl = os.environ.get("MUJOCO_GL") or ("osmesa" if ctypes.util.find_library("OSMesa") else "egl")
    video = tmp_path / "arm.gif"
    p = pi2(["render", run_dir, "--out", video, "--width", "96", "--height", "72", "--fps", "10"],
            env_with(site, MUJOCO_GL=gl, PYOPENGL_PLATFORM=gl))
    assert p.returncode == 0, p.stderr
    import imageio.v2 as imageio

    frames = imageio.mimread(video)
    assert len(frames) > 5 and frames[0].shape[:2] == (72, 96)
    assert not np.array_equal(frames[0], frames[len(frames) // 2])  # the arm moves
