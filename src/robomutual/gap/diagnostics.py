"""Numbers that say how well two modalities are aligned: retrieval accuracy and matched-pair cosines.

Queries are individual embeddings; keys are class prototypes (the renormalised mean of a class's unit
embeddings). With one embedding per class, as for matched pairs, a prototype is that embedding itself, so
the same code measures pair retrieval and task retrieval (many visual goals and paraphrases per task).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from robomutual.errors import InputError
from robomutual.gap.ops import l2_normalize
from robomutual.tensor_checks import check_embeddings


def _labels(labels: torch.Tensor | None, n: int, name: str) -> torch.Tensor:
    if labels is None:
        return torch.arange(n)
    labels = torch.as_tensor(labels, dtype=torch.long).flatten()
    if labels.numel() != n:
        raise InputError(f"{name} has {labels.numel()} entries but there are {n} embeddings")
    return labels


def class_prototypes(x: torch.Tensor, labels: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(classes, prototypes): sorted unique labels and the unit mean of each class's unit rows."""
    classes, inverse = torch.unique(labels, sorted=True, return_inverse=True)
    sums = torch.zeros(classes.numel(), x.shape[1], dtype=torch.float64)
    sums.index_add_(0, inverse, l2_normalize(x.double()))
    return classes, l2_normalize(sums)


def _retrieve(queries: torch.Tensor, query_labels: torch.Tensor, keys: torch.Tensor, key_labels: torch.Tensor,
              ks: Sequence[int]) -> dict[str, float]:
    classes, protos = class_prototypes(keys, key_labels)
    unknown = ~torch.isin(query_labels, classes)
    if bool(unknown.any()):
        raise InputError(f"query labels {sorted(set(query_labels[unknown].tolist()))} have no key of the other modality")
    sims = l2_normalize(queries.double()) @ protos.T
    target = torch.searchsorted(classes, query_labels)
    # rank of the true class = number of classes scoring strictly higher (ties count in the query's favour)
    true_score = sims.gather(1, target[:, None])
    rank = (sims > true_score).sum(dim=1)
    out = {f"top{k}": float((rank < k).double().mean()) for k in ks}
    out["num_classes"] = int(classes.numel())
    out["chance_top1"] = 1.0 / classes.numel()
    return out


def retrieval_accuracy(
    visual: torch.Tensor,
    text: torch.Tensor,
    visual_labels: torch.Tensor | None = None,
    text_labels: torch.Tensor | None = None,
    ks: Sequence[int] = (1, 5),
) -> dict[str, dict[str, float]]:
    """Top-k cross-modal retrieval in both directions.

    Without labels, row i of ``visual`` and row i of ``text`` are a matched pair. With labels, a query is
    correct at k when its own class is among the k best-scoring classes of the other modality. When k is
    at least the number of classes the accuracy is 1 by construction; ``num_classes`` is reported beside it.
    """
    check_embeddings(visual, "visual")
    check_embeddings(text, "text", dim=visual.shape[1])
    if visual_labels is None and text_labels is None and visual.shape[0] != text.shape[0]:
        raise InputError(
            f"matched pairs need as many visual as text embeddings, got {visual.shape[0]} and {text.shape[0]}; "
            "pass visual_labels and text_labels for class-level retrieval"
        )
    if any(isinstance(k, bool) or int(k) < 1 for k in ks):
        raise InputError(f"ks={list(ks)} must be positive integers")
    vl = _labels(visual_labels, visual.shape[0], "visual_labels")
    tl = _labels(text_labels, text.shape[0], "text_labels")
    return {
        "visual_to_text": _retrieve(visual, vl, text, tl, ks),
        "text_to_visual": _retrieve(text, tl, visual, vl, ks),
    }


def matched_cosine_stats(
    visual: torch.Tensor,
    text: torch.Tensor,
    visual_labels: torch.Tensor | None = None,
    text_labels: torch.Tensor | None = None,
) -> dict[str, float]:
    """Cosine of each visual embedding with its own class's text prototype, and with the other classes'.

    ``margin`` (matched mean minus unmatched mean) is what a goal-conditioned policy can separate tasks by;
    ``matched_mean`` is what cosine noise's ``alpha`` is compared with in the paper (about 0.2 there).
    """
    check_embeddings(visual, "visual")
    check_embeddings(text, "text", dim=visual.shape[1])
    vl = _labels(visual_labels, visual.shape[0], "visual_labels")
    tl = _labels(text_labels, text.shape[0], "text_labels")
    classes, protos = class_prototypes(text, tl)
    if not bool(torch.isin(vl, classes).all()):
        raise InputError("some visual labels have no text embedding of the same class")
    sims = l2_normalize(visual.double()) @ protos.T
    own = torch.searchsorted(classes, vl)
    matched = sims.gather(1, own[:, None]).squeeze(1)
    mask = torch.ones_like(sims, dtype=torch.bool)
    mask[torch.arange(sims.shape[0]), own] = False
    unmatched = sims[mask]
    stats = {
        "matched_mean": float(matched.mean()),
        "matched_std": float(matched.std(unbiased=False)),
        "matched_min": float(matched.min()),
        "matched_max": float(matched.max()),
        "count": int(matched.numel()),
    }
    if unmatched.numel():
        stats["unmatched_mean"] = float(unmatched.mean())
        stats["margin"] = stats["matched_mean"] - stats["unmatched_mean"]
    return stats


def modality_gap_norm(visual: torch.Tensor, text: torch.Tensor) -> float:
    """|mean(unit visual) - mean(unit text)|: the distance between the two clusters' centres (Liang et al.)."""
    check_embeddings(visual, "visual")
    check_embeddings(text, "text", dim=visual.shape[1])
    return float((l2_normalize(visual.double()).mean(0) - l2_normalize(text.double()).mean(0)).norm())


def within_group_retrieval(queries: torch.Tensor, query_labels: torch.Tensor, keys: torch.Tensor,
                           key_labels: torch.Tensor, groups: dict[int, int]) -> dict[str, float]:
    """Top-1 retrieval where each query chooses only among the classes of its own group.

    ``groups`` maps a class label to its group (e.g. a task to its family). For the `ambiguous` suite this is the
    2-way question a visual prompt must answer: does this held-out demo's goal look like the training goals of
    its own task or of its sibling (whose demos start from the same pixels)?
    """
    check_embeddings(queries, "queries")
    check_embeddings(keys, "keys", dim=queries.shape[1])
    ql = _labels(query_labels, queries.shape[0], "query_labels")
    kl = _labels(key_labels, keys.shape[0], "key_labels")
    classes, protos = class_prototypes(keys, kl)
    missing = sorted({int(c) for c in torch.cat([ql, classes]).tolist()} - set(groups))
    if missing:
        raise InputError(f"labels {missing} have no group in `groups`")
    group_of_class = torch.tensor([groups[int(c)] for c in classes])
    sims = l2_normalize(queries.double()) @ protos.T
    own_group = torch.tensor([groups[int(c)] for c in ql])
    sims = sims.masked_fill(group_of_class[None, :] != own_group[:, None], float("-inf"))
    pred = classes[sims.argmax(dim=1)]
    sizes = torch.bincount(group_of_class)
    return {"top1": float((pred == ql).double().mean()), "count": int(ql.numel()),
            "chance_top1": float((1.0 / sizes[own_group].double()).mean())}
