"""``pi2 render``: frame size, ``--compare``, the caption, the task's markers and trace in the scene,
and a task without the optional render hooks. Real MuJoCo; what needs an offscreen GL runs in a
child process (the GL backend is chosen when mujoco is first imported), measured from the frames
and the scene, not from golden pixels."""

from __future__ import annotations

import ctypes.util
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from pi2_dist.core import registry
from pi2_dist.core.task import Layout, Marker, RenderSpec, RenderView

ROOT = Path(__file__).resolve().parents[1]
PI2 = [sys.executable, "-m", "pi2_dist.cli"]
TASK = "viapoint-2"


def _gl() -> str | None:
    if os.environ.get("MUJOCO_GL"):
        return os.environ["MUJOCO_GL"]
    if ctypes.util.find_library("OSMesa"):
        return "osmesa"
    if ctypes.util.find_library("EGL"):
        return "egl"
    return None


needs_gl = pytest.mark.skipif(_gl() is None, reason="no offscreen GL: install libosmesa6 (MUJOCO_GL=osmesa) or EGL")


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    """A short learned run of the 2-DOF arm (θ₀ and θ₃ give different captions)."""
    pytest.importorskip("PIL")
    from typer.testing import CliRunner

    from pi2_dist.cli import app

    out = tmp_path_factory.mktemp("render") / "run"
    r = CliRunner().invoke(app, ["run", "--task", TASK, "--updates", "3", "--out", str(out)])
    assert r.exit_code == 0, r.output
    return out


def _png(path: Path) -> np.ndarray:
    from PIL import Image

    with Image.open(path) as im:
        return np.asarray(im.convert("RGB"))


