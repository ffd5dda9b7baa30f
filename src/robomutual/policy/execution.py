"""Turning predicted action chunks into one action per control step: receding horizon or temporal ensembling.

``"receding"``: predict a chunk when the queue is empty and play its actions in order (open loop).
``"ensemble"`` (ACT's temporal ensembling): predict a chunk every step; this step's action averages every chunk
that covers it, the oldest weighted most (weights exp(-decay i), i = 0 for the oldest).

One implementation for ``Policy.select_action`` (in process) and for the serving client's ``RemotePolicy``, so a
chunk that came over the network gives exactly the action the in-process policy gives.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable

import numpy as np
import torch

from robomutual.errors import InputError

EXECUTIONS = ("ensemble", "receding")


class ChunkExecutor:
    def __init__(self, execution: str = "ensemble", ensemble_decay: float = 0.25) -> None:
        if execution not in EXECUTIONS:
            raise InputError(f"execution={execution!r} must be 'ensemble' or 'receding'")
        self.execution, self.decay = execution, ensemble_decay
        self.reset()

    def reset(self) -> None:
        """Call at the start of every episode: forgets queued actions and past chunks."""
        self._history: deque[tuple[int, torch.Tensor]] = deque()
        self._queue: deque[np.ndarray] = deque()
        self._t = 0

    @property
    def will_predict(self) -> bool:
        """Whether the next ``step`` predicts a chunk, i.e. reads its observation (receding: once the queue is
        empty; ensembling: every step). A simulator may skip rendering the observations no step will read."""
        return self.execution != "receding" or not self._queue

    def step(self, predict: Callable[[], torch.Tensor]) -> np.ndarray:
        """This step's action; ``predict()`` returns a (chunk, action_dim) float32 tensor and runs only when needed."""
        if self.execution == "receding" and self._queue:
            self._t += 1
            return self._queue.popleft()
        chunk = predict()
        if self.execution == "receding":
            self._queue.extend(chunk.numpy())
            self._t += 1
            return self._queue.popleft()
        self._history.append((self._t, chunk))
        while self._history and self._history[0][0] + len(chunk) <= self._t:
            self._history.popleft()  # chunks that no longer cover this step
        preds = torch.stack([c[self._t - start] for start, c in self._history])  # oldest first
        weights = torch.exp(-self.decay * torch.arange(len(preds), dtype=torch.float32))
        self._t += 1
        return ((weights[:, None] * preds).sum(0) / weights.sum()).numpy()
