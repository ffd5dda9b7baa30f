"""Synthetic captions for the paper's GPT4-Synthetic baseline: an instruction made from each demo's first and
last frame, used to train the policy in place of the real instruction.

Offline default (``retrieval_captions``): the nearest text, after centralizing both modalities, of a vocabulary
of caption phrasings (``envs/data/captions.json``): a few descriptions of each built-in task in words that are
none of its instructions or paraphrases, so the captioner can name the right task without ever handing the
policy a text it will be evaluated with. The vocabulary holds the phrasings of every task that has them (the
suite's own and the other built-in suites' as distractors); ``caption_accuracy`` is the share of demos
captioned with a phrasing of their own task. With an OpenAI-compatible vision-language endpoint
(``OpenAICaptioner``) the captions come from the model instead, as in the paper.
"""

from __future__ import annotations

import base64
import io
import json
import os
import urllib.request
from collections import Counter
from functools import cache
from importlib import resources

import numpy as np
import torch

from robomutual.data.embeddings import EmbeddingSet
from robomutual.encoders.multimodal import MultimodalEncoder
from robomutual.envs.tasks import instructions, suite_tasks
from robomutual.errors import InputError
from robomutual.gap.ops import centralize, l2_normalize

CAPTION_PROMPT = ("The first image shows a robot scene before a task, the second after it. Reply with one short "
                  "imperative instruction (at most 10 words) describing the task the robot performed.")


def normalize_instruction(text: str) -> str:
    """Case, spacing and full stops removed: how instructions are compared for equality."""
    return " ".join(text.lower().replace(".", " ").split())


def excluded_texts(suite: str) -> set[str]:
    """Every instruction and paraphrase of the suite's tasks, normalised (case, spaces, full stops)."""
    out = set()
    for spec in suite_tasks(suite):
        out |= {normalize_instruction(t) for t in (spec.instruction, *spec.paraphrases)}
    return out


@cache
def caption_phrasings() -> dict[str, tuple[str, ...]]:
    """Task name -> its caption phrasings (``envs/data/captions.json``)."""
    data = json.loads(resources.files("robomutual.envs").joinpath("data", "captions.json").read_text())
    data.pop("_about", None)
    return {task: tuple(texts) for task, texts in data.items()}


def caption_vocabulary(suite: str) -> dict[str, str]:
    """Caption text -> the task it describes: the phrasings of every task that has them.

    Refused when one of the suite's tasks has none (the captioner could never name it), or when a phrasing is
    an instruction or paraphrase of any built-in task (it would leak an evaluation prompt into training).
    """
    phrasings = caption_phrasings()
    missing = [spec.name for spec in suite_tasks(suite) if spec.name not in phrasings]
    if missing:
        raise InputError(f"suite {suite!r}: tasks {missing} have no caption phrasings in envs/data/captions.json, "
                         "so the offline captioner could never name them; add phrasings there, or caption with a "
                         "VLM ([captions] captioner = 'openai')")
    instructed = {normalize_instruction(t) for texts in instructions().values() for t in texts}
    vocabulary: dict[str, str] = {}
    for task, texts in sorted(phrasings.items()):
        for text in texts:
            if normalize_instruction(text) in instructed:
                raise InputError(f"caption phrasing {text!r} of {task!r} is also an instruction or paraphrase: "
                                 "captions must be held-out phrasings")
            if vocabulary.get(text, task) != task:
                raise InputError(f"caption phrasing {text!r} is given for both {vocabulary[text]!r} and {task!r}: "
                                 "a caption must name one task")
            vocabulary[text] = task
    return vocabulary


def caption_accuracy(embeddings: EmbeddingSet, captions: list[str], vocabulary: dict[str, str]) -> dict:
    """The share of demos captioned with a phrasing of their own task, overall and per task."""
    own = [vocabulary.get(c) == embeddings.task_names[t] for c, t in
           zip(captions, embeddings.visual_task.tolist(), strict=True)]
    per_task: dict[str, list[bool]] = {}
    for hit, t in zip(own, embeddings.visual_task.tolist(), strict=True):
        per_task.setdefault(embeddings.task_names[t], []).append(hit)
    return {"caption_accuracy": sum(own) / len(own),
            "caption_accuracy_per_task": {k: sum(v) / len(v) for k, v in sorted(per_task.items())}}


