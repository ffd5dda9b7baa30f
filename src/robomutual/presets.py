"""Named presets for config dataclasses: a preset fills the fields the caller left unset, never the ones it set.

A dataclass decorated with :func:`records_explicit_fields` remembers which fields its caller passed (draccus,
grid files and ``from_dict`` pass only the fields they have), so ``__post_init__`` can apply a preset with
:func:`apply_preset` without overriding an explicit flag such as ``--policy.goal_dropout=0``.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping
from dataclasses import fields

from robomutual.errors import InputError


def records_explicit_fields(cls: type) -> type:
    """Wrap the dataclass ``__init__`` so that an instance knows which fields its caller set (``_explicit``)."""
    generated = cls.__init__
    names = [f.name for f in fields(cls)]

    @functools.wraps(generated)
    def __init__(self, *args, **kwargs) -> None:
        self._explicit = frozenset(names[:len(args)]) | frozenset(kwargs)
        generated(self, *args, **kwargs)

    cls.__init__ = __init__
    return cls


def explicit_fields(config: object) -> frozenset[str]:
    """The fields the caller of ``config``'s constructor set (empty for a class without the decorator)."""
    return getattr(config, "_explicit", frozenset())


def apply_preset(config: object, presets: Mapping[str, Mapping[str, object]], name: str, what: str) -> None:
    """Set ``presets[name]``'s fields on ``config`` where its caller did not set them; an unknown name is refused."""
    if name not in presets:
        raise InputError(f"{what}={name!r} is not one of {tuple(presets)}")
    explicit = explicit_fields(config)
    for key, value in presets[name].items():
        if key not in explicit:
            setattr(config, key, value)
