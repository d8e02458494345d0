"""fgbench: benchmark suite and baseline zoo for runtime failure detection of robot manipulation policies."""

import os

__version__ = "0.1.0"

# MuJoCo picks its GL back-end when it is first imported, so this must run before any robosuite
# import. EGL (Mesa's software driver on a machine without GPU) works headless; a user can still
# choose osmesa or glfw by setting MUJOCO_GL themselves.
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])
