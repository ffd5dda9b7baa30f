"""Training samples for the policy: (agent view, wrist view, state) at step t, the action chunk t..t+H-1
(padded by repeating the episode's last action), and the goal embedding of the demo from the cache.

The whole dataset is read once, resized to the policy's image size, into memory (the default benchmark is about
0.6 GB at 64 px) or, with ``frame_store="disk"``, into a file read row by row (``robomutual.policy.frames``: the
process then holds one demo while loading and one batch while training, for datasets bigger than RAM); either way
a batch is a gather, not a decode; batches are drawn with a generator seeded by
(seed, step), which makes a resumed run see exactly the batches an uninterrupted one would have. A policy with a
frozen image tower caches the tower's features of every frame once (``cache_view_features``); batches then carry
those features instead of the images.
"""

from __future__ import annotations

import functools
import hashlib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from robomutual.data.embeddings import EmbeddingSet, demo_fingerprint
from robomutual.data.episodes import EpisodeRef, demo_for, index_episodes
from robomutual.data.keys import DEFAULT_KEYS, DataKeys
from robomutual.errors import IncompatibleError, InputError
from robomutual.policy.frames import FRAME_STORES, DiskFrames, DiskFramesWriter

# which demo's visual goal a training frame is paired with (TrainConfig.goal_pairing)
GOAL_PAIRINGS = ("own", "task")


def labelled_demos(names: list[str], tasks: list[str], has_instruction: list[bool], fraction: float,
                   seed: int) -> list[bool]:
    """Which demos keep their instruction in partially labelled training (``PolicyConfig.text_fraction``): per task,
    of its demos that have an instruction, the ``round(fraction x n)`` whose sha256 of ``"<seed>:<name>"`` is
    smallest (at least one where fraction > 0). A function of the seed and the demos' names only: the same demos
    in another order, or another dataset holding them, keep the same labels; a demo without an instruction is
    never labelled."""
    if not 0.0 <= fraction <= 1.0:
        raise InputError(f"text_fraction={fraction} must be in [0, 1]")
    if not len(names) == len(tasks) == len(has_instruction):
        raise InputError(f"{len(names)} names, {len(tasks)} tasks and {len(has_instruction)} instruction flags differ")
    labelled = [False] * len(names)
    for task in sorted(set(tasks)):
        candidates = [i for i, (t, has) in enumerate(zip(tasks, has_instruction, strict=True)) if t == task and has]
        keep = 0 if fraction == 0 else max(1, int(fraction * len(candidates) + 0.5))
        ranked = sorted(candidates, key=lambda i: hashlib.sha256(f"{seed}:{names[i]}".encode()).hexdigest())
        for i in ranked[:keep]:
            labelled[i] = True
    return labelled


def _resize_uint8(frames: np.ndarray, size: int) -> np.ndarray:
    if frames.shape[1:3] == (size, size):
        return frames
    out = []
    for start in range(0, len(frames), 256):
        x = torch.from_numpy(frames[start:start + 256]).permute(0, 3, 1, 2).float()
        x = F.interpolate(x, size=(size, size), mode="bilinear", align_corners=False, antialias=True)
        out.append(x.round().clamp(0, 255).to(torch.uint8).permute(0, 2, 3, 1).numpy())
    return np.concatenate(out)


def demo_embedding_rows(refs: list[EpisodeRef], embeddings: EmbeddingSet, dataset: str | Path) -> list[tuple[int, int]]:
    """(row of its visual goal, row of its instruction) in ``embeddings`` for each demo of ``refs``: goals are
    matched to demos by file name and demo, the instruction is the demo's own (synthetic captions) where the file
    has one, else its task's canonical one. A demo or task the file lacks is refused."""
    row_of = {name: i for i, name in enumerate(embeddings.visual_episode)}
    canonical = {}
    for i, (task, is_canonical) in enumerate(zip(embeddings.text_task.tolist(), embeddings.text_is_canonical,
                                                 strict=True)):
        if is_canonical:
            canonical.setdefault(embeddings.task_names[task], i)
    rows = []
    for ref in refs:
        key = ref.name
        if key not in row_of:
            raise IncompatibleError(f"demo {key} has no visual goal in the embedding file; run `robomutual embed "
                                    f"--dataset={dataset}` with the policy's encoder")
        if not embeddings.visual_text_row and ref.task not in canonical:
            raise IncompatibleError(f"task {ref.task!r} has no canonical instruction in the embedding file")
        goal_row = row_of[key]
        rows.append((goal_row, embeddings.visual_text_row[goal_row] if embeddings.visual_text_row
                     else canonical[ref.task]))
    return rows


