"""Tasks register through ``pi2_dist.tasks`` entry points: a package of one's own, installed only as a
``*.dist-info`` directory on ``PYTHONPATH`` (what pip writes), is listed by ``pi2 tasks`` and learned by
``pi2 run`` in real processes; a broken entry point is one line naming it; ``PI2_PLUGINS`` still adds
modules alongside."""

from __future__ import annotations

import csv
import os
import subprocess
import sys
from pathlib import Path

import pytest

from pi2_dist.core import registry

TESTS = Path(__file__).resolve().parent
PI2 = [sys.executable, "-m", "pi2_dist.cli"]

#: a task package of a user's own: one module registering a task on import, one Task subclass
DEMO = '''
import numpy as np

from pi2_dist.core.dmp import DMP
from pi2_dist.core.registry import register
from pi2_dist.core.task import Layout, Task


class Reach(Task):
    """One DOF that should be at 0.8 half way through its 0.2 s movement."""

    description = "demo: one DOF reaching 0.8 at 0.1 s"
    tags = ("demo",)

    def __init__(self):
        self.layout = Layout(n_dof=1, n_basis=5, duration=0.2, dt=0.01)
        self._dmp = DMP(np.zeros(1), np.ones(1), n_basis=5, duration=0.2, dt=0.01)

    def dmp(self):
        return self._dmp

    def sigma0(self):
        return np.array([20.0])

    def control_cost_matrix(self):
        return 1e-6 * np.eye(5)

    def execute(self, traj, *, threads=1):
        return {"y": traj.y}, np.isfinite(traj.y).all(axis=(1, 2))

    def cost(self, signals):
        y = signals["y"]
        q = np.zeros(y.shape[:2])
        q[:, 9] = 1e3 * (y[:, 9, 0] - 0.8) ** 2
        return q, np.zeros(y.shape[0])


class ReachClass(Reach):
    name = "demo-class"
    description = "demo: the same, registered as a class by its entry point"


register("demo-reach", Reach, description=Reach.description, tags=Reach.tags)

NOT_A_TASK = 42
'''


def make_dist(site: Path, dist: str, entry_points: dict[str, str], modules: dict[str, str]) -> Path:
    """What ``pip install --target site`` leaves for a distribution: its modules and a ``*.dist-info``
    directory with ``METADATA`` and ``entry_points.txt``."""
    site.mkdir(parents=True, exist_ok=True)
    for name, text in modules.items():
        (site / f"{name}.py").write_text(text)
    info = site / f"{dist.replace('-', '_')}-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {dist}\nVersion: 0.1\n")
    lines = "".join(f"{k} = {v}\n" for k, v in entry_points.items())
    (info / "entry_points.txt").write_text(f"[{registry.GROUP}]\n{lines}")
    return site


def pi2(args: list[str], cwd: Path, pythonpath: list[Path], plugins: str = "") -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PI2_PLUGINS")}
    env["PYTHONPATH"] = os.pathsep.join(map(str, pythonpath))
    if plugins:
        env["PI2_PLUGINS"] = plugins
    return subprocess.run(PI2 + args, cwd=cwd, env=env, capture_output=True, text=True, timeout=120)


def listed(stdout: str) -> dict[str, str]:
    return {ln.split()[0]: ln for ln in stdout.splitlines() if ln.strip()}


