"""``pi2 render DIR --out video.gif|.mp4 [--update N]``: a video of a run's noiseless rollout.

Renders the rollout of the run's final θ (``DIR/theta.npy``), of θ₀ (``--update 0``: the task's
initial θ) or of a checkpointed update (``--update N``: ``DIR/thetas/update_N.npy``, or the θ of
``DIR/checkpoint.npz`` when that is the checkpoint of update N), offscreen with
``mujoco.Renderer``. Without a display MuJoCo needs an offscreen GL: ``MUJOCO_GL=osmesa`` (Debian
package ``libosmesa6``, CPU) or ``egl``; this module picks osmesa when
``libOSMesa`` is installed, else egl, unless ``MUJOCO_GL`` is already set.

A task is renderable when its :meth:`~pi2_dist.core.task.Task.render_spec` gives a scene
(:class:`~pi2_dist.core.task.RenderSpec`: model, ``state0 (nstate,)``, ``ctrl (S,nu)``, camera): the
same open-loop controls its ``execute`` simulates. Its optional
:meth:`~pi2_dist.core.task.Task.render_view` adds markers (a via-point, the edges of a gap) and
the growing path of a site as user geoms of the scene, and may name a body for the camera to
follow; :meth:`~pi2_dist.core.task.Task.render_caption` adds the task's summary to the caption
(task, update, noiseless cost, time) drawn on every frame. ``--compare`` puts the start (θ₀) and
the rendered θ side by side. Frames are 640×480 by default (``--size WxH``). GIFs are written with
``imageio`` (Pillow, palette quantized), MP4 with ``imageio-ffmpeg`` — both in the ``render``
extra (``pip install -e '.[render]'``).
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


DEFAULT_SIZE = (640, 480)
#: longest trace drawn, in segments (a longer path is drawn every k-th simulation step)
TRACE_SEGMENTS = 240


def parse_size(text: str) -> tuple[int, int]:
    """``"640x480"`` → ``(640, 480)``; a one-line error for anything else."""
    m = re.fullmatch(r"\s*(\d+)\s*[xX×]\s*(\d+)\s*", text)
    if m is None:
        fail(f"--size wants WIDTHxHEIGHT, e.g. 640x480, got {text!r}")
    return int(m.group(1)), int(m.group(2))


def rollout_summary(task, theta: np.ndarray) -> tuple[float, dict[str, float]]:
    """Noiseless total cost of ``theta`` (as the learning curve counts it: ``φ + Σ_t (q_t + ½ Σ_d
    θ_dᵀRθ_d)``) and the task's metrics of that rollout."""
    lay = task.layout
    theta = np.asarray(theta, float)
    batch = task.rollout(np.broadcast_to(theta, (1, lay.n_steps) + theta.shape).copy())
    control = 0.5 * float(np.sum((theta @ task.control_cost_matrix()) * theta))
    cost = float(batch.phi[0] + np.sum(batch.q[0]) + lay.n_steps * control)
    return cost, {k: float(v[0]) for k, v in batch.metrics.items()}


def caption_lines(task, label: str, cost: float, metrics: dict[str, float]) -> tuple[str, str]:
    """The two lines of a clip's caption: task, which θ and its cost; the task's own summary."""
    return f"{task.name} · {label} · cost {cost:.4g}", task.render_caption(metrics)


def _font(height: int):
    from PIL import ImageFont

    size = max(9, int(round(height / 26)))
    try:
        return ImageFont.load_default(size=size), size
    except TypeError:  # Pillow < 10.1: the fixed bitmap font
        return ImageFont.load_default(), 11


