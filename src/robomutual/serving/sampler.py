"""Action chunks for a batch of requests, each row with its own noise generator.

Everything goes through ``RoboMutualPolicy.sample_chunk``: a batch of one exactly (bit for bit) as
``Policy.select_action`` computes it in process for the same seed; a larger batch with one generator per row,
so each row's initial and DDPM step noise come from its own generator and a row's result does not depend on
which other requests shared its batch beyond float rounding in the batched matrix products (about 1e-6).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from robomutual.policy.modeling import RoboMutualPolicy


@torch.no_grad()
def sample_rows(model: RoboMutualPolicy, agents: Sequence[torch.Tensor], wrists: Sequence[torch.Tensor | None],
                states: Sequence[torch.Tensor], goals: Sequence[torch.Tensor], generators: Sequence[torch.Generator],
                sampler: str | None = None) -> torch.Tensor:
    """(B, chunk, action_dim) for B requests; each input is one request's (1, ...) tensor, images uint8 (1, H, W, 3).
    A single-view policy ignores the wrist images (a row may have None)."""
    if not len(agents) == len(wrists) == len(states) == len(goals) == len(generators) >= 1:
        raise ValueError(f"one agent/wrist/state/goal/generator per row, got {len(agents)}/{len(wrists)}/"
                         f"{len(states)}/{len(goals)}/{len(generators)}")
    two_views = model.cfg.wrist_view
    if not two_views:
        wrists = [None] * len(agents)
    elif any(w is None for w in wrists):
        raise ValueError("this policy reads two views: every row needs a wrist image")
    if len(agents) == 1:
        return model.sample_chunk(agents[0], wrists[0], states[0], goals[0], sampler=sampler, generator=generators[0])
    if len({tuple(a.shape) for a in agents}) > 1 or (two_views and len({tuple(w.shape) for w in wrists}) > 1):
        # cameras of different sizes cannot share one batch before the policy resizes them: row by row
        return torch.cat([model.sample_chunk(a, w, s, g, sampler=sampler, generator=gen)
                          for a, w, s, g, gen in zip(agents, wrists, states, goals, generators, strict=True)])
    return model.sample_chunk(torch.cat(list(agents)), torch.cat(list(wrists)) if two_views else None,
                              torch.cat(list(states)),
                              torch.cat(list(goals)), sampler=sampler, generator=list(generators))
