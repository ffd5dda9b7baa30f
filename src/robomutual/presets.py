"""Named presets for config dataclasses: a preset fills the fields the caller left unset, never the ones it set.

A dataclass decorated with :func:`records_explicit_fields` remembers which fields its caller passed (draccus,
grid files and ``from_dict`` pass only the fields they have), so ``__post_init__`` can apply a preset with
:func:`apply_preset` without overriding an explicit flag such as ``--policy.goal_dropout=0``.

A nested config whose default is not its class's own (the quickstart's policy, a verb's 64 px encoder) is declared
with :func:`preset_field`; :func:`rebuild_presets` (run by every verb config, ``RunConfig.__post_init__``) puts the
flags given for it on top of that default, where draccus alone would build the nested class from its flags only.
"""

from __future__ import annotations

import copy
import functools
from collections.abc import Callable, Mapping
from dataclasses import field, fields
from typing import Any

from robomutual.errors import InputError


def records_explicit_fields(cls: type) -> type:
    """Wrap the dataclass ``__init__`` so that an instance knows which fields its caller set (``_explicit``)."""
    generated = cls.__init__
    names = [f.name for f in fields(cls)]

    @functools.wraps(generated)
    def __init__(self, *args, **kwargs) -> None:
        self._explicit = frozenset(names[:len(args)]) | frozenset(kwargs)
        generated(self, *args, **kwargs)
        # the values as constructed (presets applied): what rebuild_presets tells later changes from
        self._constructed = {name: copy.deepcopy(getattr(self, name)) for name in names}

    cls.__init__ = __init__
    return cls


def explicit_fields(config: object) -> frozenset[str]:
    """The fields the caller of ``config``'s constructor set (empty for a class without the decorator)."""
    return getattr(config, "_explicit", frozenset())


# field metadata key under which preset_field keeps a nested config's default factory
_PRESET_FACTORY = "robomutual.preset_factory"


def preset_field(factory: Callable[..., object]) -> Any:
    """A dataclass field holding a nested config whose default is ``factory()``.

    ``factory`` takes field overrides as keywords (``factory(bf16=False)``: the default with bf16 off). draccus
    builds a nested dataclass from its own flags alone, so ``--policy.bf16=false`` would give
    ``PolicyConfig(bf16=False)`` and drop the default's profile and head; :func:`rebuild_presets` rebuilds it as
    ``factory(**the fields its caller set)``. The nested class must record its explicit fields.
    """
    return field(default_factory=factory, metadata={_PRESET_FACTORY: factory})


def rebuild_presets(config: object) -> None:
    """Rebuild each :func:`preset_field` of ``config`` as its default with the fields its caller set on top (passed
    to the constructor, or changed after it).

    Idempotent: the default itself was built from exactly the fields it sets, so rebuilding it gives it back.
    """
    for f in fields(config):
        factory = f.metadata.get(_PRESET_FACTORY)
        if factory is None:
            continue
        value = getattr(config, f.name)
        if not hasattr(value, "_explicit"):
            raise TypeError(f"{type(config).__name__}.{f.name}: {type(value).__name__} does not record its explicit "
                            "fields (@records_explicit_fields), so its flags cannot be told from its defaults")
        # the fields its caller passed, and those changed since (``config.policy.goal_dropout = 0.3``)
        constructed = value._constructed
        given = {g.name: getattr(value, g.name) for g in fields(value)
                 if g.name in explicit_fields(value) or getattr(value, g.name) != constructed[g.name]}
        setattr(config, f.name, factory(**given))


def apply_preset(config: object, presets: Mapping[str, Mapping[str, object]], name: str, what: str) -> None:
    """Set ``presets[name]``'s fields on ``config`` where its caller did not set them; an unknown name is refused."""
    if name not in presets:
        raise InputError(f"{what}={name!r} is not one of {tuple(presets)}")
    explicit = explicit_fields(config)
    for key, value in presets[name].items():
        if key not in explicit:
            setattr(config, key, value)
