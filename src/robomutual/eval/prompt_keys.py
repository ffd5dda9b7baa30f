"""Which keys an evaluation reads its prompt demos with: the policy's training keys unless --keys.* says otherwise."""

from __future__ import annotations

from typing import Protocol

from robomutual.data.episodes import dataset_format
from robomutual.data.keys import DataKeys
from robomutual.errors import InputError
from robomutual.policy.checkpoint import data_reading


class ReadsPrompts(Protocol):
    """What ``prompt_keys`` reads of an evaluation's config (``eval.run.EvalConfig``)."""

    keys: DataKeys
    prompt_dataset: str | None
    policy: str | None


def prompt_keys(cfg: ReadsPrompts, server_meta: dict | None = None) -> DataKeys:
    """The keys the prompt dataset is read with: --keys.* where given, else the keys the policy's training data was
    read with (from its checkpoint, or from the server's metadata), when the prompt dataset has that data's format.

    A policy trained on data of the other format with non-default keys (a LeRobot conversion read with
    --keys.rotate180, prompted from LIBERO's HDF5 files) is refused unless --keys.* says how to read the prompts:
    its keys name the other format's features."""
    if cfg.prompt_dataset is None:  # nothing to read (the prompt bank says what is missing)
        return cfg.keys
    reading = data_reading(cfg.policy) if cfg.policy else (server_meta or {}).get("data")
    if reading is None:  # a server of a robomutual without dataset keys: its policy read the default keys
        return cfg.keys
    trained, trained_format = DataKeys.from_dict(reading["keys"]), reading["format"]
    if trained_format in (None, dataset_format(cfg.prompt_dataset)):
        return cfg.keys.over(trained)
    if not trained.reads_like(DataKeys()) and cfg.keys.reads_like(DataKeys()) and cfg.keys.rotate180 is None:
        raise InputError(f"the policy's data ({trained_format}) was read with {trained.describe()}, but "
                         f"--prompt_dataset={cfg.prompt_dataset} is {dataset_format(cfg.prompt_dataset)}: say how to "
                         "read it with --keys.* (e.g. --keys.rotate180=false for LIBERO's own files)")
    return cfg.keys
