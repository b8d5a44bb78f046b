"""Offscreen rendering of MuJoCo rollouts to frames and MP4 (an impure edge, like ``vicjax.run``).

MuJoCo picks its OpenGL platform from ``MUJOCO_GL`` when ``mujoco`` is first imported, so
``select_gl_backend()`` must run before anything imports ``mujoco`` (``vicjax-render`` calls
it first thing). It probes each candidate in a child process: ``egl`` (a GPU, or Mesa's
software EGL), then ``osmesa`` (Debian: ``apt install libosmesa6``; PyPI: ``PyOpenGL``), and
sets the first that creates a context. If none works it raises ``RenderError`` saying what
to install, rather than letting MuJoCo crash.

MP4 encoding uses ``mediapy`` with an ``ffmpeg`` binary: the one on ``PATH``, else the one
shipped by the ``imageio-ffmpeg`` wheel.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

GL_CANDIDATES = ("egl", "osmesa")

_PROBE = (
    "import mujoco\n"
    "m = mujoco.MjModel.from_xml_string('<mujoco><worldbody><geom type=\"sphere\" size=\"0.1\"/></worldbody></mujoco>')\n"
    "d = mujoco.MjData(m)\n"
    "r = mujoco.Renderer(m, 16, 16)\n"
    "mujoco.mj_forward(m, d)\n"
    "r.update_scene(d)\n"
    "r.render()\n"
)


class RenderError(RuntimeError):
    """No OpenGL backend could render, or the video could not be encoded."""


def probe_gl_backend(name: str, timeout: float = 60.0) -> tuple[bool, str]:
    """Try to render one small frame with ``MUJOCO_GL=name`` in a child process.

    Returns:
      ``(ok, message)``: the last line of the child's error output when it failed.
    """
    env = {**os.environ, "MUJOCO_GL": name, "PYOPENGL_PLATFORM": name}
    try:
        p = subprocess.run([sys.executable, "-c", _PROBE], env=env, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return False, f"timed out after {timeout:.0f} s"
    if p.returncode == 0:
        return True, "ok"
    lines = [line for line in p.stderr.strip().splitlines() if line.strip()]
    return False, lines[-1] if lines else f"exit status {p.returncode}"


def select_gl_backend(candidates: Sequence[str] = GL_CANDIDATES) -> str:
    """Choose a working MuJoCo OpenGL backend and set ``MUJOCO_GL`` (and ``PYOPENGL_PLATFORM``).

    A ``MUJOCO_GL`` already set by the user is the only candidate. Call before ``mujoco``
    is imported.

    Returns:
      The backend's name.

    Raises:
      RenderError: none works; the message lists each backend's failure and what to install.
    """
    user = os.environ.get("MUJOCO_GL")
    names = (user,) if user else tuple(candidates)
    failures = []
    for name in names:
        ok, msg = probe_gl_backend(name)
        if ok:
            if "mujoco" in sys.modules and os.environ.get("MUJOCO_GL") != name:
                raise RenderError(
                    f"mujoco was imported before an OpenGL backend was chosen; set MUJOCO_GL={name} before "
                    "importing mujoco (or call vicjax.render.select_gl_backend() first)"
                )
            os.environ["MUJOCO_GL"] = name
            os.environ.setdefault("PYOPENGL_PLATFORM", name)
            return name
        failures.append(f"MUJOCO_GL={name}: {msg}")
    raise RenderError(
        "no OpenGL backend can render offscreen here (" + "; ".join(failures) + "). "
        "With a GPU, install its EGL driver (MUJOCO_GL=egl); without one, install Mesa: "
        "`apt install libegl-mesa0` (software EGL) or `apt install libosmesa6` plus `pip install PyOpenGL` "
        "(MUJOCO_GL=osmesa). Training and evaluation do not need rendering."
    )


def render_frames(model, qpos: np.ndarray, *, width: int = 480, height: int = 360, camera: int | str = -1,
                  qvel: np.ndarray | None = None) -> np.ndarray:
    """Render one frame per row of ``qpos`` with ``mujoco.Renderer``.

    Args:
      model: a ``mujoco.MjModel``.
      qpos: ``[F, nq]`` joint positions, one per frame.
      width, height: frame size in pixels (at most the model's offscreen buffer,
        ``<visual><global offwidth offheight>``).
      camera: camera id or name; ``-1`` the free camera.
      qvel: optional ``[F, nv]`` velocities.

    Returns:
      ``[F, height, width, 3]`` uint8 frames.

    Raises:
      RenderError: the OpenGL context could not be created.
    """
    import mujoco

    qpos = np.asarray(qpos, dtype=np.float64)
    if qpos.ndim != 2 or qpos.shape[1] != model.nq:
        raise ValueError(f"qpos: expected shape [F, {model.nq}], got {list(qpos.shape)}")
    try:
        renderer = mujoco.Renderer(model, height=height, width=width)
    except Exception as e:  # mujoco raises FatalError / AttributeError without a GL platform
        raise RenderError(
            f"could not create an OpenGL context with MUJOCO_GL={os.environ.get('MUJOCO_GL', '<unset>')} ({e}); "
            "call vicjax.render.select_gl_backend() before importing mujoco"
        ) from e
    data = mujoco.MjData(model)
    frames = np.empty((len(qpos), height, width, 3), np.uint8)
    try:
        for i, q in enumerate(qpos):
            data.qpos[:] = q
            if qvel is not None:
                data.qvel[:] = qvel[i]
            mujoco.mj_forward(model, data)
            renderer.update_scene(data, camera=camera)
            frames[i] = renderer.render()
    finally:
        renderer.close()
    return frames


def ffmpeg_path() -> str:
    """The ``ffmpeg`` binary mediapy will use: ``PATH``'s, else ``imageio-ffmpeg``'s.

    Raises:
      RenderError: neither exists.
    """
    exe = shutil.which("ffmpeg")
    if exe:
        return exe
    try:
        import imageio_ffmpeg

        return imageio_ffmpeg.get_ffmpeg_exe()
    except Exception as e:
        raise RenderError("no ffmpeg to encode MP4: `pip install imageio-ffmpeg` or install ffmpeg") from e


def write_mp4(frames: np.ndarray, path: str | os.PathLike, fps: float) -> Path:
    """Encode ``frames [F, H, W, 3]`` uint8 to an H.264 MP4 at ``fps`` frames per second."""
    import mediapy

    mediapy.set_ffmpeg(ffmpeg_path())
    path = Path(path)
    mediapy.write_video(path, np.asarray(frames), fps=fps)
    return path


__all__ = ["RenderError", "ffmpeg_path", "probe_gl_backend", "render_frames", "select_gl_backend", "write_mp4"]
