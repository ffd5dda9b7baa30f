"""One constructor for every suite's environment: Meta-World for the built-in suites, LIBERO for its own."""

from __future__ import annotations

from robomutual.envs.tasks import LIBERO_SUITES


def make_env(suite: str, task: str, image_size: int, max_steps: int | None = None):
    """A gymnasium env whose observations hold ``agentview``, ``wrist`` and ``state``, and whose info holds
    ``is_success``; ``reset(options={"init_state": i})`` picks LIBERO's i-th fixed initial state."""
    if suite in LIBERO_SUITES:
        from robomutual.envs.libero_env import LiberoEnv

        return LiberoEnv(suite, task, image_size=image_size, max_steps=max_steps)
    from robomutual.envs.metaworld_env import MetaWorldTaskEnv

    return MetaWorldTaskEnv(task, suite=suite, image_size=image_size, max_steps=max_steps)