def _render(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    p = subprocess.run([*PI2, "render", *args], cwd=cwd, capture_output=True, text=True, timeout=240)
    assert p.returncode == 0, p.stderr[-3000:]
    return p


# --- the scene (no GL needed: mjv_updateScene fills the scene on the CPU) ------------------------------
def _scene(task, theta, steps: int):
    import mujoco

    from pi2_dist.cli.render import SceneDressing

    model, state0, ctrl, _ = task.render_spec(theta)
    data = mujoco.MjData(model)
    mujoco.mj_setState(model, data, state0, mujoco.mjtState.mjSTATE_FULLPHYSICS)
    mujoco.mj_forward(model, data)
    dressing = SceneDressing(model, task.render_view())
    dressing.record(data)
    for t in range(steps):
        data.ctrl[:] = ctrl[t]
        mujoco.mj_step(model, data)
        dressing.record(data)
    scene = mujoco.MjvScene(model, maxgeom=2000)
    mujoco.mjv_updateScene(model, data, mujoco.MjvOption(), None, mujoco.MjvCamera(), mujoco.mjtCatBit.mjCAT_ALL, scene)
    before = scene.ngeom
    added = dressing.dress(scene)
    return scene, before, added, data


def test_the_via_point_and_the_end_effector_trace_are_user_geoms_of_the_scene():
    import mujoco

    task = registry.make(TASK)
    scene, before, added, data = _scene(task, task.initial_theta(), 150)
    assert scene.ngeom == before + added
    geoms = [scene.geoms[i] for i in range(before, scene.ngeom)]
    spheres = [g for g in geoms if g.type == mujoco.mjtGeom.mjGEOM_SPHERE]
    capsules = [g for g in geoms if g.type == mujoco.mjtGeom.mjGEOM_CAPSULE]
    (via,) = task.path_markers().values()
    assert len(spheres) == 1 and np.allclose(spheres[0].pos, [via[0], via[1], 0.0])
    assert 10 <= len(capsules) <= 240  # 150 steps of path, drawn as at most TRACE_SEGMENTS segments
    # the trace ends where the end effector is now
    ee = data.site("end_effector").xpos
    assert min(np.linalg.norm(np.asarray(g.pos) - ee) for g in capsules) < 0.05
    # the trace grows with the motion
    _, _, added_early, _ = _scene(task, task.initial_theta(), 20)
    assert added_early < added


def test_every_registered_scene_names_what_its_view_traces_and_tracks():
    from pi2_dist.cli.render import SceneDressing

    for name in registry.names():
        task = registry.make(name)
        spec = task.render_spec(task.initial_theta())
        if spec is None:
            continue
        SceneDressing(spec.model, task.render_view())  # raises on a trace/track name the model lacks
        assert isinstance(task.render_caption({}), str)  # no metrics: no crash


class Pendulum:
    """A user task with a scene but none of the optional render hooks."""

    XML = """<mujoco><worldbody><light pos="0 0 2"/><camera name="front" pos="0 -1.5 0.3" xyaxes="1 0 0 0 0.2 1"/>
      <geom type="plane" size="2 2 .1" rgba=".8 .8 .8 1"/>
      <body pos="0 0 0.6"><joint name="j" axis="0 1 0"/><geom type="capsule" fromto="0 0 0 0.3 0 0" size="0.03"/></body>
      </worldbody><actuator><motor joint="j"/></actuator></mujoco>"""


def _user_task():
    import mujoco

    from pi2_dist.core.dmp import DMP
    from pi2_dist.core.task import Task

    class UserPendulum(Task):
        name = "user-pendulum"

        def __init__(self):
            self.layout = Layout(n_dof=1, n_basis=3, duration=0.2, dt=0.01)
            self._dmp = DMP(np.zeros(1), np.ones(1), n_basis=3, duration=0.2, dt=0.01)
            self.model = mujoco.MjModel.from_xml_string(Pendulum.XML)

        def dmp(self):
            return self._dmp

        def sigma0(self):
            return np.ones(1)

        def control_cost_matrix(self):
            return np.eye(3)

        def execute(self, traj, *, threads=1):
            return {"y": traj.y}, np.ones(traj.y.shape[0], bool)

        def cost(self, signals):
            return signals["y"][..., 0] ** 2, np.zeros(signals["y"].shape[0])

        def render_spec(self, theta):
            d = mujoco.MjData(self.model)
            state = np.empty(mujoco.mj_stateSize(self.model, mujoco.mjtState.mjSTATE_FULLPHYSICS))
            mujoco.mj_getState(self.model, d, state, mujoco.mjtState.mjSTATE_FULLPHYSICS)
            ctrl = np.repeat(self.dmp().run(np.asarray(theta, float)[None]).y[0], 1, axis=0)
            return RenderSpec(self.model, state, ctrl, "front")

    return UserPendulum()


def test_a_task_without_the_optional_hooks_adds_nothing_to_its_scene():
    task = _user_task()
    assert task.render_view() == RenderView() and task.render_caption({"x": 1.0}) == ""
    _, _, added, _ = _scene(task, task.initial_theta(), 10)
    assert added == 0


def test_side_by_side_holds_the_shorter_clip_and_doubles_the_width():
    from pi2_dist.cli.render import side_by_side

    a = [np.full((4, 6, 3), i, np.uint8) for i in range(3)]
    b = [np.full((4, 6, 3), 100 + i, np.uint8) for i in range(5)]
    out = side_by_side(a, b)
    assert len(out) == 5 and out[0].shape == (4, 12, 3)
    assert out[4][0, 0, 0] == 2 and out[4][0, 6, 0] == 104


def test_a_bad_size_is_one_line(run_dir, tmp_path):
    p = subprocess.run([*PI2, "render", str(run_dir), "--out", str(tmp_path / "v.gif"), "--size", "640by480"],
                       cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and p.stderr.strip().splitlines() == [p.stderr.strip()] and "--size" in p.stderr
    assert not (tmp_path / "v.gif").exists()


# --- frames (offscreen GL) ---------------------------------------------------------------------------
@needs_gl
def test_default_size_compare_width_and_the_caption_of_each_update(run_dir, tmp_path):
    pytest.importorskip("imageio")
    _render(str(run_dir), "--out", str(tmp_path / "both.png"), "--at", "0", "--compare", cwd=ROOT)
    both = _png(tmp_path / "both.png")
    assert both.shape == (480, 1280, 3)  # --compare: two 640×480 frames side by side
    start, final = both[:, :640].astype(int), both[:, 640:].astype(int)
    # at t = 0 both updates show the same scene (same start state, no trace yet): only the caption
    # band at the top differs, and it does, with the update and cost of each
    band = 40
    diff = np.abs(final - start)
    assert diff[:band].mean() > 1.0
    assert diff[band + 40:].mean() < 0.2
    # a short GIF of the final θ: 640×480 by default, the last frame shows the end of the motion
    import imageio.v2 as imageio

    _render(str(run_dir), "--out", str(tmp_path / "v.gif"), "--fps", "8", cwd=ROOT)
    frames = imageio.mimread(tmp_path / "v.gif")
    assert frames[0].shape[:2] == (480, 640) and len(frames) >= 3
    assert np.abs(frames[-1][..., :3].astype(int) - frames[0][..., :3]).mean() > 0.5


@needs_gl
def test_markers_and_trace_change_the_picture_and_a_task_without_hooks_renders(tmp_path):
    """In a child with the GL set up: the arm late in its motion with and without its view, and the
    user task without render_view / render_caption, captioned."""
    code = textwrap.dedent(f"""
        import sys, numpy as np
        sys.path.insert(0, {str(Path(__file__).parent)!r})
        from pi2_dist.cli import render as R
        from pi2_dist.core import registry
        from pi2_dist.core.task import RenderView
        from test_render import _user_task
        arm = registry.make({TASK!r})
        th = arm.initial_theta()
        dressed = R.render_frames(arm, th, width=160, height=120, at=0.4)[0]
        bare = R.render_frames(arm, th, width=160, height=120, at=0.4, view=RenderView())[0]
        user = _user_task()
        lines = R.caption_lines(user, "update 0 (start)", *R.rollout_summary(user, user.initial_theta()))
        clip = R.render_frames(user, user.initial_theta(), width=96, height=72, fps=50, caption=lines)
        np.savez({str(tmp_path / "out.npz")!r}, dressed=dressed, bare=bare, clip=np.stack(clip),
                 line2=np.array(lines[1]))
    """)
    p = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=240)
    assert p.returncode == 0, p.stderr[-3000:]
    with np.load(tmp_path / "out.npz", allow_pickle=False) as z:
        dressed, bare, clip, line2 = z["dressed"], z["bare"], z["clip"], str(z["line2"])
    changed = np.any(dressed != bare, axis=-1)
    assert dressed.shape == (120, 160, 3) and changed.mean() > 0.002  # the via-point and the path
    red = (dressed[..., 0] > 150) & (dressed[..., 1] < 80) & (dressed[..., 2] < 80)
    assert red[changed].any()  # the via-point's red sphere is among what the view adds
    assert clip.shape[1:] == (72, 96, 3) and len(clip) >= 5 and line2 == ""
    assert clip.std() > 5  # a picture, not a blank frame
