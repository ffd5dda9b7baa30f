"""The methods a grid compares: Robo-MUTUAL, the paper's baselines and its ablations, as data.

A method fixes how the goal embedding is processed (``GapConfig``), which encoder embeds the prompts
(``broad``: pretrained on the whole out-of-domain corpus; ``narrow``: on a narrow slice of it, the paper's
EPIC-KITCHENS-only baseline) and whether the policy trains on synthetic captions instead of the real
instructions (the paper's GPT4-Synthetic baseline). A grid file may define more methods under ``[methods.<name>]``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

from robomutual.errors import InputError
from robomutual.gap.reducer import GapConfig

ENCODERS = ("broad", "narrow")


@dataclass(frozen=True)
class Method:
    name: str
    description: str
    gap: GapConfig = field(default_factory=GapConfig)
    encoder: str = "broad"
    # train on captions of each demo's first and last frame instead of its instruction (train modality text only)
    captions: bool = False

    def __post_init__(self) -> None:
        if self.encoder not in ENCODERS:
            raise InputError(f"method {self.name!r}: encoder={self.encoder!r} is not one of {ENCODERS}")

    @property
    def encoder_kind(self) -> str:
        """The encoder its policy embeds prompts with (synthetic captions are embedded by the broad encoder)."""
        return "broad" if self.captions else self.encoder

    @property
    def embedding_kind(self) -> str:
        """The embedding cache (and gap statistics) its policy trains on: its encoder's, or the captions'."""
        return "captioned" if self.captions else self.encoder

    def to_dict(self) -> dict:
        return {**asdict(self), "gap": asdict(self.gap)}


def _m(name: str, description: str, **kwargs: object) -> Method:
    gap_keys = {"collapse", "delete_k", "delete_fraction", "corrupt", "alpha", "gaussian_std"}
    gap = GapConfig(**{k: v for k, v in kwargs.items() if k in gap_keys})
    return Method(name, description, gap, **{k: v for k, v in kwargs.items() if k not in gap_keys})


BUILTIN_METHODS: dict[str, Method] = {m.name: m for m in (
    _m("robomutual", "Robo-MUTUAL: centralize + cosine noise (alpha 0.2)"),
    _m("no_collapse", "raw embeddings: no collapse, no noise", collapse="none", corrupt="none"),
    # the paper's share of the dimension (80 of 1024): 30 of MiniLM's 384 (k is in each result's method_spec)
    _m("delete", "delete the 7.8% most different dimensions + cosine noise", collapse="delete"),
    _m("centralize_delete", "centralize, then delete 7.8% of the dimensions + cosine noise", collapse="both"),
    _m("no_noise", "centralize, no corruption", corrupt="none"),
    _m("gaussian_0.02", "centralize + Gaussian noise, std 0.02", corrupt="gaussian", gaussian_std=0.02),
    _m("gaussian_0.1", "centralize + Gaussian noise, std 0.1", corrupt="gaussian", gaussian_std=0.1),
    _m("gaussian_0.5", "centralize + Gaussian noise, std 0.5", corrupt="gaussian", gaussian_std=0.5),
    _m("alpha_0.0", "centralize + cosine noise, alpha 0.0", alpha=0.0),
    _m("alpha_0.5", "centralize + cosine noise, alpha 0.5", alpha=0.5),
    _m("alpha_0.8", "centralize + cosine noise, alpha 0.8", alpha=0.8),
    _m("narrow", "Robo-MUTUAL with the narrow encoder (the paper's EPIC-only baseline)", encoder="narrow"),
    _m("synthetic", "trained on retrieval captions of the first and last frame (the paper's GPT4-Synthetic)",
       captions=True),
)}


def method_from_dict(name: str, data: dict) -> Method:
    """A grid file's ``[methods.<name>]`` table: description, encoder, captions and any GapConfig field."""
    allowed = {"description", "encoder", "captions", "collapse", "delete_k", "delete_fraction", "corrupt", "alpha",
               "gaussian_std"}
    unknown = sorted(set(data) - allowed)
    if unknown:
        raise InputError(f"method {name!r}: unknown keys {unknown}; allowed: {sorted(allowed)}")
    data = dict(data)
    description = str(data.pop("description", name))
    return _m(name, description, **data)
