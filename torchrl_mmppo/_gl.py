"""Pick MuJoCo's off-screen GL backend before mujoco is imported (headless machines)."""
from __future__ import annotations

import contextlib
import ctypes.util
import os
import sys
import warnings


def default_headless_gl() -> None:
    """Set ``MUJOCO_GL=osmesa`` when there is no display, no choice was made, and OSMesa is installed.

    Without OSMesa the variable stays unset: MuJoCo and dm_control then run without a renderer
    (rendering raises a clear error and its tests skip) instead of failing at import. Calling this
    after mujoco was imported does nothing, since MuJoCo reads the variable once.

    Example:
        >>> default_headless_gl()  # harmless to call twice
        >>> default_headless_gl()
    """
    if "mujoco" in sys.modules or os.environ.get("DISPLAY") or "MUJOCO_GL" in os.environ:
        return
    if ctypes.util.find_library("OSMesa") is None:
        return
    os.environ["MUJOCO_GL"] = "osmesa"
    os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")


@contextlib.contextmanager
def quiet_glfw_probe():
    """Silence glfw's "DISPLAY environment variable is missing" warning inside the block.

    dm_control probes glfw first when ``MUJOCO_GL`` is unset (no OSMesa here); on a headless machine
    that probe warns although nothing of ours uses glfw. Wrap dm_control's first import in this.

    Example:
        >>> with quiet_glfw_probe():
        ...     pass
    """
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*DISPLAY environment variable is missing")
        warnings.filterwarnings("ignore", message=".*The GLFW library is not initialized")
        yield
