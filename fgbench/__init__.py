"""fgbench: benchmark suite and baseline zoo for runtime failure detection of robot manipulation policies."""

import os

__version__ = "0.1.0"

# MuJoCo picks its GL back-end when it is first imported, so this must run before any robosuite
# import. EGL (Mesa's software driver on a machine without GPU) works headless; a user can still
# choose osmesa or glfw by setting MUJOCO_GL themselves.
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])

# torch's OpenMP threads sleep while they wait for work instead of spinning: spinning threads of
# two processes sharing the cores keep each other off them (a training 7x slower instead of 1.4x;
# docs/experiments.md). Set before torch loads its OpenMP runtime; a user's own setting is kept.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

# torch's optimisers import torch._dynamo, which loads triton's libtriton.so when triton is
# installed (the CUDA torch wheel pins it). Its bundled LLVM segfaults in its static initialisers
# when Mesa's software renderer has already loaded libLLVM into the process (measured: render one
# MuJoCo frame, then create torch.optim.Adam). fgbench compiles no GPU kernels, so torch is told
# triton is absent; FGBENCH_ALLOW_TRITON=1 keeps it for a user who needs it (and renders elsewhere).
if os.environ.get("FGBENCH_ALLOW_TRITON") != "1":
    import sys

    sys.modules.setdefault("triton", None)  # `import triton` now raises ImportError: torch runs without it