def test_a_package_registered_only_by_entry_points_is_listed_and_runs(tmp_path):
    site = make_dist(tmp_path / "site", "pi2-demo-tasks",
                     {"demo": "pi2_demo_tasks", "demo-class": "pi2_demo_tasks:ReachClass"}, {"pi2_demo_tasks": DEMO})
    p = pi2(["tasks"], tmp_path, [site])
    assert p.returncode == 0, p.stderr
    tasks = listed(p.stdout)
    assert "demo: one DOF reaching 0.8" in tasks["demo-reach"] and "[demo]" in tasks["demo-reach"]
    assert "registered as a class" in tasks["demo-class"]
    assert "viapoint-kin-2" in tasks and "phantom-gains" in tasks  # the package's own entry points
    for name in ("demo-reach", "demo-class"):
        out = tmp_path / name
        r = pi2(["run", "--task", name, "--updates", "3", "--rollouts", "4", "--reuse", "2", "--seed", "1",
                 "--out", str(out)], tmp_path, [site])
        assert r.returncode == 0, r.stderr
        with open(out / "curve.csv") as f:
            rows = list(csv.DictReader(f))
        assert [int(r["update"]) for r in rows] == [0, 1, 2, 3]
        assert float(rows[-1]["cost"]) < float(rows[0]["cost"])  # it learned
    # without the distribution on the path, nothing else knows these tasks
    p = pi2(["tasks"], tmp_path, [])
    assert p.returncode == 0 and "demo-reach" not in p.stdout and "viapoint-kin-2" in p.stdout


def test_entry_points_and_plugins_together(tmp_path):
    site = make_dist(tmp_path / "site", "pi2-demo-tasks", {"demo": "pi2_demo_tasks"}, {"pi2_demo_tasks": DEMO})
    p = pi2(["tasks"], tmp_path, [site, TESTS], plugins="support.tasks")
    assert p.returncode == 0, p.stderr
    assert {"demo-reach", "diverge-kin-2", "slow-kin-2", "viapoint-2"} <= set(listed(p.stdout))


@pytest.mark.parametrize("value, says", [
    ("pi2_no_such_module", "ModuleNotFoundError: No module named 'pi2_no_such_module'"),
    ("pi2_demo_raises", "RuntimeError: the robot cable is unplugged"),
    ("pi2_demo_tasks:NOT_A_TASK", "names an object of type int, not a module or a Task subclass"),
    ("pi2_demo_tasks:Reach", "is already registered"),  # the module itself registered the name
    ("pi2_demo_dup", "task 'viapoint-kin-2' is already registered"),
], ids=["missing-module", "raises", "not-a-task", "name-taken", "duplicate"])
def test_a_broken_entry_point_is_one_line_naming_it(tmp_path, value, says):
    modules = {"pi2_demo_tasks": DEMO,
               "pi2_demo_raises": "raise RuntimeError('the robot cable\\nis unplugged')\n",
               "pi2_demo_dup": "from pi2_dist.core.registry import register\n"
                               "from tasks.viapoint import KinematicViaPointArm\n"
                               "register('viapoint-kin-2', lambda: KinematicViaPointArm(2))\n"}
    name = "demo-reach" if value.endswith(":Reach") else "broken"
    site = make_dist(tmp_path / "site", "pi2-broken-demo", {name: value}, modules)
    for args in (["tasks"], ["run", "--task", "viapoint-kin-2", "--updates", "1", "--rollouts", "4"]):
        p = pi2(args, tmp_path, [site])
        assert p.returncode == 2 and "Traceback" not in p.stderr, p.stderr
        lines = p.stderr.strip().splitlines()
        assert len(lines) == 1, p.stderr
        assert f"entry point '{name} = {value}' of pi2-broken-demo 0.1" in lines[0] and says in lines[0], lines[0]
        assert p.stdout == ""


def test_the_package_tasks_come_from_its_own_entry_points():
    from importlib import metadata

    own = {ep.value for ep in registry.entry_points() if ep.dist is not None and ep.dist.name == "pi2-dist"}
    sources = {e.source for e in registry.entries() if "paper" in e.tags}
    assert sources and sources <= own, (sources, own)
    assert metadata.distribution("pi2-dist").entry_points.select(group=registry.GROUP)


def test_an_empty_registry_says_where_tasks_come_from(monkeypatch):
    for name, value in (("_REGISTRY", {}), ("_loaded", True), ("_error", None)):
        monkeypatch.setattr(registry, name, value)
    with pytest.raises(registry.UnknownTaskError, match="no pi2_dist.tasks entry points"):
        registry.make("viapoint-kin-2")
