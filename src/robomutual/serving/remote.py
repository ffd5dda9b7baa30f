"""``RemotePolicy``: ``Policy``'s acting interface (reset, select_action) over a ``PolicyClient``.

    policy = RemotePolicy(PolicyClient("ws://127.0.0.1:8000"), execution="ensemble")
    policy.reset()                                       # every episode, as with Policy
    action = policy.select_action(obs, TextPrompt("open the drawer"))

The server returns whole chunks; the chunk execution (receding or temporal ensembling) runs here with the same
``ChunkExecutor`` arithmetic as in process. With ``seed`` equal to the in-process ``Policy``'s seed, a server
that runs this client's requests at batch one returns exactly the chunks ``Policy`` would sample, so the actions
are equal bit for bit.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from robomutual.policy.execution import ChunkExecutor
from robomutual.serving.client import PolicyClient


class RemotePolicy:
    def __init__(self, client: PolicyClient, execution: str = "ensemble", ensemble_decay: float = 0.25,
                 seed: int = 0) -> None:
        self.client, self.seed = client, seed
        self.executor = ChunkExecutor(execution, ensemble_decay)
        self.reset()

    def reset(self) -> None:
        """Call at the start of every episode: the server re-seeds with ``seed``, the executor forgets its chunks."""
        self.executor.reset()
        self.client.reset(self.seed)

    def select_action(self, observation: dict[str, np.ndarray], prompt: Any) -> np.ndarray:
        """One action for this step; ``prompt`` as ``PolicyClient.infer`` takes it."""
        return self.executor.step(lambda: torch.from_numpy(self.client.infer(observation, prompt)["actions"]))

    @property
    def will_predict(self) -> bool:
        """Whether the next ``select_action`` sends its observation (see ``ChunkExecutor.will_predict``)."""
        return self.executor.will_predict

    def close(self) -> None:
        self.client.close()
