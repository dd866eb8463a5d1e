"""Pick a working headless OpenGL backend for ``mujoco.Renderer`` (MUJOCO_GL).

MuJoCo reads MUJOCO_GL when it is first imported. :func:`select_gl_backend` runs before
that (``forcediff.sim`` calls it on import): if MUJOCO_GL is unset it probes EGL, then
OSMesa, each in a short subprocess that creates a tiny renderer, and exports the first that
works (child processes, e.g. collection workers, inherit it). If mujoco was imported
earlier without MUJOCO_GL, its GL-context module is reloaded with the chosen backend.

Debian packages: EGL needs libegl1 libegl-mesa0 libgl1-mesa-dri libgbm1; OSMesa needs
libosmesa6.
"""

from __future__ import annotations

import functools
import importlib
import os
import subprocess
import sys

BACKENDS: tuple[str, ...] = ("egl", "osmesa")
_PROBE = (
    "import mujoco\n"
    "m = mujoco.MjModel.from_xml_string('<mujoco><worldbody><geom size=\".1\"/></worldbody></mujoco>')\n"
    "r = mujoco.Renderer(m, 8, 8)\n"
    "r.update_scene(mujoco.MjData(m)); r.render(); r.close()\n"
)
HELP = ("no working offscreen OpenGL backend for MuJoCo: tried MUJOCO_GL={tried}. "
        "Install the Mesa packages (Debian: apt-get install -y libegl1 libegl-mesa0 "
        "libgl1-mesa-dri libgbm1 libosmesa6) or set MUJOCO_GL to a backend that works; "
        "construct CabinetEnv(camera=False) to run without rendering.")


class RenderBackendError(RuntimeError):
    """No OpenGL backend could create an offscreen context."""


PROBE_TIMEOUT_S: float = 180.0
"""Seconds one probe may take: importing mujoco and opening a context takes ~1 s on a quiet
machine but can take minutes on a heavily loaded one (a low-priority job beside training)."""


def probe(backend: str, timeout: float = PROBE_TIMEOUT_S) -> bool:
    """Whether ``backend`` can render offscreen (checked in a subprocess)."""
    env = dict(os.environ, MUJOCO_GL=backend)
    if backend == "egl":
        env.setdefault("PYOPENGL_PLATFORM", "egl")
    elif backend == "osmesa":
        env["PYOPENGL_PLATFORM"] = "osmesa"
    try:
        r = subprocess.run([sys.executable, "-c", _PROBE], env=env, capture_output=True,
                           timeout=timeout)
    except (OSError, subprocess.TimeoutExpired):
        return False
    return r.returncode == 0


def select_gl_backend() -> str | None:
    """Set MUJOCO_GL (if unset) to the first working backend; return the backend in use.

    Returns None (and sets nothing) when no backend works; rendering then raises
    :class:`RenderBackendError` with installation advice.
    """
    current = os.environ.get("MUJOCO_GL", "").strip().lower()
    if current:
        return current
    for b in BACKENDS:
        if probe(b):
            os.environ["MUJOCO_GL"] = b
            if b == "osmesa":
                os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
            if "mujoco" in sys.modules:  # imported before us: rebind its GL context class
                from mujoco.rendering.classic import gl_context

                importlib.reload(gl_context)
            return b
    return None


@functools.cache
def load_llvm_users_first() -> bool:
    """Load triton's native library (when installed) before this process's first GL context.

    Mesa's software rasteriser (llvmpipe, behind both EGL and OSMesa here) and triton's
    ``libtriton`` each carry their own LLVM; loaded in the order Mesa, then triton, the process
    dies of a segmentation fault — and triton gets imported late by anything that imports
    ``torch._dynamo`` (``torch.compile``, ``torch.profiler``). In the other order both work.
    Costs ≈ 0.2 s once per process (the answer is kept); returns whether the library is loaded."""
    import importlib.util

    try:
        if importlib.util.find_spec("triton") is None:
            return False
        importlib.import_module("triton._C.libtriton")
        return True
    except Exception:  # noqa: BLE001 - a broken triton install: nothing to protect
        return False


def make_renderer(model, height: int, width: int):
    """``mujoco.Renderer`` or a :class:`RenderBackendError` naming what to install (triton's
    LLVM loaded first: :func:`load_llvm_users_first`)."""
    import mujoco

    load_llvm_users_first()

    try:
        return mujoco.Renderer(model, height=height, width=width)
    except Exception as e:  # noqa: BLE001 - any GL failure gets the same advice
        tried = os.environ.get("MUJOCO_GL", "(unset)")
        raise RenderBackendError(HELP.format(tried=tried) + f" (error: {e})") from e
