"""Does the encoder tell the suite's tasks apart, on demos it never saw? Measured before any policy trains.

On held-out prompt demos of a suite (policy camera; never in the corpus, the training demos or the statistics):

- visual -> text: each demo's visual goal retrieves its task's canonical instruction among the suite's
  (N-way), raw and after the policy's collapse (centralize by default) with its gap statistics;
- visual -> text within a family: the same, choosing only among the canonical instructions of the demo's own
  family (2-way in `ambiguous`): the question a visual prompt puts to a policy trained on text;
- visual -> visual within a family: each demo's goal is compared with the training goals' prototypes of the
  tasks of its own family only (2-way in `ambiguous`): the question a visual prompt puts to the policy; also per
  task (``..._per_task``), since a family whose two tasks' goals look alike fails for every policy prompted by them;
- text -> visual: each canonical instruction, and each held-out paraphrase, retrieves its task among the
  training goals' prototypes after collapse: where a text prompt lands for a policy trained on visual goals.
"""

from __future__ import annotations

import torch

from robomutual.data.embeddings import EmbeddingSet
from robomutual.encoders.multimodal import MultimodalEncoder
from robomutual.envs.tasks import TaskSpec
from robomutual.errors import InputError
from robomutual.gap.diagnostics import retrieval_accuracy, within_group_retrieval
from robomutual.gap.reducer import GapReducer


def _task_rows(names: list[str], reference: list[str], what: str) -> dict[int, int]:
    missing = sorted(set(names) - set(reference))
    if missing:
        raise InputError(f"{what} has tasks {missing} that the training embeddings do not")
    return {i: reference.index(n) for i, n in enumerate(names)}


@torch.no_grad()
def prompt_retrieval(encoder: MultimodalEncoder, train: EmbeddingSet, prompts: EmbeddingSet, reducer: GapReducer,
                     specs: list[TaskSpec]) -> dict[str, object]:
    """The numbers above, for ``prompts`` (held-out demos) against ``train`` (the policy's embedding file);
    "collapsed" is the policy's own collapse (``reducer``, no noise), "raw" the encoder's embeddings."""
    reducer.stats.check_compatible(train.dim, train.encoder)
    by_name = {s.name: s for s in specs}
    missing = sorted(set(train.task_names) - set(by_name))
    if missing:
        raise InputError(f"no task specs for {missing}")
    remap = _task_rows(prompts.task_names, train.task_names, "the prompt dataset")
    prompt_task = torch.tensor([remap[int(t)] for t in prompts.visual_task])
    canonical = torch.tensor(train.text_is_canonical, dtype=torch.bool)
    if int(canonical.sum()) != len(train.task_names):
        raise InputError("the training embeddings need exactly one canonical instruction per task")
    canon_text, canon_task = train.text[canonical], train.text_task[canonical]
    family_names = sorted({by_name[n].family or n for n in train.task_names})
    family = {i: family_names.index(by_name[n].family or n) for i, n in enumerate(train.task_names)}
    held_out = [(i, p) for i, n in enumerate(train.task_names) for p in by_name[n].eval_paraphrases]
    out: dict[str, object] = {"num_prompt_demos": int(prompts.visual.shape[0]), "num_tasks": len(train.task_names)}
    out["collapse"] = reducer.config.collapse
    for collapse in ("raw", "collapsed"):
        def visual(x: torch.Tensor, collapse: str = collapse) -> torch.Tensor:
            return x if collapse == "raw" else reducer.collapse(x, "visual")

        def text(x: torch.Tensor, collapse: str = collapse) -> torch.Tensor:
            return x if collapse == "raw" else reducer.collapse(x, "text")

        pv, tv, ct = visual(prompts.visual), visual(train.visual), text(canon_text)
        out[f"{collapse}/visual_to_text_top1"] = retrieval_accuracy(pv, ct, prompt_task, canon_task)[
            "visual_to_text"]["top1"]
        out[f"{collapse}/visual_to_text_family_top1"] = within_group_retrieval(pv, prompt_task, ct, canon_task,
                                                                               family)["top1"]
        out[f"{collapse}/visual_to_visual_family_top1"] = within_group_retrieval(pv, prompt_task, tv,
                                                                                 train.visual_task, family)["top1"]
        out[f"{collapse}/visual_to_visual_family_top1_per_task"] = {
            name: within_group_retrieval(pv[prompt_task == i], prompt_task[prompt_task == i], tv, train.visual_task,
                                         family)["top1"]
            for i, name in enumerate(train.task_names) if bool((prompt_task == i).any())}
        out[f"{collapse}/canonical_text_to_visual_top1"] = retrieval_accuracy(tv, ct, train.visual_task, canon_task)[
            "text_to_visual"]["top1"]
        if held_out:
            para = text(encoder.encode_text([p for _, p in held_out]).float().cpu())
            labels = torch.tensor([i for i, _ in held_out])
            out[f"{collapse}/heldout_paraphrase_to_visual_top1"] = retrieval_accuracy(tv, para, train.visual_task,
                                                                                      labels)["text_to_visual"]["top1"]
    out["chance_top1"] = 1.0 / len(train.task_names)
    return out
