"""Off-screen pictures of the motion: episodes of an arm rendered to an animated GIF.

MuJoCo picks its OpenGL backend from ``MUJOCO_GL`` when ``mujoco`` is imported. Rendering here
never needs a display: :func:`available_backend` probes the headless backends (EGL, then OSMesa)
in a subprocess, and :func:`render_episodes` switches the already-imported ``mujoco`` to the one
that works. Without any backend, rendering is skipped with a single message per process.
"""

from __future__ import annotations

import importlib
import logging
import os
import subprocess
import sys
from collections.abc import Sequence
from functools import cache
from pathlib import Path

import mujoco
import numpy as np
from PIL import Image, ImageDraw

from mpc_clone.core.robot import Robot

HEADLESS_BACKENDS = ("egl", "osmesa")
_DISABLED = ("disable", "disabled", "off", "false", "0")
NO_BACKEND_MESSAGE = (
    "no off-screen OpenGL backend (EGL/OSMesa) available: skipping rendering; "
    "on Debian `apt-get install libegl1 libegl-mesa0` (EGL) or `apt-get install libosmesa6` (OSMesa) makes it work"
)
MARKER_RGBA = (0.0, 1.0, 0.0, 1.0)  # target: pure green sphere
MARKER_RADIUS = 0.03

_PROBE = """
import mujoco
m = mujoco.MjModel.from_xml_string('<mujoco><worldbody><geom size="0.1"/></worldbody></mujoco>')
d = mujoco.MjData(m)
mujoco.mj_forward(m, d)
with mujoco.Renderer(m, 8, 8) as r:
    r.update_scene(d)
    assert r.render().shape == (8, 8, 3)
"""

_warned = False
log = logging.getLogger(__name__)


def _probe(backend: str, timeout: float = 60.0) -> bool:
    """True when a fresh interpreter with ``MUJOCO_GL=backend`` can render a tiny scene."""
    env = dict(os.environ, MUJOCO_GL=backend)
    if backend in HEADLESS_BACKENDS:
        env.setdefault("PYOPENGL_PLATFORM", backend)
    try:
        proc = subprocess.run([sys.executable, "-c", _PROBE], env=env, capture_output=True, timeout=timeout)
    except (OSError, subprocess.TimeoutExpired):
        return False
    return proc.returncode == 0


@cache
def available_backend() -> str | None:
    """The OpenGL backend MuJoCo can render with off-screen, probed once per process.

    An already-set ``MUJOCO_GL`` is respected (only it is probed; a ``disable`` value means none).
    Otherwise ``egl`` then ``osmesa`` are tried (only the one named by ``PYOPENGL_PLATFORM`` if that
    is set). Each probe runs in a subprocess, because ``mujoco`` fixes its backend at import.

    Returns:
        The backend name (a ``MUJOCO_GL`` value) that renders, or ``None``.
    """
    chosen = os.environ.get("MUJOCO_GL", "").strip().lower()
    if chosen:
        return None if chosen in _DISABLED or not _probe(chosen) else chosen
    platform = os.environ.get("PYOPENGL_PLATFORM", "").strip().lower()
    candidates = (platform,) if platform in HEADLESS_BACKENDS else HEADLESS_BACKENDS
    return next((b for b in candidates if _probe(b)), None)


def _activate(backend: str) -> None:
    """Makes the imported ``mujoco`` create its GL contexts with ``backend``."""
    from mujoco.rendering.classic import gl_context

    module_name = f"mujoco.{backend}" if backend in HEADLESS_BACKENDS else "mujoco.glfw"
    current = getattr(gl_context, "GLContext", None)
    if current is not None and getattr(current, "__module__", "").startswith(module_name):
        return
    if backend in HEADLESS_BACKENDS:
        os.environ.setdefault("PYOPENGL_PLATFORM", backend)  # read by PyOpenGL at its first import
    os.environ.setdefault("MUJOCO_GL", backend)  # child processes pick the same backend
    gl_context.GLContext = importlib.import_module(module_name).GLContext
    mujoco.GLContext = gl_context.GLContext


def default_camera() -> mujoco.MjvCamera:
    """A fixed free camera looking at the arm from the front-side, slightly above."""
    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_FREE
    cam.lookat[:] = (0.0, 0.0, 0.4)
    cam.distance = 1.6
    cam.elevation = -20.0
    cam.azimuth = 135.0
    return cam


def _full_qpos(robot: Robot, qpos: np.ndarray) -> np.ndarray:
    """(T, nq) qpos; an array of arm joint angles (T, n) is placed into ``qpos0``."""
    qpos = np.atleast_2d(np.asarray(qpos, dtype=float))
    nq = robot.model.nq
    if qpos.shape[1] == nq:
        return qpos
    if qpos.shape[1] == len(robot.qpos_idx):
        full = np.tile(robot.model.qpos0, (len(qpos), 1))
        full[:, robot.qpos_idx] = qpos
        return full
    raise ValueError(f"qpos has {qpos.shape[1]} columns; expected nq={nq} or n={len(robot.qpos_idx)}")