@torch.no_grad()
def retrieval_captions(embeddings: EmbeddingSet, encoder: MultimodalEncoder, vocabulary: list[str]) -> list[str]:
    """One caption per visual goal of ``embeddings``: its nearest vocabulary text after centralizing.

    The means are the visual goals' and the vocabulary's own, so no true instruction enters anywhere.
    """
    embeddings.encoder.require_same(encoder.identity, "the captioning encoder")
    # on the CPU, beside the cached visual goals (the encoder may run on a GPU)
    vocab = torch.cat([encoder.encode_text(vocabulary[i:i + 256])
                       for i in range(0, len(vocabulary), 256)]).float().cpu()
    visual = l2_normalize(centralize(embeddings.visual.float(), embeddings.visual.float().mean(0)))
    text = l2_normalize(centralize(vocab, vocab.mean(0)))
    return [vocabulary[i] for i in (visual @ text.T).argmax(1).tolist()]


def _png_data_url(frame: np.ndarray) -> str:
    from PIL import Image

    buffer = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(frame)).save(buffer, format="PNG")
    return "data:image/png;base64," + base64.b64encode(buffer.getvalue()).decode()


class OpenAICaptioner:
    """Captions from an OpenAI-compatible ``/chat/completions`` endpoint that accepts images (a VLM)."""

    def __init__(self, base_url: str, model: str, api_key_env: str = "OPENAI_API_KEY", timeout: float = 120.0) -> None:
        self.url = base_url.rstrip("/") + "/chat/completions"
        self.model, self.timeout = model, timeout
        self.api_key = os.environ.get(api_key_env, "")

    def caption(self, first: np.ndarray, last: np.ndarray) -> str:
        content = [{"type": "text", "text": CAPTION_PROMPT},
                   {"type": "image_url", "image_url": {"url": _png_data_url(first)}},
                   {"type": "image_url", "image_url": {"url": _png_data_url(last)}}]
        body = json.dumps({"model": self.model, "temperature": 0, "max_tokens": 32,
                           "messages": [{"role": "user", "content": content}]}).encode()
        headers = {"Content-Type": "application/json"}
        if self.api_key:
            headers["Authorization"] = f"Bearer {self.api_key}"
        request = urllib.request.Request(self.url, data=body, headers=headers, method="POST")
        try:
            with urllib.request.urlopen(request, timeout=self.timeout) as response:
                reply = json.loads(response.read())
        except OSError as exc:
            raise InputError(f"captioning endpoint {self.url} failed: {exc}") from exc
        try:
            text = str(reply["choices"][0]["message"]["content"]).strip().strip('"').strip()
        except (KeyError, IndexError, TypeError) as exc:
            raise InputError(f"captioning endpoint {self.url} answered without choices[0].message.content: "
                             f"{str(reply)[:200]}") from exc
        if not text:
            raise InputError(f"captioning endpoint {self.url} returned an empty caption")
        return text


@torch.no_grad()
def captioned_embeddings(embeddings: EmbeddingSet, captions: list[str], encoder: MultimodalEncoder) -> EmbeddingSet:
    """The embedding file with each demo's caption as its instruction (``visual_text_row``) and only the
    captions as texts, so that policy training and its gap statistics never see a real instruction."""
    if len(captions) != embeddings.visual.shape[0]:
        raise InputError(f"{len(captions)} captions for {embeddings.visual.shape[0]} demos")
    unique = list(dict.fromkeys(captions))
    row = {c: i for i, c in enumerate(unique)}
    votes: dict[str, Counter] = {c: Counter() for c in unique}
    for caption, task in zip(captions, embeddings.visual_task.tolist(), strict=True):
        votes[caption][task] += 1
    text = torch.cat([encoder.encode_text(unique[i:i + 256]) for i in range(0, len(unique), 256)]).float().cpu()
    return EmbeddingSet(
        visual=embeddings.visual, visual_task=embeddings.visual_task, text=text,
        text_task=torch.tensor([votes[c].most_common(1)[0][0] for c in unique]),
        task_names=embeddings.task_names, instructions=unique, encoder=embeddings.encoder,
        visual_episode=embeddings.visual_episode, text_is_canonical=[False] * len(unique),
        visual_text_row=[row[c] for c in captions], visual_fingerprint=embeddings.visual_fingerprint)
