"""The neighbour graph, and the compiled kernels against their PyTorch compositions."""

from __future__ import annotations

import pytest
import torch
from synthetic import random_team

from cilm_policy.attention import FusedMaskedAttention, NeighbourGraph
from cilm_policy.hamiltonian import ENERGY_EPS, energy_gradient, own_field_velocity
from cilm_policy.kernels import AttentionLayer, FastField
from cilm_policy.observation import neighbour_mask


def random_mask(seed: int, batch: int = 20, n: int = 7, radius: float = 1.5) -> torch.Tensor:
    states, _ = random_team(torch.Generator().manual_seed(seed), batch, n)
    positions = states[..., :2]
    return neighbour_mask(positions[:, None] - positions[:, :, None], radius)


def test_the_graph_lists_exactly_the_masked_tokens_and_their_pairs():
    mask = random_mask(0)
    n = mask.shape[-1]
    graph = NeighbourGraph.from_mask(mask)
    flat = mask.reshape(-1, n)
    assert torch.equal(graph.token, flat.reshape(-1).nonzero().squeeze(1))
    assert torch.equal(graph.observer, graph.token // n)
    assert torch.equal(graph.token[graph.own_token] % n, torch.arange(flat.shape[0]) % n)
    expected = {
        (int(q), int(k))
        for q in range(graph.n_tokens)
        for k in range(graph.n_tokens)
        if graph.observer[q] == graph.observer[k]
    }
    pairs = set(zip(graph.query.tolist(), graph.key.tolist(), strict=True))
    assert pairs == expected and len(pairs) == graph.query.shape[0]
    assert (graph.query[1:] >= graph.query[:-1]).all()
    for token in range(graph.n_tokens):
        span = graph.query[graph.pair_start[token] : graph.pair_start[token + 1]]
        assert (span == token).all() and span.numel() == flat[graph.observer[token]].sum()
    # The tensor-operation construction (used off CPU) gives the same lists.
    on_device = NeighbourGraph.from_mask_on_device(mask)
    for name in ("token", "observer", "own_token", "query", "key", "pair_start"):
        assert torch.equal(getattr(on_device, name), getattr(graph, name)), name


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_compiled_and_pytorch_layers_agree_in_values_and_gradients(dtype):
    graph = NeighbourGraph.from_mask(random_mask(1))
    stacks, width = 3, 8
    units = stacks * width
    network = FusedMaskedAttention(stacks, 5, width, 1, 4).to(dtype)
    generator = torch.Generator().manual_seed(2)
    projected = 2 * torch.randn(graph.n_tokens, 4 * units, generator=generator, dtype=dtype)
    projected.requires_grad_(True)
    upstream = torch.randn(graph.n_tokens, units, generator=generator, dtype=dtype)
    mixed = network.attend(projected[:, : 3 * units], graph)
    reference = torch.tanh(projected[:, 3 * units :] + mixed)
    compiled = AttentionLayer.apply(projected, graph.pair_start, graph.key, stacks, width)
    tolerance = {"rtol": 1e-10, "atol": 1e-10} if dtype == torch.float64 else {"rtol": 1e-4, "atol": 1e-4}
    torch.testing.assert_close(compiled, reference, **tolerance)
    (reference_grad,) = torch.autograd.grad((reference * upstream).sum(), projected)
    (compiled_grad,) = torch.autograd.grad((compiled * upstream).sum(), projected)
    torch.testing.assert_close(compiled_grad, reference_grad, **tolerance)
    assert reference_grad.abs().sum() > 0


def test_the_whole_network_agrees_between_its_two_paths():
    graph = NeighbourGraph.from_mask(random_mask(3, n=6))
    torch.manual_seed(0)
    network = FusedMaskedAttention(3, 5, 8, 3, 16).double()
    tokens = torch.randn(graph.n_tokens, 5, dtype=torch.float64, requires_grad=True)
    compiled = network(tokens, graph)
    reference = network(tokens, graph, twice_differentiable=True)
    torch.testing.assert_close(compiled, reference, rtol=1e-10, atol=1e-10)
    (compiled_grad,) = torch.autograd.grad(compiled.square().sum(), tokens)
    (reference_grad,) = torch.autograd.grad(reference.square().sum(), tokens, create_graph=True)
    torch.testing.assert_close(compiled_grad, reference_grad, rtol=1e-9, atol=1e-10)
    # Only the PyTorch path can be differentiated a second time.
    (second,) = torch.autograd.grad(reference_grad.sum(), tokens)
    assert torch.isfinite(second).all()


def test_the_compiled_fast_field_matches_the_closed_form_and_the_port_hamiltonian_rows():
    graph = NeighbourGraph.from_mask(random_mask(4))
    generator = torch.Generator().manual_seed(5)
    states = torch.randn(graph.n_tokens, 4, generator=generator, dtype=torch.float64, requires_grad=True)
    coefficients = torch.randn(graph.n_tokens, 3, 16, generator=generator, dtype=torch.float64)
    coefficients.requires_grad_(True)
    upstream = torch.randn(graph.own_token.shape[0], 2, generator=generator, dtype=torch.float64)
    gradient = energy_gradient(states, coefficients[:, 0])
    reference = own_field_velocity(gradient, coefficients[:, 1:], graph.observer, graph.own_token)
    compiled = FastField.apply(states, coefficients, graph.observer, graph.own_token, ENERGY_EPS)
    torch.testing.assert_close(compiled, reference, rtol=1e-10, atol=1e-10)
    expected = torch.autograd.grad((reference * upstream).sum(), (states, coefficients))
    got = torch.autograd.grad((compiled * upstream).sum(), (states, coefficients))
    for a, b in zip(got, expected, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-10)
        assert b.abs().sum() > 0
