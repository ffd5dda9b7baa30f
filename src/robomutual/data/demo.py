"""One demonstration, whatever file format it came from: the object every reader returns.

Arrays are read only when asked for (``frames`` reads just the frames asked for), so a whole suite can be
indexed without loading it. Images are (T, H, W, 3) uint8 in the orientation they are stored in: for
LIBERO's official files that is upside-down, exactly as robosuite renders them and as
``robomutual.envs.libero_env`` returns observations, so training and evaluation see the same pictures.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

CAMERAS = ("agent", "wrist")


@dataclass
class Demo:
    source: str  # the file (HDF5) or dataset root (LeRobot) it lives in
    name: str  # demo_i (HDF5) or episode_i (LeRobot)
    task: str
    instruction: str
    length: int
    cameras: tuple[str, ...]
    _arrays: Callable[[str], np.ndarray] = field(repr=False)
    _frames: Callable[[str, Sequence[int] | None], np.ndarray] = field(repr=False)
    seed: int | None = None
    # the instruction of the whole file / task, where a demo carries its own (our corpus's paraphrases)
    file_instruction: str = ""

    def __post_init__(self) -> None:
        self.file_instruction = self.file_instruction or self.instruction

    def actions(self) -> np.ndarray:
        """(T, action_dim) float32."""
        return self._arrays("actions")

    def robot_states(self) -> np.ndarray:
        """(T, state_dim) float32 proprioception (LIBERO: gripper qpos 2 + eef pos 3 + eef quat 4)."""
        return self._arrays("robot_states")

    def dones(self) -> np.ndarray:
        """(T,) bool, True at the episode's last step(s)."""
        return self._arrays("dones")

    def frames(self, camera: str = "agent", indices: Sequence[int] | None = None) -> np.ndarray:
        """(len(indices) or T, H, W, 3) uint8 frames of ``camera`` (agent | wrist), in increasing index order."""
        if camera not in self.cameras:
            raise KeyError(f"{self.source}:{self.name} has no {camera!r} camera (it has {self.cameras})")
        return self._frames(camera, indices)

    def endpoints(self, camera: str = "agent") -> tuple[np.ndarray, np.ndarray]:
        """The first and last frames of ``camera`` (a visual goal's pair; the others are not decoded)."""
        first, last = self.frames(camera, [0, self.length - 1])
        return first, last
