"""Policy checkpoints as directories (LeRobot's layout):

    config.json              policy config, encoder identity and folder, training data, gap config
    model.safetensors        every weight of the policy (EMA weights when EMA is on), strict on load
    gap_config.json + gap_stats.safetensors    the fitted modality-gap statistics
    normalization.safetensors                  action and state min-max
    goal_bank.safetensors    the training demos' goals in both modalities (robomutual.policy.goal_bank)
    training_state/state.pt  optimizer, scheduler, RNG, step (and raw weights when EMA is on)
"""

from __future__ import annotations

import json
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

from robomutual.data.keys import DataKeys
from robomutual.encoders.checkpoints import load_strict
from robomutual.encoders.identity import EncoderIdentity
from robomutual.errors import IncompatibleError
from robomutual.gap.reducer import GapReducer
from robomutual.policy.configuration import PolicyConfig
from robomutual.policy.goal_bank import GoalBank
from robomutual.policy.modeling import RoboMutualPolicy
from robomutual.policy.normalization import MinMax


def save_policy(folder: Path, model: RoboMutualPolicy, weights: dict[str, torch.Tensor], encoder: EncoderIdentity,
                encoder_dir: str | None, extra: dict | None = None, goal_bank: GoalBank | None = None) -> Path:
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    meta = {"policy": model.cfg.to_dict(), "encoder": encoder.to_dict(), "encoder_dir": encoder_dir, **(extra or {})}
    (folder / "config.json").write_text(json.dumps(meta, indent=2, default=str) + "\n")
    save_file({k: v.detach().cpu().contiguous() for k, v in weights.items()}, str(folder / "model.safetensors"))
    model.reducer.save(folder)
    save_file({**model.action_norm.state_dict("action"), **model.state_norm.state_dict("state")},
              str(folder / "normalization.safetensors"))
    if goal_bank is not None:
        goal_bank.save(folder)
    return folder


def checkpoint_policy_config(folder: str | Path) -> PolicyConfig:
    """The policy's configuration as the checkpoint records it, read without building the model."""
    path = Path(folder) / "config.json"
    if not path.is_file():
        raise FileNotFoundError(f"{path} is missing: {folder} is not a complete policy checkpoint")
    return PolicyConfig.from_dict(json.loads(path.read_text())["policy"])


def meta_keys(folder: str | Path) -> DataKeys:
    """The dataset keys a policy checkpoint was trained with (the defaults for one saved before they were recorded)."""
    return DataKeys.from_dict(data_reading(folder)["keys"])


def data_reading(folder: str | Path) -> dict[str, object]:
    """How the policy's training data was read: {"keys": DataKeys dict, "format": lerobot | hdf5 | None}."""
    path = Path(folder) / "config.json"
    if not path.is_file():
        raise FileNotFoundError(f"{path} is missing: {folder} is not a complete policy checkpoint")
    meta = json.loads(path.read_text())
    return {"keys": meta.get("data_keys") or {}, "format": meta.get("data_format")}


def load_policy(folder: str | Path, expected_encoder: EncoderIdentity | None = None) -> tuple[RoboMutualPolicy, dict]:
    """(policy in eval mode, config.json contents); refuses another encoder than ``expected_encoder``."""
    folder = Path(folder)
    for name in ("config.json", "model.safetensors", "gap_stats.safetensors", "normalization.safetensors"):
        if not (folder / name).is_file():
            raise FileNotFoundError(f"{folder / name} is missing: {folder} is not a complete policy checkpoint")
    meta = json.loads((folder / "config.json").read_text())
    recorded = EncoderIdentity.from_dict(meta["encoder"])
    if expected_encoder is not None and expected_encoder != recorded:
        raise IncompatibleError(f"the policy in {folder} was trained on embeddings of encoder {recorded.to_dict()}, "
                                f"not {expected_encoder.to_dict()}; use the encoder it was trained with")
    reducer = GapReducer.load(folder, expected_encoder=recorded)
    norm = load_file(str(folder / "normalization.safetensors"))
    source = str(folder / "normalization.safetensors")
    model = RoboMutualPolicy(PolicyConfig.from_dict(meta["policy"]), reducer, MinMax.from_state(norm, "action", source),
                             MinMax.from_state(norm, "state", source))
    load_strict(model, load_file(str(folder / "model.safetensors")), str(folder / "model.safetensors"))
    return model.eval(), meta
