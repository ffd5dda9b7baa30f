"""The synthetic-caption baseline: a vocabulary without the evaluated instructions, nearest-text captions,
per-demo caption rows that policy training uses, and the OpenAI-compatible captioner against a local server."""

from __future__ import annotations

import json
import threading
from http.server import BaseHTTPRequestHandler, HTTPServer
from typing import ClassVar

import numpy as np
import pytest
import torch

from robomutual.data.embeddings import EmbeddingSet
from robomutual.encoders.identity import EncoderIdentity
from robomutual.envs.tasks import instructions, suite_tasks
from robomutual.errors import InputError
from robomutual.experiments.captions import (
    OpenAICaptioner,
    caption_accuracy,
    caption_vocabulary,
    captioned_embeddings,
    retrieval_captions,
)


@pytest.mark.parametrize("suite", ["ambiguous", "mt10"])
def test_vocabulary_names_every_task_of_the_suite_in_words_no_prompt_uses(suite):
    vocabulary = caption_vocabulary(suite)
    norm = {" ".join(t.lower().replace(".", " ").split()) for t in vocabulary}
    for spec in suite_tasks(suite):
        assert sum(task == spec.name for task in vocabulary.values()) >= 3, spec.name  # the captioner can name it
    # no text of any built-in task (its instruction, training or held-out paraphrases) is a caption
    for texts in instructions().values():
        for text in texts:
            assert " ".join(text.lower().replace(".", " ").split()) not in norm, text
    # distractors: tasks outside the suite describe other scenes
    assert set(vocabulary.values()) - {spec.name for spec in suite_tasks(suite)}


@pytest.mark.parametrize("suite", ["mt50", "libero_goal"])
def test_a_suite_with_tasks_the_captioner_cannot_name_is_refused(suite):
    with pytest.raises(InputError, match="no caption phrasings"):
        caption_vocabulary(suite)


def test_caption_accuracy_counts_demos_captioned_with_their_own_task():
    emb, _, _, _ = _setup()  # 10 demos of tasks "a" (6) and "b" (4)
    tasks = [emb.task_names[t] for t in emb.visual_task.tolist()]
    vocabulary = {"cap a": "a", "cap b": "b", "other": "c"}
    wrong = {"a": "cap b", "b": "other"}
    # demos 0-7 captioned with their own task, 8 and 9 with another
    captions = [f"cap {t}" if i < 8 else wrong[t] for i, t in enumerate(tasks)]
    acc = caption_accuracy(emb, captions, vocabulary)
    assert acc["caption_accuracy"] == pytest.approx(0.8)
    expected = {t: sum(c == f"cap {t}" for c, u in zip(captions, tasks, strict=True) if u == t) / tasks.count(t) for t in "ab"}
    assert acc["caption_accuracy_per_task"] == pytest.approx(expected)
    assert expected != {"a": 1.0, "b": 1.0}


class _TableEncoder:
    """Stands in for MultimodalEncoder: text embeddings from a fixed table."""

    def __init__(self, table: dict[str, torch.Tensor], identity: EncoderIdentity) -> None:
        self.table, self.identity = table, identity

    def encode_text(self, texts):
        return torch.stack([self.table[t] for t in texts])


def _setup(dim=16, seed=0):
    g = torch.Generator().manual_seed(seed)
    vocabulary = [f"caption {i}" for i in range(5)]
    vectors = torch.randn(len(vocabulary), dim, generator=g) * 3
    identity = EncoderIdentity("synthetic", dim, "x")
    # demo i's visual goal lies near vocabulary entry (i % 5), both modalities shifted by their own offsets
    target = torch.arange(10) % 5
    visual = vectors[target] + 0.1 * torch.randn(10, dim, generator=g) + 7.0
    emb = EmbeddingSet(visual=visual, visual_task=target % 2, text=torch.randn(2, dim, generator=g),
                       text_task=torch.tensor([0, 1]), task_names=["a", "b"], instructions=["real a", "real b"],
                       encoder=identity, visual_episode=[f"f.hdf5:demo_{i}" for i in range(10)],
                       text_is_canonical=[True, True])
    table = {t: v - 4.0 for t, v in zip(vocabulary, vectors, strict=True)}
    return emb, _TableEncoder(table, identity), vocabulary, target


