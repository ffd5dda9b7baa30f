"""Robo-MUTUAL: robot policies trained on prompts of one modality, commanded with prompts of any modality.

The package follows the data path of the method (see docs/method.md, "Architecture"):
episodes -> ``encoders`` -> ``data`` (embedding cache) -> ``gap`` (collapse and corrupt) -> policy -> eval.
"""

__version__ = "0.1.0"
