"""``pi2 render DIR --out video.gif|.mp4 [--update N]``: a video of a run's noiseless rollout.

Renders the rollout of the run's final θ (``DIR/theta.npy``), of θ₀ (``--update 0``: the task's
initial θ) or of a checkpointed update (``--update N``: ``DIR/thetas/update_N.npy``, or the θ of
``DIR/checkpoint.npz`` when that is the checkpoint of update N), offscreen with
``mujoco.Renderer``. Without a display MuJoCo needs an offscreen GL: ``MUJOCO_GL=osmesa`` (Debian
package ``libosmesa6``, CPU, ≈ 20 frames/s at 320×240) or ``egl``; this module picks osmesa when
``libOSMesa`` is installed, else egl, unless ``MUJOCO_GL`` is already set.

A task is renderable when its :meth:`~pi2_dist.core.task.Task.render_spec` gives a scene
(:class:`~pi2_dist.core.task.RenderSpec`: model, ``state0 (nstate,)``, ``ctrl (S,nu)``, camera): the
same open-loop controls its ``execute`` simulates. GIFs are written with ``imageio``
(pillow), MP4 with ``imageio-ffmpeg`` — both in the ``render`` extra (``pip install -e '.[render]'``).
"""

from __future__ import annotations

import ctypes.util
import json
import os
import re
from pathlib import Path
from typing import Optional

import numpy as np
import typer

from .common import fail, task_or_fail


def default_gl() -> str | None:
    """The offscreen GL backend to use when ``MUJOCO_GL`` is unset and there is no display."""
    if os.environ.get("MUJOCO_GL") or os.environ.get("DISPLAY"):
        return None
    if ctypes.util.find_library("OSMesa"):
        return "osmesa"
    if ctypes.util.find_library("EGL"):
        return "egl"
    return None


_gl = default_gl()
if _gl is not None:  # must happen before mujoco's GL context module is imported
    os.environ["MUJOCO_GL"] = _gl
    if _gl == "osmesa":
        os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")


def run_task(run_dir: Path) -> str | None:
    """Task name recorded in a run directory (``config.toml``, ``run.json``, ``config.json``, ``meta.json``)."""
    toml = run_dir / "config.toml"
    if toml.is_file():
        import tomllib

        try:
            doc = tomllib.loads(toml.read_text())
            for d in (doc, doc.get("run", {}), doc.get("learner", {})):
                if isinstance(d, dict) and isinstance(d.get("task"), str):
                    return d["task"]
        except (OSError, ValueError):
            pass
    for name in ("run.json", "config.json", "meta.json"):
        p = run_dir / name
        if p.is_file():
            try:
                doc = json.loads(p.read_text())
            except (OSError, ValueError):
                continue
            if isinstance(doc, dict) and isinstance(doc.get("task"), str):
                return doc["task"]
    return None


def run_updates(run_dir: Path) -> int | None:
    """Number of updates U of the run (``config.toml`` [run] updates), if recorded."""
    import tomllib

    try:
        doc = tomllib.loads((run_dir / "config.toml").read_text())
        u = doc.get("run", doc).get("updates")
        return int(u) if isinstance(u, int) else None
    except (ImportError, OSError, ValueError, AttributeError):
        return None


def run_theta(run_dir: Path, task, update: int | None) -> np.ndarray:
    """θ ``(D,B)`` of the run's final policy, or of update ``update`` (see the module docstring)."""
    shape = (task.layout.n_dof, task.layout.n_basis)
    if update is None:
        path = run_dir / "theta.npy"
        if not path.is_file():
            fail(f"{run_dir}: no theta.npy (the run has not finished; use --update N for a checkpointed one)")
        theta = np.load(path, allow_pickle=False)
    elif update == 0:
        theta = task.initial_theta()
    else:
        path = run_dir / "thetas" / f"update_{update}.npy"
        theta = None
        if path.is_file():
            theta = np.load(path, allow_pickle=False)
        elif (run_dir / "checkpoint.npz").is_file():
            have = None
            with np.load(run_dir / "checkpoint.npz", allow_pickle=False) as z:
                meta = json.loads(str(z["opt_meta"])) if "opt_meta" in z.files else {}
                if "update_index" in meta and "opt_theta" in z.files:
                    # θ of the next update to evaluate; after the final evaluation it stays θ_U
                    have = int(meta["update_index"])
                    total = run_updates(run_dir)
                    if total is not None and have > total:
                        have = total
                    if have == update:
                        theta = z["opt_theta"]
            if theta is None:
                fail(f"{run_dir}: no θ of update {update} (checkpoint.npz holds update {have}; "
                     f"thetas/update_{update}.npy does not exist)")
        else:
            fail(f"{run_dir}: no θ of update {update} (neither thetas/update_{update}.npy nor checkpoint.npz)")
    theta = np.asarray(theta, dtype=float)
    if theta.shape != shape or not np.all(np.isfinite(theta)):
        fail(f"{run_dir}: θ has shape {theta.shape} (or non-finite values); task {task.name} needs {shape}")
    return theta


