"""What the server runs: an ``Engine`` turns a batch of checked requests into action chunks.

``PolicyEngine`` serves a trained checkpoint: per connection a ``Session`` (the episode's noise generator and
start frame), per distinct prompt one goal vector (``PromptCache``), per batch one denoising loop
(``serving.sampler``). Everything here runs on the inference worker thread, never on the event loop.

A bad row fails only its own request: an error while computing a row's goal is that row's result, and if the
batch's sampling fails the rows run again one by one (each from its generator's state before the batch), so
each error stays with the request that caused it and the others get the chunks they would have got. A chunk with
a non-finite action (a finite but extreme state overflows in normalisation) is that row's error, never a reply.
"""

from __future__ import annotations

import hashlib
import logging
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from robomutual.errors import InputError
from robomutual.prompt_projection import ProjectionConfig
from robomutual.serving.batcher import Job
from robomutual.serving.prompt_cache import PromptCache, frame_digest
from robomutual.serving.protocol import GOAL_IMAGE, OBS_IMAGE, PROMPT_KINDS, Request, RequestError
from robomutual.serving.spec import Result, observation_spec

log = logging.getLogger(__name__)


def file_digest(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()[:16]


@dataclass
class Session:
    """One connection's episode: its noise generator and its first agent-view frame."""

    generator: torch.Generator
    started: bool = False
    start_frame: np.ndarray | None = None
    start_digest: str | None = None


def _tensor(array: np.ndarray | None, dtype: torch.dtype | None = None) -> torch.Tensor | None:
    # wire arrays are read-only views of the frame; torch wants writable memory
    return None if array is None else torch.as_tensor(np.array(array), dtype=dtype)[None]


class PolicyEngine:
    def __init__(self, checkpoint: str | Path, encoder_dir: str | None = None, sampler: str | None = None,
                 seed: int = 0, threads: int | None = None, cache_size: int = 1024, device: str = "cpu",
                 projection: ProjectionConfig | None = None, bf16: str = "auto") -> None:
        self.checkpoint = Path(checkpoint)
        self.device = device  # resolved by the caller (`robomutual serve --device`)
        self.projection = projection or ProjectionConfig()
        self.bf16 = bf16  # runtime.inference_bf16
        if not (self.checkpoint / "config.json").is_file():
            raise InputError(f"--policy={checkpoint} is not a policy checkpoint folder (no config.json); pass a "
                             "`checkpoints/last` folder of `robomutual train`")
        self.encoder_dir, self.sampler, self.seed, self.threads = encoder_dir, sampler, seed, threads
        self.cache = PromptCache(cache_size)
        self.policy: Any = None
        self.state_dim = 0
        self.wrist_view = True

    def load(self) -> None:
        from robomutual.policy.inference import Policy, TextPrompt
        from robomutual.runtime import configure_threads

        configure_threads(self.threads)  # OpenMP thread counts are per thread: set on the thread that computes
        self.policy = Policy.from_pretrained(self.checkpoint, encoder_dir=self.encoder_dir, sampler=self.sampler,
                                             seed=self.seed, device=self.device, projection=self.projection,
                                             bf16=self.bf16)
        cfg = self.policy.model.cfg
        self.state_dim, self.wrist_view = cfg.state_dim, cfg.wrist_view
        self._id = file_digest(self.checkpoint / "model.safetensors")
        # run once (readiness means a request will not pay first-call costs): a text and a visual prompt, as
        # one batch of two; the results are not cached
        from robomutual.policy.inference import VisualPrompt
        from robomutual.serving.sampler import sample_rows

        frame = np.zeros((cfg.image_size, cfg.image_size, 3), dtype=np.uint8)
        goals = [self.policy.goal_vector(TextPrompt("warm up")), self.policy.goal_vector(VisualPrompt(frame, frame))]
        sample_rows(self.policy.model, [_tensor(frame)] * 2, [_tensor(frame)] * 2,
                    [torch.zeros(1, cfg.state_dim)] * 2, goals, [torch.Generator().manual_seed(i) for i in range(2)],
                    self.policy.sampler)

    def metadata(self) -> dict[str, Any]:
        from robomutual.policy.checkpoint import data_reading

        model = self.policy.model
        cfg = model.cfg
        # the ddpm head's sampler; a flow head takes flow_steps Euler steps, a regression head one pass
        sampler = (self.policy.sampler or cfg.sampler) if cfg.head == "ddpm" else None
        steps = {"ddpm": cfg.ddim_steps if sampler == "ddim" else cfg.diffusion_steps, "flow": cfg.flow_steps,
                 "regression": 0}[cfg.head]
        return {
            # the checkpoint's last folders only: an absolute path tells a client about the server's file system
            "policy": {"checkpoint": "/".join(self.checkpoint.resolve().parts[1:][-3:]), "checkpoint_id": self._id,
                       "encoder": self.policy.encoder.identity.to_dict(), "head": cfg.head,
                       "prediction": cfg.prediction if cfg.head == "ddpm" else None, "sampler": sampler,
                       "denoising_steps": steps,
                       "default_seed": self.seed, "train_modality": cfg.train_modality,
                       "projection": {**asdict(self.projection), "temperature": self.policy.projector.temperature
                                      if self.policy.projector is not None else None},
                       "bf16": self.policy.model.inference_bf16},
            "observation": observation_spec(cfg.image_size, cfg.state_dim, cfg.wrist_view),
            # how the training data was read: a client reading its visual prompts from a dataset reads them likewise
            "data": data_reading(self.checkpoint),
            # checkpoints do not record the control rate of the data they were trained on
            "action": {"key": "actions", "dim": cfg.action_dim, "chunk": cfg.chunk, "dtype": "float32",
                       "control_hz": None},
            "prompt_kinds": {kind: list(keys) for kind, keys in PROMPT_KINDS.items()},
        }

    def new_session(self) -> Session:
        return Session(torch.Generator().manual_seed(self.seed))

    def _goal(self, request: Request, start_frame: np.ndarray, start_digest: str) -> tuple[torch.Tensor, bool]:
        from robomutual.policy.inference import TextPrompt, VisualPrompt

        if request.kind == "text":
            return self.cache.get(("text", request.text), lambda: self.policy.goal_vector(TextPrompt(request.text)))
        if request.kind == "visual":
            first, last = request.first, request.last
            key = ("visual", frame_digest(first), frame_digest(last))
        else:
            first, last = start_frame, request.goal
            if first.shape != last.shape:
                raise RequestError(f"{GOAL_IMAGE!r} is {tuple(last.shape)} but the episode's first {OBS_IMAGE!r} "
                                   f"(its start frame) is {tuple(first.shape)}: send both at the same size")
            key = ("visual", start_digest, frame_digest(last))
        return self.cache.get(key, lambda: self.policy.goal_vector(VisualPrompt(np.array(first), np.array(last))))

    def _start(self, job: Job) -> tuple[torch.Tensor, bool, tuple]:
        """The row's goal vector, whether it was cached, and the session as it was (to undo a failed row).

        Starting an episode is committed here (re-seed, start frame); ``_undo`` reverts it for a row that fails.
        """
        session, request = job.session, job.request
        starts = request.reset or not session.started
        start_frame = request.agent if starts else session.start_frame
        start_digest = frame_digest(request.agent) if starts else session.start_digest
        goal, cached = self._goal(request, start_frame, start_digest)
        before = (session.started, session.start_frame, session.start_digest, session.generator.get_state())
        if starts:
            session.generator.manual_seed(self.seed if request.seed is None else request.seed)
            session.started, session.start_frame = True, np.array(request.agent)
            session.start_digest = start_digest
        return goal, cached, before

    @staticmethod
    def _undo(session: Session, before: tuple) -> None:
        session.started, session.start_frame, session.start_digest, state = before
        session.generator.set_state(state)

    def _sample(self, jobs: Sequence[Job], goals: Sequence[torch.Tensor]) -> torch.Tensor:
        from robomutual.serving.sampler import sample_rows

        requests = [job.request for job in jobs]
        return sample_rows(self.policy.model, [_tensor(r.agent) for r in requests], [_tensor(r.wrist) for r in requests],
                           [_tensor(r.state, torch.float32) for r in requests], list(goals),
                           [job.session.generator for job in jobs], self.policy.sampler)

    def run_batch(self, jobs: Sequence[Job]) -> list[Result | Exception]:
        results: list[Result | Exception | None] = [None] * len(jobs)
        rows: list[tuple[int, torch.Tensor, bool, tuple]] = []
        for i, job in enumerate(jobs):
            try:
                rows.append((i, *self._start(job)))
            except Exception as exc:
                results[i] = _row_error(exc)
        if not rows:
            return results  # type: ignore[return-value]
        picked = [jobs[i] for i, *_ in rows]
        # each row's generator state before sampling: a retry must draw the noise the batch would have drawn
        states = [job.session.generator.get_state() for job in picked]
        try:
            chunks: list[torch.Tensor | Exception] = list(self._sample(picked, [goal for _, goal, _, _ in rows]))
        except Exception as batch_error:
            if len(rows) == 1:
                chunks = [batch_error]
            else:
                log.warning("a batch of %d rows failed (%s: %s); running its rows one by one", len(rows),
                            type(batch_error).__name__, batch_error)
                chunks = []
                for job, (_, goal, _, _), state in zip(picked, rows, states, strict=True):
                    job.session.generator.set_state(state)
                    try:
                        chunks.append(self._sample([job], [goal])[0])
                    except Exception as exc:
                        chunks.append(exc)
        for (i, _, cached, before), chunk in zip(rows, chunks, strict=True):
            if not isinstance(chunk, Exception) and not bool(torch.isfinite(chunk).all()):
                chunk = RequestError(f"the policy computed non-finite actions for this observation (its state "
                                     f"{np.array(jobs[i].request.state).tolist()} may lie far outside the range "
                                     "the policy was trained on); no action was sent")
            if isinstance(chunk, Exception):
                self._undo(jobs[i].session, before)  # a failed request changes nothing in its session
                results[i] = _row_error(chunk)
            else:
                results[i] = Result(chunk.cpu().numpy().astype(np.float32, copy=False), cached)
        return results  # type: ignore[return-value]


def _row_error(exc: Exception) -> Exception:
    """A row's failure as its request's result: what the request got wrong is a RequestError (bad request)."""
    if isinstance(exc, RequestError) or not isinstance(exc, InputError):
        return exc  # anything else is the server's fault: the client gets a short error, the log its traceback
    return RequestError(str(exc))