def draw_caption(frame: np.ndarray, lines: tuple[str, str], time_s: float | None = None) -> np.ndarray:
    """``frame (H,W,3)`` with a darkened band at the top holding ``lines`` (and ``t = …`` at the right)."""
    from PIL import Image, ImageDraw

    h, w = frame.shape[:2]
    font, size = _font(h)
    pad = max(2, size // 3)
    band = min(h, 2 * int(size * 1.3) + 2 * pad)
    out = frame.copy()
    out[:band] = (out[:band].astype(np.uint16) * 2 // 7).astype(np.uint8)
    img = Image.fromarray(out)
    draw = ImageDraw.Draw(img)
    draw.text((pad, pad), lines[0], fill=(255, 255, 255), font=font)
    if lines[1]:
        draw.text((pad, pad + int(size * 1.3)), lines[1], fill=(255, 225, 120), font=font)
    if time_s is not None:
        t = f"t = {time_s:.2f} s"
        draw.text((w - pad - draw.textlength(t, font=font), pad), t, fill=(255, 255, 255), font=font)
    return np.asarray(img)


def _object(model, name: str) -> tuple[str, int]:
    """``("site"|"body", id)`` of a site or body called ``name``."""
    import mujoco

    for kind, obj in (("site", mujoco.mjtObj.mjOBJ_SITE), ("body", mujoco.mjtObj.mjOBJ_BODY)):
        i = mujoco.mj_name2id(model, obj, name)
        if i >= 0:
            return kind, i
    raise ValueError(f"the model has no site or body called {name!r}")


def _position(data, obj: tuple[str, int]) -> np.ndarray:
    kind, i = obj
    return (data.site_xpos[i] if kind == "site" else data.xpos[i]).copy()


class SceneDressing:
    """What :class:`~pi2_dist.core.task.RenderView` adds to a scene after ``mjv_updateScene``:
    its markers and the trace so far, as user geoms (``mjv_initGeom`` / ``mjv_connector``)."""

    SHAPES = {"sphere": "mjGEOM_SPHERE", "box": "mjGEOM_BOX", "cylinder": "mjGEOM_CYLINDER"}

    def __init__(self, model, view) -> None:
        self.view = view
        self.trace_obj = _object(model, view.trace) if view.trace else None
        self.track_obj = _object(model, view.track) if view.track else None
        for m in view.markers:
            if m.shape not in self.SHAPES:
                raise ValueError(f"marker shape must be one of {', '.join(self.SHAPES)}, got {m.shape!r}")
        self.points: list[np.ndarray] = []

    def record(self, data) -> None:
        """Append the traced point's position now (once per simulation step)."""
        if self.trace_obj is not None:
            self.points.append(_position(data, self.trace_obj))

    def camera(self, data, fallback):
        """The camera to view ``data`` from: following ``track``, else ``fallback`` (the spec's)."""
        import mujoco

        v = self.view
        if self.track_obj is None and not v.free_camera:
            return fallback
        cam = mujoco.MjvCamera()
        cam.type = mujoco.mjtCamera.mjCAMERA_FREE
        at = np.array(v.lookat, float)
        if self.track_obj is not None:
            p = _position(data, self.track_obj)
            for k, axis in enumerate("xyz"):
                if axis in v.track_axes:
                    at[k] = p[k]
        cam.lookat[:] = at
        cam.distance, cam.azimuth, cam.elevation = v.distance, v.azimuth, v.elevation
        return cam

    def dress(self, scene) -> int:
        """Add the markers and the trace to ``scene``; returns how many geoms were added."""
        import mujoco

        added = 0

        def new():
            nonlocal added
            if scene.ngeom >= scene.maxgeom:
                return None
            g = scene.geoms[scene.ngeom]
            scene.ngeom += 1
            added += 1
            return g

        eye = np.eye(3).ravel()
        for m in self.view.markers:
            g = new()
            if g is None:
                break
            mujoco.mjv_initGeom(g, getattr(mujoco.mjtGeom, self.SHAPES[m.shape]), np.asarray(m.size, float),
                                np.asarray(m.pos, float), eye, np.asarray(m.rgba, np.float32))
        pts = self.points
        if len(pts) >= 2:
            every = max(1, -(-(len(pts) - 1) // TRACE_SEGMENTS))
            idx = list(range(0, len(pts), every))
            if idx[-1] != len(pts) - 1:
                idx.append(len(pts) - 1)
            rgba = np.asarray(self.view.trace_rgba, np.float32)
            for a, b in zip(idx[:-1], idx[1:]):
                if np.allclose(pts[a], pts[b]):
                    continue
                g = new()
                if g is None:
                    break
                mujoco.mjv_initGeom(g, mujoco.mjtGeom.mjGEOM_CAPSULE, np.zeros(3), np.zeros(3), eye, rgba)
                mujoco.mjv_connector(g, mujoco.mjtGeom.mjGEOM_CAPSULE, self.view.trace_width, pts[a], pts[b])
        return added


def render_frames(task, theta: np.ndarray, *, width: int = DEFAULT_SIZE[0], height: int = DEFAULT_SIZE[1],
                  fps: float = 25.0, slowmo: float = 1.0, hold: float = 0.4,
                  caption: tuple[str, str] | None = None, view=None, at: float | None = None) -> list[np.ndarray]:
    """RGB frames ``(H,W,3) uint8`` of the noiseless rollout of ``theta`` (``slowmo`` > 1 slows it),
    dressed by ``view`` (default: the task's :meth:`~pi2_dist.core.task.Task.render_view`) and, with
    ``caption`` (two lines), captioned with them and the time. With ``at`` (seconds), the one frame
    of that moment (the end when ``at`` is past it)."""
    import copy

    import mujoco

    spec = task.render_spec(theta)
    if spec is None:
        raise ValueError(f"task {task.name} has no MuJoCo scene (its render_spec gives none)")
    model, state0, ctrl, camera = spec
    model = copy.deepcopy(model)  # the simulator's own model stays untouched
    model.vis.global_.offwidth = max(model.vis.global_.offwidth, width)
    model.vis.global_.offheight = max(model.vis.global_.offheight, height)
    dressing = SceneDressing(model, task.render_view() if view is None else view)
    data = mujoco.MjData(model)
    mujoco.mj_setState(model, data, np.asarray(state0, float), mujoco.mjtState.mjSTATE_FULLPHYSICS)
    mujoco.mj_forward(model, data)
    h = model.opt.timestep
    step = max(1, int(round(1.0 / (fps * slowmo * h))))
    frames = []

    def shoot(r, t: int) -> np.ndarray:
        r.update_scene(data, camera=dressing.camera(data, camera))
        dressing.dress(r.scene)
        img = r.render().copy()
        return img if caption is None else draw_caption(img, caption, t * h)

    only = None if at is None else min(len(ctrl), max(0, int(round(at / h))))
    with mujoco.Renderer(model, height=height, width=width) as r:
        dressing.record(data)
        for t in range(len(ctrl)):
            if t == only:
                return [shoot(r, t)]
            if only is None and t % step == 0:
                frames.append(shoot(r, t))
            data.ctrl[:] = ctrl[t]
            mujoco.mj_step(model, data)
            dressing.record(data)
        last = shoot(r, len(ctrl))
    if only is not None:
        return [last]
    frames += [last] * max(1, int(round(hold * fps)))
    return frames


def side_by_side(left: list[np.ndarray], right: list[np.ndarray]) -> list[np.ndarray]:
    """Frames of two clips next to each other (the shorter one holds its last frame)."""
    n = max(len(left), len(right))
    pad = (lambda c: c + [c[-1]] * (n - len(c)))
    return [np.concatenate([a, b], axis=1) for a, b in zip(pad(left), pad(right))]


def write_video(frames: list[np.ndarray], out: Path, fps: float) -> None:
    suffix = out.suffix.lower()
    try:
        import imageio.v2 as imageio
    except ImportError:
        fail("writing videos needs imageio: pip install -e '.[render]'")
    out.parent.mkdir(parents=True, exist_ok=True)
    if suffix == ".gif":
        # runs of equal frames (the hold at the end) become one frame shown longer; Pillow's
        # palette quantization then keeps a few seconds at 640×480 at a few hundred KB
        kept, durations = [], []
        for f in frames:
            if kept and np.array_equal(f, kept[-1]):
                durations[-1] += 1000.0 / fps
            else:
                kept.append(f)
                durations.append(1000.0 / fps)
        imageio.mimsave(out, kept, duration=durations, loop=0)
    elif suffix == ".png":
        from PIL import Image

        Image.fromarray(frames[0]).save(out, optimize=True)
    elif suffix == ".mp4":
        try:
            imageio.mimsave(out, frames, fps=fps, format="FFMPEG", codec="libx264", quality=6,
                            macro_block_size=8)
        except (ImportError, ValueError, RuntimeError) as e:
            fail(f"writing MP4 needs imageio-ffmpeg (pip install -e '.[render]'): {e}")
    else:
        fail(f"--out must end in .gif, .mp4 or .png, got {out.name!r}")


def _label(run_dir: Path, update: int | None) -> str:
    if update == 0:
        return "update 0 (start)"
    if update is not None:
        return f"update {update}"
    total = run_updates(run_dir)
    return f"update {total} (learned)" if total is not None else "learned"


def render(
    run_dir: Path = typer.Argument(..., help="run directory (theta.npy, curve.csv, config.toml/run.json)"),
    out: Path = typer.Option(..., "--out", help="video file: .gif or .mp4; .png: one frame (see --at)"),
    update: Optional[int] = typer.Option(None, "--update", help="render θ of update N (0: θ₀) instead of the final θ"),
    task: Optional[str] = typer.Option(None, "--task", help="task name (default: from the run directory)"),
    compare: bool = typer.Option(False, "--compare", help="the start (θ₀) on the left, the rendered θ on the right: twice as wide"),
    size: str = typer.Option(f"{DEFAULT_SIZE[0]}x{DEFAULT_SIZE[1]}", "--size", metavar="WxH", help="frame size in pixels (of each side with --compare)"),
    width: Optional[int] = typer.Option(None, "--width", help="frame width in pixels (replaces the W of --size)"),
    height: Optional[int] = typer.Option(None, "--height", help="frame height in pixels (replaces the H of --size)"),
    fps: float = typer.Option(25.0, "--fps", help="frames per second of the video"),
    slowmo: float = typer.Option(1.0, "--slowmo", help="slow motion factor (2: half speed)"),
    caption: bool = typer.Option(True, "--caption/--no-caption", help="task, update, cost and time on each frame"),
    at: Optional[float] = typer.Option(None, "--at", help="with a .png --out: the moment of the frame, s (default the end)"),
) -> None:
    """Render the noiseless rollout of a run's θ offscreen to a GIF or MP4, with the task's markers and a caption."""
    if not run_dir.is_dir():
        fail(f"{run_dir}: not a directory")
    if out.suffix.lower() not in (".gif", ".mp4", ".png"):
        fail(f"--out must end in .gif, .mp4 or .png, got {out.name!r}")
    if at is not None and not at >= 0:
        fail(f"--at must be >= 0 seconds, got {at}")
    if out.suffix.lower() == ".png" and at is None:
        at = float("inf")
    if update is not None and update < 0:
        fail(f"--update must be >= 0, got {update}")
    w, h = parse_size(size)
    w, h = width if width is not None else w, height if height is not None else h
    if not (16 <= w <= 1920 and 16 <= h <= 1080) or not fps > 0 or not slowmo > 0:
        fail("need 16 <= width <= 1920, 16 <= height <= 1080, fps > 0 and slowmo > 0")
    name = task or run_task(run_dir)
    if name is None:
        fail(f"{run_dir}: the run directory does not name its task; pass --task")
    t = task_or_fail(name)
    if t.render_spec(t.initial_theta()) is None:
        fail(f"task {name} cannot be rendered (it has no MuJoCo scene: its render_spec gives none)")
    theta = run_theta(run_dir, t, update)
    clips = [(theta, _label(run_dir, update))]
    if compare:
        clips.insert(0, (t.initial_theta(), "update 0 (start)"))
    try:
        rendered = []
        for th, label in clips:
            lines = caption_lines(t, label, *rollout_summary(t, th)) if caption else None
            rendered.append(render_frames(t, th, width=w, height=h, fps=fps, slowmo=slowmo, caption=lines,
                                          at=at if out.suffix.lower() == ".png" else None))
    except Exception as e:  # noqa: BLE001 - GL set-up errors are the user's to fix; say which
        if re.search(r"gl|osmesa|egl|display|context", str(e), re.I):
            fail(f"offscreen rendering failed ({e}); install libosmesa6 (apt-get install libosmesa6) "
                 f"and run with MUJOCO_GL=osmesa, or MUJOCO_GL=egl with a GPU driver")
        raise
    frames = side_by_side(*rendered) if compare else rendered[0]
    write_video(frames, out, fps)
    typer.echo(f"wrote {out} ({len(frames)} frame{'s' if len(frames) != 1 else ''} of {frames[0].shape[1]}x{frames[0].shape[0]}, "
               f"{out.stat().st_size / 1024:.0f} KB)")


def register(app: typer.Typer) -> None:
    app.command("render")(render)
