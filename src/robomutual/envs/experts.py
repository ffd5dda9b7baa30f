"""Meta-World's scripted expert for every task, found by name."""

from __future__ import annotations

import warnings

import metaworld.policies as mw_policies

from robomutual.errors import InputError

# Policy classes whose names do not follow Sawyer<CamelCaseTask>V3Policy.
_EXCEPTIONS = {"peg-insert-side": "SawyerPegInsertionSideV3Policy"}


def expert_class_name(task: str) -> str:
    return _EXCEPTIONS.get(task, "Sawyer" + "".join(p.capitalize() for p in task.split("-")) + "V3Policy")


def make_expert(task: str) -> mw_policies.policy.Policy:
    """The scripted expert of ``task``; it reads the full 39-d Meta-World observation, goal included."""
    name = expert_class_name(task)
    cls = getattr(mw_policies, name, None)
    if cls is None:
        raise InputError(f"Meta-World has no scripted expert {name} for task {task!r}")
    # The experts' gains are tuned with actions clipped to [-1, 1]; Meta-World warns about it on every
    # construction, which buries the progress bar. The clip is deliberate (we clip too), so silence it.
    warnings.filterwarnings("ignore", message="Constant\\(s\\) may be too high", category=UserWarning)
    return cls()
