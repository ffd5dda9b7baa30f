"""Which Meta-World tasks share a scene: the siblings a pretraining batch pairs as hard negatives.

Two tasks share a scene when their environments load the same MuJoCo model (drawer-open and drawer-close both
load ``sawyer_drawer.xml``); what tells their clips apart is exactly what their instructions say. Meta-World v3
gives reach, push and pick-place a model file each, but the three are one scene (a puck and a goal on the
table: the built-in ``ambiguous`` suite pairs pick-place with reach), so they are merged here, as are their
wall variants.
"""

from __future__ import annotations

from functools import cache

# model files of one scene under different names (see the module docstring)
MERGED_MODELS = {"sawyer_reach_v3.xml": "puck", "sawyer_push_v3.xml": "puck", "sawyer_pick_place_v3.xml": "puck",
                 "sawyer_reach_wall_v3.xml": "puck_wall", "sawyer_push_wall_v3.xml": "puck_wall",
                 "sawyer_pick_place_wall_v3.xml": "puck_wall"}


@cache
def metaworld_scenes() -> dict[str, str]:
    """Meta-World task name (without "-v3") -> its scene (the model file's name, or a merged name)."""
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    out = {}
    for env_name, cls in ALL_V3_ENVIRONMENTS.items():
        # model_name is a property that reads no instance state: call it on a bare instance (no MuJoCo load)
        model = str(cls.model_name.fget(cls.__new__(cls))).rsplit("/", 1)[-1]
        out[env_name.removesuffix("-v3")] = MERGED_MODELS.get(model, model.removesuffix(".xml"))
    return out
