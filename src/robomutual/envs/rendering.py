"""Fast off-screen MuJoCo rendering on a CPU.

MuJoCo's default quality (4x multisampling, shadows, reflections) renders about 6 frames/s on llvmpipe;
with multisampling, shadows and reflections off the same camera renders at roughly 100 frames/s.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # before mujoco is imported anywhere

import mujoco
import numpy as np

from robomutual.errors import InputError

GL_BACKENDS = ("egl", "osmesa", "glfw")
GL_HELP = (
    "MuJoCo could not create an off-screen OpenGL context with MUJOCO_GL={backend!r} ({error}). "
    "Install the system libraries (Debian/Ubuntu: apt-get install libegl1 libegl-mesa0 libgl1-mesa-dri for egl, "
    "libosmesa6 for osmesa; `make system-deps` does both) or try the other backend: MUJOCO_GL=osmesa."
)
HIDDEN_SITE_GROUP = 5  # sites moved to this group are not drawn (MjvOption.sitegroup[5] is 0)


def check_image_size(size: int) -> int:
    if isinstance(size, bool) or not isinstance(size, int) or not 32 <= size <= 512:
        raise InputError(f"image_size={size!r} must be an integer between 32 and 512 pixels (64 to 128 is typical)")
    return size


class FastRenderer:
    """Renders named cameras of one model at a fixed square size, with the slow effects switched off."""

    def __init__(self, model: mujoco.MjModel, size: int) -> None:
        check_image_size(size)
        backend = os.environ.get("MUJOCO_GL", "")
        if backend not in GL_BACKENDS:
            raise InputError(f"MUJOCO_GL={backend!r} is not one of {GL_BACKENDS}; set MUJOCO_GL=egl (or osmesa)")
        model.vis.quality.offsamples = 0  # multisampling is most of llvmpipe's cost
        model.vis.global_.offwidth = max(model.vis.global_.offwidth, size)
        model.vis.global_.offheight = max(model.vis.global_.offheight, size)
        try:
            self._renderer = mujoco.Renderer(model, height=size, width=size)
        except Exception as exc:
            raise RuntimeError(GL_HELP.format(backend=backend, error=exc)) from exc
        self._option = mujoco.MjvOption()
        self._option.sitegroup[HIDDEN_SITE_GROUP] = 0
        self.size = size
        self._closed = False

    def render(self, data: mujoco.MjData, camera: str) -> np.ndarray:
        """(size, size, 3) uint8 image of ``camera`` as MuJoCo draws it (no flipping here)."""
        self._renderer.update_scene(data, camera=camera, scene_option=self._option)
        flags = self._renderer.scene.flags
        flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
        flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        flags[mujoco.mjtRndFlag.mjRND_SKYBOX] = 0
        return self._renderer.render().copy()

    def close(self) -> None:
        # Closing explicitly frees the GL context now; left to the garbage collector at interpreter exit,
        # EGL can print errors because the display is already gone.
        if not self._closed:
            self._renderer.close()
            self._closed = True

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:
            pass


MARKER_RGBA = (0.9, 0.1, 0.1, 1.0)


def hide_sites(model: mujoco.MjModel, keep: tuple[str, ...] | list[str]) -> None:
    """Move every site except those named in ``keep`` to the hidden group; paint the kept ones one colour.

    One colour for every visible marker, because Meta-World's models colour the same goal site differently
    per task (red in reach, blue in pick-place), which would tell the task apart without the prompt.
    """
    names = {model.site(i).name for i in range(model.nsite)}
    unknown = set(keep) - names
    if unknown:
        raise InputError(f"sites {sorted(unknown)} do not exist in this model; it has {sorted(names)}")
    for i in range(model.nsite):
        if model.site(i).name in keep:
            model.site_rgba[i] = MARKER_RGBA
        else:
            model.site_group[i] = HIDDEN_SITE_GROUP
