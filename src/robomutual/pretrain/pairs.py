"""Frame pairs for DecisionNCE: two distinct frames of one clip, sorted, with shared crop and per-frame jitter.

With ``endpoint_prob`` > 0 a pair is, with that probability, the clip's first and last frame: the pair a
visual goal is made of when the encoder is used (``phi(last) - phi(first)`` of a demo), which uniform pairs
(mean gap a third of the clip) rarely are.

With ``sibling_share`` > 0, samples come in pairs (2m, 2m + 1): with that probability the pair is a clip of
one task and a clip of a SIBLING task (another task of the same scene, ``scene_of``), so the batch holds the
negative that matters most. Two tasks of one scene differ exactly in what the instruction says (open vs close
the drawer); a batch of random tasks holds a sibling only by chance, and from a random initialisation the
encoder then separates scenes long before it separates siblings.

Sample ``k`` of the dataset is drawn by a generator seeded with (seed, k) (a sibling pair by one seeded with
(seed, pair, m)), so a run's data depend only on the seed and the step: resuming at step s reproduces the batches
an uninterrupted run would have seen.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np
import torch
import torchvision.transforms.v2.functional as TF

from robomutual.data.episodes import EpisodeRef, FrameReader, InMemoryFrames
from robomutual.errors import InputError


def sample_pair_indices(length: int, rng: np.random.Generator) -> tuple[int, int]:
    """Two distinct frame indices drawn uniformly from [0, length), sorted."""
    if length < 2:
        raise InputError(f"an episode needs at least 2 frames for a frame pair, this one has {length}")
    i, j = rng.choice(length, size=2, replace=False)
    return (int(i), int(j)) if i < j else (int(j), int(i))


def crop_box(height: int, width: int, scale: tuple[float, float], rng: np.random.Generator,
             ratio: tuple[float, float] = (3 / 4, 4 / 3)) -> tuple[int, int, int, int]:
    """(top, left, h, w) of a RandomResizedCrop box (torchvision's rule, drawn from ``rng``)."""
    area = height * width
    log_ratio = (math.log(ratio[0]), math.log(ratio[1]))
    for _ in range(10):
        target = area * rng.uniform(*scale)
        aspect = math.exp(rng.uniform(*log_ratio))
        w, h = round(math.sqrt(target * aspect)), round(math.sqrt(target / aspect))
        if 0 < w <= width and 0 < h <= height:
            return int(rng.integers(0, height - h + 1)), int(rng.integers(0, width - w + 1)), h, w
    side = min(height, width)  # fallback: central square
    return (height - side) // 2, (width - side) // 2, side, side


class FramePairDataset(torch.utils.data.Dataset):
    """Mixture of episode sources, each with a weight; item k -> {"frames": (2, 3, S, S) float, "text": str}."""

    def __init__(self, sources: Sequence[Sequence[EpisodeRef]], weights: Sequence[float] | None, image_size: int,
                 crop_scale: tuple[float, float] = (0.2, 1.0), brightness: float = 0.5, seed: int = 0,
                 augment: bool = True, preload: bool = False, endpoint_prob: float = 0.0,
                 sibling_share: float = 0.0, scene_of: Mapping[str, str] | None = None) -> None:
        if not sources or any(len(s) == 0 for s in sources):
            raise InputError("every pretraining source needs at least one episode")
        weights = [1.0] * len(sources) if weights is None else list(weights)
        if len(weights) != len(sources) or any(w < 0 for w in weights) or sum(weights) <= 0:
            raise InputError(f"weights {weights} must be {len(sources)} non-negative numbers with a positive sum")
        for source in sources:
            short = [f"{r.path}:{r.demo}" for r in source if r.length < 2]
            if short:
                raise InputError(f"episodes shorter than 2 frames cannot give frame pairs: {short[:3]}")
        if not 0 <= brightness < 1:
            raise InputError(f"brightness={brightness} must be in [0, 1)")
        if not 0.0 <= endpoint_prob <= 1.0:
            raise InputError(f"endpoint_prob={endpoint_prob} must be a probability in [0, 1]")
        self.endpoint_prob = float(endpoint_prob)
        self.sources = [list(s) for s in sources]
        if not 0.0 <= sibling_share <= 1.0:
            raise InputError(f"sibling_share={sibling_share} must be a probability in [0, 1]")
        self.sibling_share = float(sibling_share)
        self.siblings = sibling_index(self.sources, scene_of or {}) if sibling_share > 0 else {}
        self.by_task: dict[str, list[EpisodeRef]] = {}
        for source in self.sources:
            for ref in source:
                self.by_task.setdefault(ref.task, []).append(ref)
        if sibling_share > 0 and not self.siblings:
            raise InputError(f"sibling_share={sibling_share}, but no two tasks of the data share a scene (tasks: "
                             f"{sorted({r.task for s in self.sources for r in s})[:8]}...); give the scenes "
                             "(sibling_scenes) or set sibling_share=0")
        self.probs = np.asarray(weights, dtype=np.float64) / sum(weights)
        self.image_size, self.crop_scale, self.brightness = image_size, crop_scale, brightness
        self.seed, self.augment = seed, augment
        # preload: every frame in memory (fast steps, use with num_workers=0); else lazy HDF5 reads
        self.reader = InMemoryFrames([r for s in self.sources for r in s]) if preload else FrameReader()

    def __len__(self) -> int:
        return 2**62  # items are drawn, not enumerated; the sampler decides which k are used

    def _draw(self, rng: np.random.Generator) -> EpisodeRef:
        source = self.sources[int(rng.choice(len(self.sources), p=self.probs))]
        return source[int(rng.integers(len(source)))]

    def _sibling_pair(self, k: int) -> tuple[EpisodeRef, np.random.Generator] | None:
        """Sample k's episode if its pair (k // 2) is a sibling pair, with the generator for its frames; else None."""
        if self.sibling_share <= 0:
            return None
        pair = np.random.default_rng([self.seed, 1, int(k) // 2])
        if pair.random() >= self.sibling_share:
            return None
        first = self._draw(pair)
        for _ in range(10_000):  # tasks without a sibling cannot open a sibling pair: draw again
            if first.task in self.siblings:
                break
            first = self._draw(pair)
        else:
            raise InputError("no episode with a sibling task could be drawn; check the dataset weights")
        if k % 2 == 0:
            return first, pair
        others = self.siblings[first.task]
        task = others[int(pair.integers(len(others)))]
        refs = self.by_task[task]
        return refs[int(pair.integers(len(refs)))], pair

    def __getitem__(self, k: int) -> dict[str, object]:
        paired = self._sibling_pair(k)
        if paired is None:
            rng = np.random.default_rng([self.seed, int(k)])
            ref = self._draw(rng)
        else:
            ref, rng = paired
        if self.endpoint_prob > 0 and rng.random() < self.endpoint_prob:
            i, j = 0, ref.length - 1
        else:
            i, j = sample_pair_indices(ref.length, rng)
        frames = torch.from_numpy(self.reader.read(ref, [i, j])).permute(0, 3, 1, 2)  # (2, 3, H, W) uint8
        size = (self.image_size, self.image_size)
        if self.augment:
            top, left, h, w = crop_box(frames.shape[-2], frames.shape[-1], self.crop_scale, rng)
            frames = TF.resized_crop(frames, top, left, h, w, list(size), antialias=True)  # one crop for both
            frames = frames.float() / 255.0
            factors = rng.uniform(1 - self.brightness, 1 + self.brightness, size=2)
            frames = torch.stack([TF.adjust_brightness(f, float(b)) for f, b in zip(frames, factors, strict=True)])
        else:
            frames = TF.resize(frames, list(size), antialias=True).float() / 255.0
        return {"frames": frames, "text": ref.instruction, "task": ref.task}


def sibling_index(sources: Sequence[Sequence[EpisodeRef]], scene_of: Mapping[str, str]) -> dict[str, list[str]]:
    """Task -> the other tasks of its scene that the data hold (tasks alone in their scene are left out)."""
    tasks = sorted({r.task for source in sources for r in source})
    scenes: dict[str, list[str]] = {}
    for task in tasks:
        if task in scene_of:
            scenes.setdefault(scene_of[task], []).append(task)
    return {task: [t for t in group if t != task] for group in scenes.values() if len(group) > 1 for task in group}


class StepBatchSampler(torch.utils.data.Sampler[list[int]]):
    """Yields this rank's item indices for steps start..end-1: step s, rank r -> [s*B + r*b, s*B + (r+1)*b)."""

    def __init__(self, start_step: int, end_step: int, global_batch: int, rank: int, world: int) -> None:
        if global_batch % world:
            raise InputError(f"batch_size={global_batch} must be divisible by the number of processes ({world})")
        self.start, self.end, self.batch, self.rank, self.local = start_step, end_step, global_batch, rank, global_batch // world

    def __iter__(self):
        for step in range(self.start, self.end):
            base = step * self.batch + self.rank * self.local
            yield list(range(base, base + self.local))

    def __len__(self) -> int:
        return max(0, self.end - self.start)
