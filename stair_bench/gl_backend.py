"""The GL backend MuJoCo will use, settled before anything imports mujoco.

MuJoCo picks its backend from MUJOCO_GL when it is first imported. Where there is no
display, EGL is the default, so offscreen rendering works on headless machines without
set-up. A value MuJoCo does not know would stop `import mujoco` itself, and with it every
command, state-only ones included: such a value turns rendering off for this process
instead, and the first renderer names the variable and the fix (`rendering.CameraRig`).
"""

from __future__ import annotations

import os

#: Values of MUJOCO_GL that MuJoCo's Python bindings accept on import.
KNOWN = ("egl", "osmesa", "glx", "glfw", "wgl", "cgl", "enable", "enabled", "on", "true", "1", "")
OFF = ("disable", "disabled", "off", "false", "0")

if not os.environ.get("DISPLAY") and not os.environ.get("WAYLAND_DISPLAY") and not os.environ.get("MUJOCO_GL"):
    os.environ["MUJOCO_GL"] = "egl"  # unset or empty (MuJoCo's empty means GLFW, which needs a display)

#: The MUJOCO_GL this process was given, where MuJoCo would have refused it (else None).
BAD: str | None = None
if os.environ.get("MUJOCO_GL", "").lower().strip() not in KNOWN + OFF:
    BAD = os.environ["MUJOCO_GL"]
    os.environ["MUJOCO_GL"] = "disable"
