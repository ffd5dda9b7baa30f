"""What the server needs from an engine, and what an engine gives back (no torch: stub servers start fast).

``Engine`` is the interface ``PolicyServer`` drives (``engine.PolicyEngine`` serves a checkpoint,
``stubs.StubEngine`` stands in for one); ``Result`` is one request's reply; ``observation_spec`` the metadata's
description of what a request carries.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from robomutual.serving.protocol import OBS_IMAGE, OBS_STATE, OBS_WRIST

if TYPE_CHECKING:
    from robomutual.serving.batcher import Job


@dataclass(frozen=True)
class Result:
    actions: np.ndarray  # float32 (chunk, action_dim)
    prompt_cached: bool = False


class Engine(Protocol):
    state_dim: int
    wrist_view: bool  # False: a single-view policy, whose requests may leave out the wrist image

    def load(self) -> None:
        """Load and run once (called on the worker thread before the first request)."""

    def metadata(self) -> dict[str, Any]: ...

    def new_session(self) -> Any: ...

    def run_batch(self, jobs: Sequence[Job]) -> list[Result | Exception]:
        """One ``Result`` or ``Exception`` per job, in order: a bad row fails only its own request."""


def observation_spec(image_size: int | None, state_dim: int, wrist_view: bool = True) -> dict[str, Any]:
    # any camera size is accepted (None): the server resizes to the policy's square input
    size = None if image_size is None else [image_size, image_size, 3]
    camera = {"dtype": "uint8", "shape": [None, None, 3], "policy_size": size}
    # a single-view policy reads the agent view alone: its metadata lists no wrist camera
    cameras = {OBS_IMAGE: camera, OBS_WRIST: dict(camera)} if wrist_view else {OBS_IMAGE: camera}
    return {"cameras": cameras,
            "state": {"key": OBS_STATE, "dtype": "float32", "shape": [state_dim]}}
