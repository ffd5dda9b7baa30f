"""Exact invariants of collapse and corrupt, checked against independent computations."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import stats as sps

from robomutual.errors import InputError
from robomutual.gap import GapStats, centralize, cosine_noise, delete_dims, gaussian_noise, l2_normalize

shapes = st.tuples(st.integers(1, 24), st.integers(2, 48))
alphas = st.floats(-1.0, 1.0, allow_nan=False)


def _rows(shape: tuple[int, int], seed: int) -> torch.Tensor:
    x = torch.randn(*shape, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
    return x * torch.exp(torch.randn(shape[0], 1, generator=torch.Generator().manual_seed(seed + 1)))  # varied norms


@settings(max_examples=60, deadline=None)
@given(shape=shapes, alpha=alphas, seed=st.integers(0, 10_000))
def test_cosine_noise_has_cosine_exactly_s_and_unit_norm(shape, alpha, seed):
    x = _rows(shape, seed)
    out = cosine_noise(x, alpha, generator=torch.Generator().manual_seed(seed))
    # the cosine must equal s, where s is the generator's first U[0,1) draw per row mapped to [alpha, 1]
    s = alpha + (1 - alpha) * torch.rand(shape[0], generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
    u = x / x.norm(dim=1, keepdim=True)
    cos = (out * u).sum(dim=1) / out.norm(dim=1)
    torch.testing.assert_close(out.norm(dim=1), torch.ones(shape[0], dtype=torch.float64), atol=1e-12, rtol=0)
    torch.testing.assert_close(cos, s, atol=1e-10, rtol=0)
    assert bool((cos >= alpha - 1e-10).all()) and bool((cos <= 1 + 1e-10).all())


def test_cosine_noise_s_is_uniform_on_alpha_to_one():
    alpha = 0.2
    x = torch.randn(4000, 64, generator=torch.Generator().manual_seed(0))
    out = cosine_noise(x, alpha, generator=torch.Generator().manual_seed(1))
    cos = (l2_normalize(out.double()) * l2_normalize(x.double())).sum(1).numpy()
    assert cos.min() >= alpha - 1e-5 and cos.max() <= 1 + 1e-5
    assert cos.min() < alpha + 0.01 and cos.max() > 1 - 0.01  # covers the whole interval
    # Kolmogorov-Smirnov against U[alpha, 1]; fixed seeds, so this cannot flake
    assert sps.kstest(cos, "uniform", args=(alpha, 1 - alpha)).pvalue > 1e-3


def test_cosine_noise_rows_are_independent_of_each_other():
    x = torch.randn(10, 16, generator=torch.Generator().manual_seed(0))
    y = x.clone()
    y[3] = torch.randn(16)  # changing one row must leave every other row's output unchanged
    a = cosine_noise(x, 0.2, generator=torch.Generator().manual_seed(5))
    b = cosine_noise(y, 0.2, generator=torch.Generator().manual_seed(5))
    others = torch.arange(10) != 3
    torch.testing.assert_close(a[others], b[others], atol=0, rtol=0)
    assert not torch.allclose(a[3], b[3])


def test_cosine_noise_draws_a_fresh_direction_per_row():
    x = torch.ones(200, 32)  # identical rows
    out = cosine_noise(x, 0.2, generator=torch.Generator().manual_seed(0))
    u = l2_normalize(x)
    residual = l2_normalize(out - (out * u).sum(1, keepdim=True) * u)  # the orthogonal part's direction
    off_diag = (residual @ residual.T)[~torch.eye(200, dtype=torch.bool)]
    assert off_diag.abs().max() < 0.9  # no two rows share a direction
    assert abs(float(off_diag.mean())) < 0.05  # directions are spread, not clustered


def test_cosine_noise_alpha_one_is_identity_and_seed_reproduces():
    x = torch.randn(5, 8)
    torch.testing.assert_close(cosine_noise(x, 1.0), l2_normalize(x))
    a = cosine_noise(x, 0.2, generator=torch.Generator().manual_seed(3))
    b = cosine_noise(x, 0.2, generator=torch.Generator().manual_seed(3))
    assert torch.equal(a, b)
    assert a.dtype == x.dtype


@pytest.mark.parametrize("alpha", [1.5, -1.01, float("nan"), "0.2", True])
def test_cosine_noise_rejects_bad_alpha(alpha):
    with pytest.raises(InputError, match="alpha"):
        cosine_noise(torch.randn(2, 4), alpha)


def test_cosine_noise_rejects_zero_rows_and_one_dimension():
    x = torch.randn(3, 4)
    x[1] = 0
    with pytest.raises(InputError, match="row 1 is all zeros"):
        cosine_noise(x)
    with pytest.raises(InputError, match="dimension >= 2"):
        cosine_noise(torch.randn(3, 1))


@settings(max_examples=30, deadline=None)
@given(shape=shapes, std=st.floats(0.0, 2.0), seed=st.integers(0, 10_000))
def test_gaussian_noise_matches_formula(shape, std, seed):
    x = _rows(shape, seed)
    out = gaussian_noise(x, std, generator=torch.Generator().manual_seed(seed))
    noise = torch.randn(shape, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
    expected = (x + std * noise) / (x + std * noise).norm(dim=1, keepdim=True)
    torch.testing.assert_close(out, expected, atol=1e-12, rtol=0)


def test_gaussian_noise_is_independent_per_row():
    # the official code adds ONE noise vector to the whole batch; identical rows would stay identical
    x = l2_normalize(torch.ones(64, 16))
    out = gaussian_noise(x, 0.5, generator=torch.Generator().manual_seed(0))
    delta = out - x
    assert torch.cdist(delta, delta)[~torch.eye(64, dtype=torch.bool)].min() > 1e-3


@pytest.mark.parametrize("std", [-0.1, float("inf"), float("nan")])
def test_gaussian_noise_rejects_bad_std(std):
    with pytest.raises(InputError, match="std"):
        gaussian_noise(torch.randn(2, 4), std)


@settings(max_examples=40, deadline=None)
@given(shape=shapes, seed=st.integers(0, 10_000))
def test_centralized_means_are_zero(shape, seed):
    x = _rows(shape, seed) + 5.0
    out = centralize(x, x.mean(dim=0))
    torch.testing.assert_close(out.mean(dim=0), torch.zeros(shape[1], dtype=torch.float64), atol=1e-10, rtol=0)


@settings(max_examples=40, deadline=None)
@given(n=st.integers(1, 20), dim=st.integers(2, 40), data=st.data())
def test_delete_removes_exactly_the_top_k_gap_dims(n, dim, data):
    k = data.draw(st.integers(0, dim - 1))
    seed = data.draw(st.integers(0, 10_000))
    g = torch.Generator().manual_seed(seed)
    visual, text = torch.randn(n, dim, generator=g), torch.randn(n + 3, dim, generator=g) + torch.randn(dim, generator=g)
    stats = GapStats.fit(visual, text)
    top = stats.top_gap_dims(k)
    gap = np.abs(visual.double().mean(0).numpy() - text.double().mean(0).numpy())
    assert set(top.tolist()) == set(np.argsort(-gap, kind="stable")[:k].tolist())
    kept = delete_dims(visual, top)
    expected_cols = [j for j in range(dim) if j not in set(top.tolist())]
    assert torch.equal(kept, visual[:, expected_cols])


def test_delete_rejects_bad_indices():
    x = torch.randn(3, 5)
    with pytest.raises(InputError, match="at least one must remain"):
        delete_dims(x, list(range(5)))
    with pytest.raises(InputError, match=r"\[0, 5\)"):
        delete_dims(x, [7])
    with pytest.raises(InputError, match="duplicates"):
        delete_dims(x, [1, 1])


@pytest.mark.parametrize(
    ("x", "match"),
    [
        (torch.zeros(0, 4), "empty"),
        (torch.tensor([[1.0, float("nan")]]), "NaN or inf"),
        (torch.tensor([[1.0, float("inf")]]), "NaN or inf"),
        (torch.ones(4), r"shape \(N, D\)"),
        (torch.ones(2, 3, dtype=torch.long), "floating"),
    ],
)
def test_operations_reject_bad_embeddings(x, match):
    for op in (lambda t: cosine_noise(t), lambda t: gaussian_noise(t, 0.1), lambda t: centralize(t, torch.zeros(2))):
        with pytest.raises(InputError, match=match):
            op(x)


def test_centralize_rejects_mean_of_other_dimension():
    with pytest.raises(ValueError, match="dimension 3 but the embeddings have dimension 4"):
        centralize(torch.randn(2, 4), torch.zeros(3))


def test_memory_projection_matches_a_loop_over_the_softmax_weights():
    from robomutual.gap.ops import memory_projection

    g = torch.Generator().manual_seed(0)
    queries = l2_normalize(torch.randn(3, 6, generator=g, dtype=torch.float64))
    keys = l2_normalize(torch.randn(5, 6, generator=g, dtype=torch.float64))
    values = l2_normalize(torch.randn(5, 4, generator=g, dtype=torch.float64))
    out = memory_projection(queries, keys, values, 0.3)
    for i in range(3):
        scores = np.array([float(queries[i] @ keys[j]) / 0.3 for j in range(5)])
        weights = np.exp(scores - scores.max()) / np.exp(scores - scores.max()).sum()
        mix = sum(w * values[j].numpy() for j, w in enumerate(weights))
        np.testing.assert_allclose(out[i].numpy(), mix / np.linalg.norm(mix), atol=1e-12)


def test_memory_projection_at_a_low_temperature_is_the_nearest_rows_value():
    from robomutual.gap.ops import memory_projection

    g = torch.Generator().manual_seed(1)
    keys = l2_normalize(torch.randn(8, 5, generator=g))
    values = l2_normalize(torch.randn(8, 5, generator=g))
    queries = l2_normalize(keys[[6, 2]] + 0.01 * torch.randn(2, 5, generator=g))
    torch.testing.assert_close(memory_projection(queries, keys, values, 1e-4), values[[6, 2]])
    with pytest.raises(InputError, match="temperature"):
        memory_projection(queries, keys, values, 0.0)
    with pytest.raises(InputError, match="pair row by row"):
        memory_projection(queries, keys, values[:7], 0.1)
