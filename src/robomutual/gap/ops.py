"""The training-free modality-gap operations of Robo-MUTUAL (collapse and corrupt).

Collapse removes the constant offset between the visual and the text embedding clusters, either by
subtracting each modality's mean (``centralize``) or by dropping the dimensions where the two means differ
most (``delete_dims``). Corrupt augments a collapsed embedding during policy training so that the policy
also accepts nearby embeddings, such as the other modality's embedding of the same task.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from robomutual.errors import InputError
from robomutual.gap.checks import check_alpha, check_std
from robomutual.tensor_checks import check_embeddings, check_vector


def l2_normalize(x: torch.Tensor, eps: float = 1e-12) -> torch.Tensor:
    """Rows scaled to unit L2 norm (an all-zero row stays zero)."""
    return F.normalize(x, p=2.0, dim=-1, eps=eps)


def centralize(x: torch.Tensor, mean: torch.Tensor) -> torch.Tensor:
    """Subtract a modality's mean embedding from every row of ``x`` (N, D)."""
    check_embeddings(x, "x")
    check_vector(mean, "mean", x.shape[1])
    return x - mean.to(dtype=x.dtype, device=x.device)


def check_delete_indices(indices: torch.Tensor | list[int], dim: int) -> torch.Tensor:
    """Indices to delete as a sorted LongTensor, checked to be unique, in range and fewer than ``dim``."""
    idx = torch.as_tensor(indices, dtype=torch.long).flatten()
    if idx.numel() >= dim:
        raise InputError(
            f"cannot delete {idx.numel()} of {dim} dimensions: at least one must remain; choose k < {dim}"
        )
    if idx.numel() and (int(idx.min()) < 0 or int(idx.max()) >= dim):
        raise InputError(f"dimension indices must lie in [0, {dim}), got min {int(idx.min())}, max {int(idx.max())}")
    if torch.unique(idx).numel() != idx.numel():
        raise InputError(f"dimension indices to delete contain duplicates: {idx.tolist()}")
    return torch.sort(idx).values


def delete_dims(x: torch.Tensor, indices: torch.Tensor | list[int]) -> torch.Tensor:
    """Drop the columns ``indices`` of ``x`` (N, D); the remaining columns keep their order."""
    check_embeddings(x, "x")
    idx = check_delete_indices(indices, x.shape[1])
    keep = torch.ones(x.shape[1], dtype=torch.bool)
    keep[idx] = False
    return x[:, keep.to(x.device)]


def _orthogonal_unit(u: torch.Tensor, raw: torch.Tensor) -> torch.Tensor:
    """Unit vectors orthogonal to the unit rows ``u``, from random rows ``raw`` (two Gram-Schmidt passes).

    The second pass removes the residual component left by rounding in the first, so that the cosine of
    the final output with ``u`` equals the drawn ``s`` to float precision.
    """
    r = raw
    for _ in range(2):
        r = r - (r * u).sum(dim=1, keepdim=True) * u
    return l2_normalize(r)


def cosine_noise(x: torch.Tensor, alpha: float = 0.2, generator: torch.Generator | None = None) -> torch.Tensor:
    """Cosine-similarity noise: unit rows whose cosine with the normalised input row is exactly ``s``.

    For every row independently, ``s ~ U[alpha, 1]`` and ``r`` is a fresh random unit direction orthogonal
    to ``u = x / |x|``; the output is ``s * u + sqrt(1 - s^2) * r``. The random draws do not depend on the
    values of ``x``, so a row's output depends only on that row and the generator state.
    """
    check_embeddings(x, "x")
    alpha = check_alpha(alpha)
    n, d = x.shape
    if d < 2:
        raise InputError(f"cosine noise needs dimension >= 2 to find an orthogonal direction, got {d}")
    norms = x.norm(dim=1)
    if bool((norms == 0).any()):
        row = int((norms == 0).nonzero()[0])
        raise InputError(f"x row {row} is all zeros and has no direction to perturb; drop zero embeddings first")
    # Draw in float64 on the CPU generator's device so results are reproducible and the cosine is exact.
    device = generator.device if generator is not None else torch.device("cpu")
    s = torch.rand(n, 1, generator=generator, dtype=torch.float64, device=device)
    s = alpha + (1.0 - alpha) * s
    raw = torch.randn(n, d, generator=generator, dtype=torch.float64, device=device)
    u = l2_normalize(x.detach().to(dtype=torch.float64, device=device))
    r = _orthogonal_unit(u, raw.to(u.device))
    out = s * u + torch.sqrt(torch.clamp(1.0 - s * s, min=0.0)) * r
    return out.to(dtype=x.dtype, device=x.device)


def gaussian_noise(x: torch.Tensor, std: float, generator: torch.Generator | None = None) -> torch.Tensor:
    """Add independent N(0, std^2) noise to every row and dimension of ``x``, then L2-normalise.

    Unlike the official code, which draws one noise vector for the whole batch, each row gets its own.
    Callers normally pass unit-norm rows so that ``std`` is relative to the embedding's length.
    """
    check_embeddings(x, "x")
    std = check_std(std)
    device = generator.device if generator is not None else torch.device("cpu")
    noise = torch.randn(x.shape, generator=generator, dtype=torch.float64, device=device)
    out = x.detach().to(dtype=torch.float64, device=device) + std * noise
    return l2_normalize(out).to(dtype=x.dtype, device=x.device)


def memory_projection(queries: torch.Tensor, keys: torch.Tensor, values: torch.Tensor,
                      temperature: float) -> torch.Tensor:
    """Each unit query row as the unit-normalised mix of ``values`` weighted by softmax(query . keys / temperature).

    The projection of DeCap (Li et al., ICLR 2023, "Decoding CLIP Latents for Zero-Shot Captioning via Text-Only
    Training"): an embedding of one modality is replaced by a convex combination of a memory of embeddings that a
    model was trained on, so that it arrives inside the training distribution instead of across the modality gap.
    With ``keys`` = ``values`` (the memory itself) the weights come from cross-modal cosines; with ``keys`` the
    same memory rows' embeddings in the query's modality, from same-modality cosines.
    """
    check_embeddings(queries, "queries")
    check_embeddings(keys, "keys", dim=queries.shape[1])
    check_embeddings(values, "values")
    if keys.shape[0] != values.shape[0]:
        raise InputError(f"keys ({keys.shape[0]} rows) and values ({values.shape[0]} rows) must pair row by row")
    if not float(temperature) > 0.0:
        raise InputError(f"temperature={temperature!r} must be > 0 (smaller: closer to the nearest memory row)")
    weights = torch.softmax(queries @ keys.T / float(temperature), dim=-1)
    return l2_normalize(weights @ values)
