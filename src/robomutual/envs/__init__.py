"""Simulated benchmarks: the built-in Meta-World suites, their scripted experts and demo generation.

Importing this package sets MUJOCO_GL=egl unless the variable is already set, because MuJoCo reads it
once, when it is first imported.
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