def _add_marker(scene: mujoco.MjvScene, pos: np.ndarray) -> None:
    """Appends a green sphere at ``pos`` to an updated scene (ignored when the scene is full)."""
    if scene.ngeom >= scene.maxgeom:
        return
    mujoco.mjv_initGeom(
        scene.geoms[scene.ngeom],
        mujoco.mjtGeom.mjGEOM_SPHERE,
        np.full(3, MARKER_RADIUS),
        np.asarray(pos, dtype=float).reshape(3),
        np.eye(3).ravel(),
        np.asarray(MARKER_RGBA, dtype=np.float32),
    )
    scene.ngeom += 1


def render_frames(
    robot: Robot,
    episodes: Sequence[tuple[np.ndarray, np.ndarray]],
    width: int = 320,
    height: int = 240,
    camera: mujoco.MjvCamera | int | str | None = None,
    marker: bool = True,
    label: bool = True,
    shadows: bool = False,
) -> list[np.ndarray]:
    """RGB frames (height, width, 3) uint8 of the episodes, one after another.

    The GL backend must already work in this process (see :func:`render_episodes`).

    Args:
        robot: the arm whose model is drawn.
        episodes: ``(qpos, target)`` pairs: qpos (T, nq) per control step (or (T, n) arm joint
            angles), target (3,) Cartesian point drawn as a green sphere.
        width: image width in pixels.
        height: image height in pixels.
        camera: an ``MjvCamera``, a model camera id or name; :func:`default_camera` when ``None``.
        marker: draw the target sphere.
        label: write ``episode i/N`` in the top-left corner.
        shadows: cast shadows (about 10x slower with a software renderer such as llvmpipe).

    Returns:
        One array per control step of every episode.
    """
    model = robot.model
    model.vis.global_.offwidth = max(model.vis.global_.offwidth, width)
    model.vis.global_.offheight = max(model.vis.global_.offheight, height)
    data = mujoco.MjData(model)
    cam = default_camera() if camera is None else camera
    frames: list[np.ndarray] = []
    with mujoco.Renderer(model, height, width) as renderer:
        for k, (qpos, target) in enumerate(episodes):
            for q in _full_qpos(robot, qpos):
                data.qpos[:] = q
                mujoco.mj_forward(model, data)
                renderer.update_scene(data, camera=cam)
                renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = shadows
                if marker:
                    _add_marker(renderer.scene, target)
                frame = renderer.render()
                if label:
                    image = Image.fromarray(frame)
                    ImageDraw.Draw(image).text((4, 4), f"episode {k + 1}/{len(episodes)}", fill=(255, 255, 255))
                    frame = np.asarray(image)
                frames.append(frame)
    return frames


def _write(frames: list[np.ndarray], path: Path, fps: float) -> Path:
    """Writes ``.mp4`` when imageio-ffmpeg is installed and asked for; a ``.gif`` otherwise."""
    if path.suffix.lower() == ".mp4":
        try:
            import imageio_ffmpeg  # optional, never required
        except ImportError:
            path = path.with_suffix(".gif")
            log.warning("imageio-ffmpeg is not installed: writing %s instead of an mp4", path)
        else:
            h, w = frames[0].shape[:2]
            writer = imageio_ffmpeg.write_frames(str(path), (w, h), fps=fps, macro_block_size=1)
            writer.send(None)
            for frame in frames:
                writer.send(np.ascontiguousarray(frame))
            writer.close()
            return path
    images = [Image.fromarray(f) for f in frames]
    duration = max(int(round(1000.0 / fps)), 10)
    images[0].save(path, save_all=True, append_images=images[1:], duration=duration, loop=0)
    return path


def _warn_once(message: str) -> None:
    """Log ``message`` (a warning: stderr unless the application configures logging) unless a
    rendering message was already logged by this process."""
    global _warned
    if not _warned:
        _warned = True
        log.warning(message)


def render_episodes(
    robot: Robot,
    episodes: Sequence[tuple[np.ndarray, np.ndarray]],
    path: str | Path,
    fps: float = 20,
    width: int = 320,
    height: int = 240,
    camera: mujoco.MjvCamera | int | str | None = None,
    shadows: bool = False,
) -> Path | None:
    """Renders episodes off-screen, one after another, to an animated GIF.

    Args:
        robot: the arm (``mpc_clone.core.robot.Robot``).
        episodes: ``(qpos, target)`` pairs: qpos (T, nq) full qpos per control step (or (T, n) arm
            joint angles), target (3,) Cartesian point, drawn as a green sphere.
        path: output file; ``.gif`` (``.mp4`` only when imageio-ffmpeg is installed, else a ``.gif``
            next to it). Parent directories are created.
        fps: frames per second of the animation (one frame per control step).
        width: image width in pixels.
        height: image height in pixels.
        camera: an ``MjvCamera``, a model camera id or name; :func:`default_camera` when ``None``.
        shadows: cast shadows (about 10x slower with a software renderer such as llvmpipe).

    Returns:
        The written file, or ``None`` when no off-screen OpenGL backend exists or GL set-up fails
        (one message per process says so), or when there is nothing to render.
    """
    backend = available_backend()
    if backend is None:
        _warn_once(NO_BACKEND_MESSAGE)
        return None
    try:
        _activate(backend)
        frames = render_frames(robot, episodes, width=width, height=height, camera=camera, shadows=shadows)
    except (ImportError, RuntimeError, mujoco.FatalError) as exc:  # GL set-up failed in this process
        _warn_once(f"off-screen rendering with MUJOCO_GL={backend} failed in this process ({exc}): skipping rendering")
        return None
    if not frames:
        return None
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return _write(frames, path, fps)
