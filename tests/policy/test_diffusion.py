"""DDIM sampling starts at the noisiest training step, where every sample starts."""

from __future__ import annotations

import numpy as np

from robomutual.policy.diffusion import make_scheduler


def test_ddim_starts_at_the_noisiest_step_and_decreases():
    scheduler = make_scheduler("ddim", 25, 0.1, 10.0)
    scheduler.set_timesteps(10)
    steps = scheduler.timesteps.tolist()
    assert len(steps) == 10
    assert steps[0] == 24  # T - 1: "leading" spacing would start at 20 and never see the noisiest steps
    assert np.all(np.diff(steps) < 0) and steps[-1] >= 0


def test_ddim_with_every_step_visits_all_training_steps():
    scheduler = make_scheduler("ddim", 25, 0.1, 10.0)
    scheduler.set_timesteps(25)
    assert scheduler.timesteps.tolist() == list(range(24, -1, -1))
