"""prompt_retrieval on hand-built embeddings whose answers are known."""

import torch

from robomutual.data.embeddings import EmbeddingSet
from robomutual.encoders.identity import EncoderIdentity
from robomutual.envs.tasks import TaskSpec
from robomutual.eval.encoder_checks import prompt_retrieval
from robomutual.gap.reducer import GapConfig, GapReducer
from robomutual.gap.stats import GapStats

DIM = 6
TASKS = ["a-open", "a-close", "b-open", "b-close"]  # two families of two siblings


def _set(visual: torch.Tensor, visual_task: list[int]) -> EmbeddingSet:
    identity = EncoderIdentity("test", DIM, "0")
    return EmbeddingSet(visual=visual, visual_task=torch.tensor(visual_task), text=torch.eye(DIM)[:4],
                        text_task=torch.arange(4), task_names=TASKS, instructions=TASKS, encoder=identity,
                        text_is_canonical=[True] * 4)


def test_visual_to_text_within_the_family_differs_from_the_n_way_question():
    # each prompt demo lies nearer its own instruction than its sibling's, but nearest the other family's first
    # instruction: 10-way (here 4-way) visual -> text misses every demo, the within-family question gets each right
    e = torch.eye(DIM)
    prompts = torch.stack([0.5 * e[0] + 0.2 * e[1] + 0.8 * e[2], 0.2 * e[0] + 0.5 * e[1] + 0.8 * e[2],
                           0.8 * e[0] + 0.5 * e[2] + 0.2 * e[3], 0.8 * e[0] + 0.2 * e[2] + 0.5 * e[3]])
    # the training goals of each task look like its sibling's instruction: against them (visual -> visual) every
    # demo picks its sibling, so a check that compared with the goals instead of the instructions would fail
    train = _set(e[[1, 0, 3, 2]].repeat(2, 1), [0, 1, 2, 3] * 2)
    specs = [TaskSpec(n, "test", n, (), family=n.split("-")[0]) for n in TASKS]
    zero = torch.zeros(DIM)
    reducer = GapReducer(GapConfig(collapse="centralize"), GapStats(zero, zero, 1, 1))
    checks = prompt_retrieval(None, train, _set(prompts, [0, 1, 2, 3]), reducer, specs)
    assert checks["raw/visual_to_text_top1"] == 0.0
    assert checks["raw/visual_to_text_family_top1"] == 1.0
    assert checks["raw/visual_to_visual_family_top1"] == 0.0
    assert checks["raw/visual_to_visual_family_top1_per_task"] == dict.fromkeys(TASKS, 0.0)
    assert checks["collapsed/visual_to_text_family_top1"] == 1.0  # zero means: centralize changes nothing


def test_visual_to_text_within_the_family_is_per_demo_and_after_the_visual_collapse():
    e = torch.eye(DIM)
    # the first test's prompt demos, plus a fifth a-open demo on its sibling's side: 4 of 5 demos are right (a
    # score over the 4 instructions instead, the text -> visual direction, could not be 0.8)
    clean = torch.stack([0.5 * e[0] + 0.2 * e[1] + 0.8 * e[2], 0.2 * e[0] + 0.5 * e[1] + 0.8 * e[2],
                         0.8 * e[0] + 0.5 * e[2] + 0.2 * e[3], 0.8 * e[0] + 0.2 * e[2] + 0.5 * e[3],
                         0.2 * e[0] + 0.5 * e[1] + 0.8 * e[2]])
    # every visual embedding is offset towards the "close" instructions; the visual mean removes the offset again,
    # so only the collapsed scores see the clean demos
    offset = e[1] + e[3]
    train = _set(e[[1, 0, 3, 2]].repeat(2, 1) + offset, [0, 1, 2, 3] * 2)
    specs = [TaskSpec(n, "test", n, (), family=n.split("-")[0]) for n in TASKS]
    reducer = GapReducer(GapConfig(collapse="centralize"), GapStats(offset, torch.zeros(DIM), 1, 1))
    checks = prompt_retrieval(None, train, _set(clean + offset, [0, 1, 2, 3, 0]), reducer, specs)
    assert checks["raw/visual_to_text_family_top1"] == 0.4  # the offset sends both "open" demos to "close"
    assert abs(checks["collapsed/visual_to_text_family_top1"] - 0.8) < 1e-9
    # against the collapsed training goals (a-open's are e1, a-close's e0, b-open's e3, b-close's e2) only the fifth
    # demo (a-open, nearer e1 than e0) is right: a-open 1 of 2, every other task 0 of 1
    per_task = checks["collapsed/visual_to_visual_family_top1_per_task"]
    assert per_task == {"a-open": 0.5, "a-close": 0.0, "b-open": 0.0, "b-close": 0.0}
    assert abs(checks["collapsed/visual_to_visual_family_top1"] - 0.2) < 1e-9