def render_frames(task, theta: np.ndarray, *, width: int = 320, height: int = 240, fps: float = 25.0,
                  slowmo: float = 1.0, hold: float = 0.4) -> list[np.ndarray]:
    """RGB frames ``(H,W,3) uint8`` of the noiseless rollout of ``theta`` (``slowmo`` > 1 slows it)."""
    import mujoco

    spec = task.render_spec(theta)
    if spec is None:
        raise ValueError(f"task {task.name} has no MuJoCo scene (its render_spec gives none)")
    model, state0, ctrl, camera = spec
    data = mujoco.MjData(model)
    mujoco.mj_setState(model, data, np.asarray(state0, float), mujoco.mjtState.mjSTATE_FULLPHYSICS)
    mujoco.mj_forward(model, data)
    step = max(1, int(round(1.0 / (fps * slowmo * model.opt.timestep))))
    frames = []
    with mujoco.Renderer(model, height=height, width=width) as r:
        for t in range(len(ctrl)):
            if t % step == 0:
                r.update_scene(data, camera=camera)
                frames.append(r.render().copy())
            data.ctrl[:] = ctrl[t]
            mujoco.mj_step(model, data)
        r.update_scene(data, camera=camera)
        last = r.render().copy()
    frames += [last] * max(1, int(round(hold * fps)))
    return frames


def write_video(frames: list[np.ndarray], out: Path, fps: float) -> None:
    suffix = out.suffix.lower()
    try:
        import imageio.v2 as imageio
    except ImportError:
        fail("writing videos needs imageio: pip install -e '.[render]'")
    out.parent.mkdir(parents=True, exist_ok=True)
    if suffix == ".gif":
        # palette quantization keeps a 320×240 GIF of a few seconds at a few hundred KB
        imageio.mimsave(out, frames, duration=1000.0 / fps, loop=0)
    elif suffix == ".mp4":
        try:
            imageio.mimsave(out, frames, fps=fps, format="FFMPEG", codec="libx264", quality=6,
                            macro_block_size=8)
        except (ImportError, ValueError, RuntimeError) as e:
            fail(f"writing MP4 needs imageio-ffmpeg (pip install -e '.[render]'): {e}")
    else:
        fail(f"--out must end in .gif or .mp4, got {out.name!r}")


def render(
    run_dir: Path = typer.Argument(..., help="run directory (theta.npy, curve.csv, config.toml/run.json)"),
    out: Path = typer.Option(..., "--out", help="video file: .gif or .mp4"),
    update: Optional[int] = typer.Option(None, "--update", help="render θ of update N (0: θ₀) instead of the final θ"),
    task: Optional[str] = typer.Option(None, "--task", help="task name (default: from the run directory)"),
    width: int = typer.Option(320, "--width"),
    height: int = typer.Option(240, "--height"),
    fps: float = typer.Option(25.0, "--fps"),
    slowmo: float = typer.Option(1.0, "--slowmo", help="slow motion factor (2: half speed)"),
) -> None:
    """Render the noiseless rollout of a run's θ offscreen to a GIF or MP4."""
    if not run_dir.is_dir():
        fail(f"{run_dir}: not a directory")
    if out.suffix.lower() not in (".gif", ".mp4"):
        fail(f"--out must end in .gif or .mp4, got {out.name!r}")
    if update is not None and update < 0:
        fail(f"--update must be >= 0, got {update}")
    if not (16 <= width <= 1920 and 16 <= height <= 1080) or not fps > 0 or not slowmo > 0:
        fail("need 16 <= width <= 1920, 16 <= height <= 1080, fps > 0 and slowmo > 0")
    name = task or run_task(run_dir)
    if name is None:
        fail(f"{run_dir}: the run directory does not name its task; pass --task")
    t = task_or_fail(name)
    if t.render_spec(t.initial_theta()) is None:
        fail(f"task {name} cannot be rendered (it has no MuJoCo scene: its render_spec gives none)")
    theta = run_theta(run_dir, t, update)
    try:
        frames = render_frames(t, theta, width=width, height=height, fps=fps, slowmo=slowmo)
    except Exception as e:  # noqa: BLE001 - GL set-up errors are the user's to fix; say which
        if re.search(r"gl|osmesa|egl|display|context", str(e), re.I):
            fail(f"offscreen rendering failed ({e}); install libosmesa6 (apt-get install libosmesa6) "
                 f"and run with MUJOCO_GL=osmesa, or MUJOCO_GL=egl with a GPU driver")
        raise
    write_video(frames, out, fps)
    typer.echo(f"wrote {out} ({len(frames)} frames, {out.stat().st_size / 1024:.0f} KB)")


def register(app: typer.Typer) -> None:
    app.command("render")(render)