def test_retrieval_captions_pick_the_nearest_text_after_centralizing():
    emb, encoder, vocabulary, target = _setup()
    captions = retrieval_captions(emb, encoder, vocabulary)
    assert captions == [vocabulary[i] for i in target.tolist()]


def test_captioned_embeddings_replace_every_instruction_and_round_trip(tmp_path):
    emb, encoder, vocabulary, _ = _setup()
    captions = retrieval_captions(emb, encoder, vocabulary)
    cap = captioned_embeddings(emb, captions, encoder)
    assert "real a" not in cap.instructions and "real b" not in cap.instructions
    for i, caption in enumerate(captions):
        row = cap.visual_text_row[i]
        assert cap.instructions[row] == caption
        assert torch.equal(cap.text[row], encoder.table[caption])
    loaded = EmbeddingSet.load(cap.save(tmp_path / "cap.safetensors"))
    assert loaded.visual_text_row == cap.visual_text_row and loaded.instructions == cap.instructions
    with pytest.raises(InputError, match="captions for"):
        captioned_embeddings(emb, captions[:-1], encoder)


def test_policy_training_reads_each_demos_own_caption(tmp_path, tiny_data):
    from robomutual.policy.data import ChunkDataset

    emb = EmbeddingSet.load(tiny_data["embeddings"])
    captions = [f"caption of demo {i}" for i in range(emb.visual.shape[0])]

    class Encoder:
        identity = emb.encoder

        def encode_text(self, texts):
            return torch.stack([torch.full((emb.dim,), float(t.split()[-1])) for t in texts])

    data = ChunkDataset.load(tiny_data["episodes"], captioned_embeddings(emb, captions, Encoder()), chunk=4,
                             image_size=32)
    batch = data.batch(torch.arange(len(data)), "text")
    demo_of_frame = data.frame_demo
    for d in range(len(captions)):
        rows = demo_of_frame == d
        goal_row = int(data.demo_goal_row[d])
        assert torch.all(batch["goal"][rows] == float(goal_row)), d  # the caption of that demo's own visual goal


class _Handler(BaseHTTPRequestHandler):
    seen: ClassVar[list[dict]] = []

    def do_POST(self):
        body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
        _Handler.seen.append({"body": body, "auth": self.headers.get("Authorization")})
        reply = json.dumps({"choices": [{"message": {"content": ' "open the top drawer" '}}]}).encode()
        self.send_response(200)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(reply)))
        self.end_headers()
        self.wfile.write(reply)

    def log_message(self, *args):
        pass


def test_openai_captioner_sends_both_frames_and_reads_the_reply(monkeypatch):
    server = HTTPServer(("127.0.0.1", 0), _Handler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        monkeypatch.setenv("MY_KEY", "secret")
        captioner = OpenAICaptioner(f"http://127.0.0.1:{server.server_port}/v1", "some-vlm", "MY_KEY")
        frame = np.zeros((8, 8, 3), dtype=np.uint8)
        assert captioner.caption(frame, frame + 255) == "open the top drawer"
    finally:
        server.shutdown()
    request = _Handler.seen[-1]
    assert request["auth"] == "Bearer secret" and request["body"]["model"] == "some-vlm"
    images = [c for c in request["body"]["messages"][0]["content"] if c["type"] == "image_url"]
    assert len(images) == 2 and all(c["image_url"]["url"].startswith("data:image/png;base64,") for c in images)


def test_openai_captioner_names_an_unreachable_endpoint():
    captioner = OpenAICaptioner("http://127.0.0.1:9/v1", "m", timeout=2)
    with pytest.raises(InputError, match=r"127\.0\.0\.1:9"):
        captioner.caption(np.zeros((4, 4, 3), np.uint8), np.zeros((4, 4, 3), np.uint8))