def check_fingerprint(fingerprint: str, embeddings: EmbeddingSet, goal_row: int, key: str, dataset: str | Path,
                      keys: DataKeys) -> None:
    """Refuse a demo (its ``demo_fingerprint``) that is not the one the embedding file embedded under its name."""
    if fingerprint != embeddings.visual_fingerprint[goal_row]:
        raise IncompatibleError(f"demo {key} of {dataset} is not the demo the embedding file embedded under "
                                "that name (its length, first/last frame or actions differ): the embeddings "
                                "come from another dataset, or were made with other dataset keys (this read: "
                                f"{keys.describe()}); re-run `robomutual embed --dataset={dataset}` with the "
                                "keys training uses")


@dataclass
class ChunkDataset:
    agent: np.ndarray | DiskFrames  # (N, S, S, 3) uint8, every frame of every demo
    wrist: np.ndarray | DiskFrames | None  # the same for the wrist camera; None for a single view (--keys.wrist=none)
    state: torch.Tensor  # (N, state_dim)
    actions: torch.Tensor  # (N, action_dim)
    chunk_index: torch.Tensor  # (N, H): frame rows of the chunk starting at each frame (padded at the end)
    frame_demo: torch.Tensor  # (N,) demo number of each frame
    demo_goal_row: torch.Tensor  # (num_demos,) row of the demo's visual goal in the embedding file
    demo_text_row: torch.Tensor  # (num_demos,) row of the demo's instruction in the embedding file
    demo_task: list[str]
    embeddings: EmbeddingSet
    demo_names: list[str] = field(default_factory=list)  # (num_demos,) "file:demo", as the embedding file names them
    demo_has_instruction: list[bool] = field(default_factory=list)  # (num_demos,) a non-empty instruction
    # (num_demos,) bool: the demos whose goal is their instruction in labelled training (label_demos sets it)
    demo_labelled: torch.Tensor | None = None
    # (N, F) float16 frozen-tower features of every frame per view, once cache_view_features ran
    agent_features: torch.Tensor | None = None
    wrist_features: torch.Tensor | None = None

    @classmethod
    def load(cls, dataset: str | Path, embeddings: EmbeddingSet, chunk: int, image_size: int,
             keys: DataKeys = DEFAULT_KEYS, frame_store: str = "memory",
             store_dir: str | Path | None = None) -> ChunkDataset:
        """``frame_store="disk"`` writes the resized frames to ``store_dir`` (one file per view) and reads batches
        from there; "memory" keeps them in arrays."""
        if frame_store not in FRAME_STORES:
            raise InputError(f"frame_store={frame_store!r} is not one of {FRAME_STORES}")
        if frame_store == "disk" and store_dir is None:
            raise InputError("frame_store='disk' needs a folder for the frame files (store_dir)")
        # goals are matched to demos by file name: the fingerprints tell a same-named demo of another dataset
        if not embeddings.visual_fingerprint:
            raise IncompatibleError(f"the embedding file records no demo fingerprints (written by an older robomutual), "
                                    f"so nothing shows it embedded {dataset}; re-run `robomutual embed "
                                    f"--dataset={dataset}` with the policy's encoder")
        refs = index_episodes(dataset, keys)
        rows = demo_embedding_rows(refs, embeddings, dataset)
        agent, wrist, state, actions, chunk_rows, frame_demo, goal_rows, text_rows, tasks = ([] for _ in range(9))
        names = [ref.name for ref in refs]
        has_instruction = [bool(ref.instruction.strip()) for ref in refs]
        if frame_store == "disk":  # appended demo by demo: the lists below then never hold frames
            views = ("agent",) if keys.single_view else ("agent", "wrist")
            writers = {view: DiskFramesWriter(Path(store_dir) / f"{view}_{image_size}px.u8") for view in views}
        store = (lambda view, frames: writers[view].append(frames)) if frame_store == "disk" else (
            lambda view, frames: (agent if view == "agent" else wrist).append(frames))
        offset = 0
        for d, (ref, (goal_row, text_row)) in enumerate(zip(refs, rows, strict=True)):
            key = ref.name
            demo = demo_for(ref)
            if not keys.single_view and "wrist" not in demo.cameras:
                raise InputError(f"{ref.path}:{ref.demo} has no wrist camera (read with {keys.describe()}); name it "
                                 "with --keys.wrist=<key>, or pass --keys.wrist=none to train a single-view policy")
            agent_frames = demo.frames("agent")
            check_fingerprint(demo_fingerprint(agent_frames[0], agent_frames[-1], demo.actions()), embeddings,
                              goal_row, key, dataset, keys)
            store("agent", _resize_uint8(agent_frames, image_size))
            del agent_frames
            if not keys.single_view:
                store("wrist", _resize_uint8(demo.frames("wrist"), image_size))
            state.append(demo.robot_states())
            actions.append(demo.actions())
            n = len(actions[-1])
            steps = np.minimum(np.arange(n)[:, None] + np.arange(chunk)[None], n - 1)
            chunk_rows.append(offset + steps)
            frame_demo.append(np.full(n, d))
            goal_rows.append(goal_row)
            text_rows.append(text_row)
            tasks.append(ref.task)
            offset += n
        if frame_store == "disk":
            agent_rows = writers["agent"].close()
            wrist_rows = writers["wrist"].close() if not keys.single_view else None
        else:
            agent_rows, wrist_rows = np.concatenate(agent), np.concatenate(wrist) if wrist else None
        return cls(agent_rows, wrist_rows, torch.from_numpy(np.concatenate(state)),
                   torch.from_numpy(np.concatenate(actions)), torch.from_numpy(np.concatenate(chunk_rows)),
                   torch.from_numpy(np.concatenate(frame_demo)), torch.tensor(goal_rows), torch.tensor(text_rows),
                   tasks, embeddings, names, has_instruction)

    def label_demos(self, fraction: float, seed: int) -> list[str]:
        """Keep the instruction of the demos ``labelled_demos`` picks (the goal of the others is their visual goal
        in ``batch(..., "labelled")``); returns their names."""
        flags = labelled_demos(self.demo_names, self.demo_task, self.demo_has_instruction, fraction, seed)
        self.demo_labelled = torch.tensor(flags, dtype=torch.bool)
        return [name for name, flag in zip(self.demo_names, flags, strict=True) if flag]

    @torch.no_grad()
    def cache_view_features(self, compute: Callable[[torch.Tensor], torch.Tensor], batch: int = 256,
                            progress: bool = True) -> None:
        """Store ``compute(uint8 frames (B, S, S, 3)) -> (B, F)`` for every frame of both views, as float16 (half
        the memory; the rounding, about 1e-3 of a feature, is far below what the heads resolve)."""
        for view in ("agent", "wrist"):
            frames = getattr(self, view)
            if frames is None:
                continue
            out = None
            for start in tqdm(range(0, len(frames), batch), desc=f"frozen features ({view} view)", mininterval=10,
                              disable=not progress):
                feats = compute(torch.from_numpy(frames[start:start + batch]))
                if out is None:
                    out = torch.empty(len(frames), feats.shape[1], dtype=torch.float16)
                out[start:start + len(feats)] = feats.to(torch.float16)
            setattr(self, f"{view}_features", out)

    def __len__(self) -> int:
        return len(self.actions)

    @property
    def frame_step(self) -> torch.Tensor:
        """(N,) index of each frame inside its demo (0 = the demo's first frame)."""
        if getattr(self, "_frame_step", None) is None:
            starts = torch.searchsorted(self.frame_demo, self.frame_demo)  # frames are stored demo after demo
            self._frame_step = torch.arange(len(self.frame_demo)) - starts
        return self._frame_step

    def goal_embeddings(self, demos: torch.Tensor, modality: str) -> torch.Tensor:
        """Raw goal embeddings of ``demos``: their visual goals, or their instructions' text embeddings."""
        if modality == "text":
            return self.embeddings.text[self.demo_text_row[demos]]
        return self.embeddings.visual[self.demo_goal_row[demos]]

    def early_frames(self, early: int) -> torch.Tensor:
        """Rows of the frames at steps < ``early`` of every demo."""
        return torch.nonzero(self.frame_step < early).flatten()

    @functools.cached_property
    def demos_of_task(self) -> dict[str, list[int]]:
        """Task -> its demos' indices, in dataset order (the demos never change after loading)."""
        out: dict[str, list[int]] = {}
        for d, task in enumerate(self.demo_task):
            out.setdefault(task, []).append(d)
        return out

    @functools.cached_property
    def _task_groups(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """demos_of_task as tensors for drawing many at once: each demo's task number (tasks sorted), the demos
        grouped task by task, each group's size and its start in that order."""
        groups = [self.demos_of_task[task] for task in sorted(self.demos_of_task)]
        task_of = torch.empty(len(self.demo_task), dtype=torch.long)
        for number, group in enumerate(groups):
            task_of[group] = number
        count = torch.tensor([len(group) for group in groups])
        return task_of, torch.tensor([d for group in groups for d in group]), count, torch.cumsum(count, 0) - count

    def same_task_demos(self, demos: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """For each of ``demos``, a demo of the same task drawn uniformly (the demo itself included)."""
        task_of, order, count, start = self._task_groups
        task = task_of[demos]
        draw = (torch.rand(len(demos), generator=generator) * count[task]).long()
        return order[start[task] + torch.minimum(draw, count[task] - 1)]

    def batch(self, indices: torch.Tensor, modality: str, generator: torch.Generator | None = None,
              goal_pairing: str = "own") -> dict:
        """The samples at frame rows ``indices``; ``modality`` picks the goal: visual | text | both (half each) |
        labelled (the instruction for the demos ``label_demos`` kept, the visual goal for the others).
        ``goal_pairing="task"`` gives each visual goal from a demo of the frame's task drawn per sample (see
        TrainConfig.goal_pairing) instead of the frame's own demo."""
        if goal_pairing not in GOAL_PAIRINGS:
            raise InputError(f"goal_pairing={goal_pairing!r} is not one of {GOAL_PAIRINGS}")
        demos = self.frame_demo[indices]
        if modality == "visual":
            is_text = torch.zeros(len(indices), dtype=torch.bool)
        elif modality == "text":
            is_text = torch.ones(len(indices), dtype=torch.bool)
        elif modality == "labelled":
            if self.demo_labelled is None:
                raise InputError("labelled training needs the labelled demos: call label_demos(fraction, seed) first")
            is_text = self.demo_labelled[demos]
        else:
            is_text = torch.rand(len(indices), generator=generator) < 0.5
        goal_demos = self.same_task_demos(demos, generator) if goal_pairing == "task" else demos
        goal = torch.where(is_text[:, None], self.goal_embeddings(demos, "text"),
                           self.goal_embeddings(goal_demos, "visual"))
        out = {"state": self.state[indices], "actions": self.actions[self.chunk_index[indices]], "goal": goal,
               "goal_is_text": is_text}
        if self.agent_features is not None:
            out["agent_features"] = self.agent_features[indices].float()
            if self.wrist_features is not None:
                out["wrist_features"] = self.wrist_features[indices].float()
        else:
            idx = indices.numpy()
            out["agent"] = torch.from_numpy(self.agent[idx])
            if self.wrist is not None:
                out["wrist"] = torch.from_numpy(self.wrist[idx])
        return out
