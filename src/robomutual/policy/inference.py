"""Commanding a trained policy with a prompt of either modality.

    policy = Policy.from_pretrained("outputs/train/.../checkpoints/last")
    policy.reset()
    action = policy.select_action(obs, TextPrompt("open the drawer"))         # or
    action = policy.select_action(obs, VisualPrompt(first_frame, last_frame)) # a demo's first and last frame

A prompt of the modality the policy was not trained on can be projected into its training goals
(``projection=ProjectionConfig("bank")``, robomutual.policy.goal_bank) instead of being used as it is.

``select_action`` returns one action per call. With ``execution="ensemble"`` (default, ACT's temporal
ensembling) a new chunk is predicted at every step and the action for this step averages every chunk that
covers it, the oldest weighted most (weights exp(-0.25 i), i = 0 for the oldest). With ``"receding"`` a chunk is
predicted when the queue is empty and its actions are executed in order before the next prediction.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from robomutual.encoders.multimodal import MultimodalEncoder
from robomutual.errors import InputError
from robomutual.policy.checkpoint import load_policy
from robomutual.policy.execution import ChunkExecutor
from robomutual.policy.goal_bank import GoalBank, PromptProjector
from robomutual.policy.heads import check_sampler
from robomutual.policy.modeling import RoboMutualPolicy
from robomutual.prompt_projection import ProjectionConfig
from robomutual.runtime import inference_bf16


@dataclass(frozen=True)
class TextPrompt:
    text: str


@dataclass(frozen=True)
class VisualPrompt:
    """First and last agent-view frame of a demonstration of the task, uint8 (H, W, 3)."""

    first_frame: np.ndarray
    last_frame: np.ndarray


Prompt = TextPrompt | VisualPrompt


class Policy:
    def __init__(self, model: RoboMutualPolicy, encoder: MultimodalEncoder, execution: str = "ensemble",
                 ensemble_decay: float = 0.25, sampler: str | None = None, seed: int = 0,
                 device: str | torch.device = "cpu", projection: ProjectionConfig | None = None,
                 goal_bank: GoalBank | None = None, bf16: str = "auto") -> None:
        """``device``: where the model and the encoder run (``runtime.resolve_device`` resolves "auto"); noise is
        drawn from a CPU generator either way, so a seed gives the same draws on any device. ``projection`` (mode
        other than none) projects prompts of the other modality into ``goal_bank``, the checkpoint's. ``bf16``:
        autocast of the view encoders (``runtime.inference_bf16``: auto is on for GPUs that compute bf16, the
        checkpoint's own setting on CPUs)."""
        check_sampler(model.cfg, sampler)
        self.executor = ChunkExecutor(execution, ensemble_decay)
        model.reducer.stats.check_compatible(encoder.dim, encoder.identity)
        self.device = torch.device(device)
        self.model, self.encoder = model.to(self.device).eval(), encoder.to(self.device).eval()
        self.model.inference_bf16 = inference_bf16(bf16, self.device, model.cfg.acts_in_bf16)
        self.execution, self.sampler = execution, sampler
        self.projection = projection or ProjectionConfig()
        self.projector = None
        if self.projection.mode != "none":
            if goal_bank is None:
                raise InputError(f"projection mode {self.projection.mode!r} needs the policy's goal bank")
            self.projector = PromptProjector(self.model, goal_bank, self.projection)
        self.generator = torch.Generator().manual_seed(seed)
        self.seed = seed
        self.reset()

    @classmethod
    def from_pretrained(cls, path: str | Path, encoder_dir: str | Path | None = None, **kwargs: object) -> Policy:
        """Load a checkpoint and the encoder it records (or ``encoder_dir``); a different encoder is refused."""
        model, meta = load_policy(path)
        encoder_dir = encoder_dir or meta.get("encoder_dir")
        if not encoder_dir:
            raise InputError(f"{path} records no encoder folder; pass encoder_dir= (the encoder of its embeddings)")
        encoder = MultimodalEncoder.load(encoder_dir)
        recorded = model.reducer.encoder
        if recorded is not None and encoder.identity != recorded:
            raise InputError(f"encoder {encoder_dir} has identity {encoder.identity.to_dict()}, but the policy was "
                             f"trained on {recorded.to_dict()}")
        projection = kwargs.get("projection")
        if projection is not None and projection.mode != "none":
            kwargs["goal_bank"] = GoalBank.load(path)
        return cls(model, encoder, **kwargs)

    def reset(self) -> None:
        """Call at the start of every episode: clears the chunk history and the prompt cache."""
        self.executor.reset()
        self._prompt: Prompt | None = None
        self._goal: torch.Tensor | None = None
        self.generator.manual_seed(self.seed)

    @torch.no_grad()
    def goal_vector(self, prompt: Prompt) -> torch.Tensor:
        """The reduced goal vector (1, D') of a prompt: encoder -> collapse -> normalise (no noise) -> projection
        into the training goals, for a prompt of the other modality when the policy projects."""
        if isinstance(prompt, TextPrompt):
            if not prompt.text.strip():
                raise InputError("TextPrompt.text is empty")
            modality, raw = "text", self.encoder.encode_text([prompt.text])
        elif isinstance(prompt, VisualPrompt):
            first, last = (torch.as_tensor(np.asarray(f))[None] for f in (prompt.first_frame, prompt.last_frame))
            modality, raw = "visual", self.encoder.encode_visual_goal(first, last)
        else:
            raise InputError(f"prompt must be a TextPrompt or a VisualPrompt, got {type(prompt).__name__}")
        goal = self.model.goal_vectors(raw, modality)
        return goal if self.projector is None else self.projector(goal, modality)

    def blind_goal(self) -> torch.Tensor:
        """The 'no prompt' goal vector (the blind control): the policy's learned null goal, trained by goal
        dropout, or a zero vector for a policy trained without goal dropout (an input it never saw)."""
        return self.model.blind_goal(1)

    @torch.no_grad()
    def select_action(self, observation: dict[str, np.ndarray], prompt: Prompt | torch.Tensor) -> np.ndarray:
        """One action for this step; ``prompt`` may also be a precomputed goal vector (1, D')."""
        if isinstance(prompt, torch.Tensor):
            goal = prompt
        else:
            if prompt is not self._prompt:
                self._prompt, self._goal = prompt, self.goal_vector(prompt)
            goal = self._goal
        def predict() -> torch.Tensor:
            # checked only where the observation is read: a step that plays a queued action needs none
            agent, wrist, state = self.observation_tensors(observation)
            return self.model.sample_chunk(agent, wrist, state, goal, sampler=self.sampler,
                                           generator=self.generator)[0].cpu()

        return self.executor.step(predict)

    def observation_tensors(self, observation: dict[str, np.ndarray]
                            ) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor]:
        """One observation as the model's batch of one: agent view, wrist view (None for a single-view policy) and
        state; refuses an observation without a key the policy reads."""
        needed = ("agentview", "wrist", "state") if self.model.cfg.wrist_view else ("agentview", "state")
        for key in needed:
            if key not in observation:
                raise InputError(f"observation lacks {key!r}; it has {sorted(observation)}")
        wrist = torch.as_tensor(observation["wrist"])[None] if self.model.cfg.wrist_view else None
        return (torch.as_tensor(observation["agentview"])[None], wrist,
                torch.as_tensor(observation["state"], dtype=torch.float32)[None])

    @property
    def will_predict(self) -> bool:
        """Whether the next ``select_action`` reads its observation (see ``ChunkExecutor.will_predict``)."""
        return self.executor.will_predict
