"""The neighbour graph, and the compiled policy step against its PyTorch composition."""

from __future__ import annotations

import pytest
import torch
from synthetic import random_team, team_features

from cilm_policy import LEMURSConfig, LEMURSPolicy
from cilm_policy.attention import NeighbourGraph
from cilm_policy.hamiltonian import own_field_velocity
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


def reference_velocity(policy: LEMURSPolicy, states, goals, geometry, seed: int) -> torch.Tensor:
    """The ``fast`` policy's own-row velocity ``(B, n, 2)`` as PyTorch operations."""
    observation = policy.observe(states, goals, geometry, generator=torch.Generator().manual_seed(seed))
    graph = NeighbourGraph.from_mask(observation.mask)
    token_states = policy.energy_states(observation).reshape(-1, 4).index_select(0, graph.token)
    gradient, coefficients = policy.energy_gradient(token_states, observation, graph)
    velocity = own_field_velocity(gradient, coefficients[:, 1:], graph.observer, graph.own_token)
    return velocity.view(*states.shape[:2], 2)


@pytest.mark.parametrize(
    ("dtype", "geometry_dim", "sigma", "k_nearest"),
    [
        (torch.float64, 0, 0.0, None),
        (torch.float64, 0, 0.2, None),
        (torch.float64, 4, 0.2, None),
        (torch.float64, 0, 0.0, 2),
        (torch.float32, 4, 0.1, 3),
    ],
)
def test_the_compiled_step_matches_the_pytorch_composition(dtype, geometry_dim, sigma, k_nearest):
    torch.manual_seed(0)
    features = team_features(7, geometry_dim)
    config = LEMURSConfig(
        device="cpu", comm_radius_m=1.5, obs_noise_sigma=sigma, k_nearest=k_nearest, **features
    )
    policy = LEMURSPolicy(config).to(dtype)
    generator = torch.Generator().manual_seed(1)
    states, goals = random_team(generator, 20, 7, dtype)
    geometry = torch.rand(20, geometry_dim, generator=generator, dtype=dtype) if geometry_dim else None
    inputs = [tensor.requires_grad_(True) for tensor in (states, goals, geometry) if tensor is not None]
    upstream = torch.randn(20, 7, 2, generator=generator, dtype=dtype)
    compiled = policy.actions(states, goals, geometry, generator=torch.Generator().manual_seed(2))
    reference = policy.physics.accel_limit_mps2 * reference_velocity(policy, states, goals, geometry, seed=2)
    tolerance = {"rtol": 1e-9, "atol": 1e-10} if dtype == torch.float64 else {"rtol": 1e-4, "atol": 1e-5}
    torch.testing.assert_close(compiled, reference, **tolerance)
    assert reference.abs().max() > 0.1
    wrt = [*inputs, *policy.parameters()]
    expected = torch.autograd.grad((reference * upstream).sum(), wrt)
    got = torch.autograd.grad((compiled * upstream).sum(), wrt)
    for got_grad, expected_grad in zip(got, expected, strict=True):
        torch.testing.assert_close(got_grad, expected_grad, **tolerance)
        assert expected_grad.abs().sum() > 0


def test_a_training_rollout_records_one_graph_node_per_step():
    torch.manual_seed(0)
    policy = LEMURSPolicy(LEMURSConfig(device="cpu", **team_features(5)))
    states, goals = random_team(torch.Generator().manual_seed(3), 4, 5)
    trajectory = policy.rollout(states, goals, None, steps=6, grad=True)
    steps, node = 0, trajectory.grad_fn
    seen, frontier = set(), [node]
    while frontier:
        node = frontier.pop()
        if node is None or node in seen:
            continue
        seen.add(node)
        steps += type(node).__name__ == "FastPolicyStepBackward"
        frontier += [next_node for next_node, _ in node.next_functions]
    assert steps == 6
