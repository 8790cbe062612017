"""Installing a task package the way a user does, offline and cheaply: ``pip install --no-deps
--no-build-isolation --no-index --target SITE DIR...`` builds each package from its own
``pyproject.toml`` with the venv's setuptools and leaves it, with its ``*.dist-info`` (the entry
points), in ``SITE``; a process with ``SITE`` on ``PYTHONPATH`` then sees the tasks registered."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

PI2 = [sys.executable, "-m", "pi2_dist.cli"]


def pip_install(site: Path, *packages: Path) -> None:
    """Install the package directories ``packages`` into ``site``. Each is built from a copy (setuptools
    builds in the source tree: ``build/``, ``*.egg-info``), so the sources stay as they are."""
    copies = []
    with tempfile.TemporaryDirectory() as tmp:
        for k, pkg in enumerate(packages):
            copies.append(Path(tmp) / f"{k}-{Path(pkg).name}")
            shutil.copytree(pkg, copies[-1], ignore=shutil.ignore_patterns("build", "*.egg-info", "__pycache__"))
        p = subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation",
                            "--no-index", "--target", str(site), *map(str, copies)],
                           capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, (f"pip could not build the package offline (the venv needs setuptools >= 70.1 or "
                               f"wheel: `make install` puts them in): {p.stderr[-2000:]}")


def env_with(*paths: Path, plugins: str = "", **extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PI2_PLUGINS")}
    env["PYTHONPATH"] = os.pathsep.join(map(str, paths))
    if plugins:
        env["PI2_PLUGINS"] = plugins
    env.update(extra)
    return env


def pi2(args: list[str], env: dict[str, str], cwd: Path | None = None, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run(PI2 + [str(a) for a in args], env=env, cwd=cwd, capture_output=True, text=True,
                          timeout=timeout)
