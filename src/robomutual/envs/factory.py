"""One constructor for every suite's environment: Meta-World for the built-in suites, LIBERO for its own."""

from __future__ import annotations

from robomutual.envs.tasks import LIBERO_SUITES


def make_env(suite: str, task: str, image_size: int, max_steps: int | None = None, state_dim: int | None = None):
    """A gymnasium env whose observations hold ``agentview``, ``wrist`` and ``state``, and whose info holds
    ``is_success``; ``reset(options={"init_state": i})`` picks LIBERO's i-th fixed initial state. ``state_dim``
    (the policy's) picks LIBERO's state layout (9: its files', 8: its LeRobot conversions'); None: the files'."""
    if suite in LIBERO_SUITES:
        from robomutual.envs.libero_env import LiberoEnv, layout_for_state_dim

        layout = "hdf5" if state_dim is None else layout_for_state_dim(state_dim)
        return LiberoEnv(suite, task, image_size=image_size, max_steps=max_steps, state_layout=layout)
    from robomutual.envs.metaworld_env import MetaWorldTaskEnv

    return MetaWorldTaskEnv(task, suite=suite, image_size=image_size, max_steps=max_steps)
