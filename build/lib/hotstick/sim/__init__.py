"""Simulation: MJCF built from `core`, the dm_control live-line task, the Gymnasium adapter, the renderer."""

import os
import sys

# Headless Linux (CI, servers): render off-screen through EGL unless the user chose a backend.
if sys.platform.startswith("linux") and not os.environ.get("DISPLAY"):
    os.environ.setdefault("MUJOCO_GL", "egl")
