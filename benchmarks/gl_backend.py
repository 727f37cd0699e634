"""MUJOCO_GL for the benchmarks' OpenGL peers, chosen when this module is imported (before mujoco).

Headless EGL where libEGL exists. Where it does not (a bare GPU machine), asking for EGL makes
`import mujoco` itself fail, so rendering is switched off instead and the OpenGL peer reports
why (`unavailable`) while the rest of the benchmark runs. A MUJOCO_GL already set is kept.
"""

from __future__ import annotations

import ctypes.util
import os

if "MUJOCO_GL" not in os.environ:
    os.environ["MUJOCO_GL"] = "egl" if ctypes.util.find_library("EGL") else "disable"


def unavailable() -> str | None:
    """Why MuJoCo's OpenGL renderer cannot run here, or None."""
    if os.environ["MUJOCO_GL"].lower() in ("disable", "disabled", "off", "false", "0"):
        return f"MuJoCo rendering is off (MUJOCO_GL={os.environ['MUJOCO_GL']}; no libEGL found?)"
    return None
