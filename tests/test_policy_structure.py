"""The port-Hamiltonian structure: H >= 0, R PSD and local, J skew, and the two energy gradients."""

from __future__ import annotations

import pytest
import torch
from synthetic import random_team, team_features

from cilm_data.schema import GEOMETRY_NAMES
from cilm_policy import LEMURSConfig, LEMURSPolicy
from cilm_policy.attention import NeighbourGraph
from cilm_policy.hamiltonian import energy_gradient, token_energy


def make_policy(n: int = 6, seed: int = 0, geometry_dim: int = 0, **overrides) -> LEMURSPolicy:
    torch.manual_seed(seed)
    config = LEMURSConfig(device="cpu", comm_radius_m=1.5, **team_features(n, geometry_dim), **overrides)
    return LEMURSPolicy(config).double()


def random_observation(policy: LEMURSPolicy, seed: int, batch: int = 16, sigma: float = 0.0):
    generator = torch.Generator().manual_seed(seed)
    states, goals = random_team(generator, batch, policy.config.n_robots, torch.float64)
    return policy.observe(states, goals, sigma=sigma, generator=generator), states, goals


@pytest.mark.parametrize("mode", ["fast", "exact"])
def test_energy_is_non_negative_dissipation_psd_and_interconnection_skew(mode):
    policy = make_policy(energy_gradient=mode)
    for seed in range(3):
        observation, _, _ = random_observation(policy, seed, sigma=0.1)
        structure = policy.structure(observation)
        assert (structure.energy >= 0).all()
        assert (structure.energy > 0).any()
        r, j = structure.dissipation, structure.interconnection
        torch.testing.assert_close(r, r.transpose(-1, -2))
        assert torch.linalg.eigvalsh(r).min() > -1e-9
        torch.testing.assert_close(j, -j.transpose(-1, -2))
        assert j.abs().max() > 0 and r.abs().max() > 0


def test_dissipation_and_interconnection_only_couple_neighbours():
    policy = make_policy()
    observation, _, _ = random_observation(policy, 4)
    structure = policy.structure(observation)
    outside = ~observation.mask.repeat_interleave(4, dim=-1)
    assert outside.any()
    for matrix in (structure.dissipation, structure.interconnection):
        assert matrix[outside[..., :, None].expand_as(matrix)].abs().max() == 0
        assert matrix[outside[..., None, :].expand_as(matrix)].abs().max() == 0


@pytest.mark.parametrize("mode", ["fast", "exact"])
def test_actions_are_the_velocity_part_of_the_own_row_of_the_field(mode):
    policy = make_policy(energy_gradient=mode, geometry_dim=len(GEOMETRY_NAMES["passage"]))
    generator = torch.Generator().manual_seed(5)
    states, goals = random_team(generator, 8, 6, torch.float64)
    geometry = torch.tensor([[0.3, 0.0, 0.5, 0.1]], dtype=torch.float64).expand(8, -1)
    observation = policy.observe(states, goals, geometry)
    field = policy.structure(observation).field.unflatten(-1, (6, 4))
    own_velocity = field.diagonal(dim1=1, dim2=2).transpose(1, 2)[..., 2:]
    actions = policy.actions(states, goals, geometry)
    torch.testing.assert_close(actions, policy.physics.accel_limit_mps2 * own_velocity)


def test_fast_gradient_is_the_gradient_with_the_coefficient_input_detached():
    policy = make_policy()
    observation, _, _ = random_observation(policy, 6, sigma=0.1)
    graph = NeighbourGraph.from_mask(observation.mask)
    states = policy.energy_states(observation).reshape(-1, 4).index_select(0, graph.token)
    states = states.detach().requires_grad_(True)
    coefficients = policy.token_coefficients(states.detach(), observation, graph)
    total = token_energy(states, coefficients[:, 0]).sum()
    (autograd,) = torch.autograd.grad(total, states)
    closed_form = energy_gradient(states, coefficients[:, 0])
    torch.testing.assert_close(closed_form, autograd, rtol=1e-6, atol=1e-6)


def test_exact_gradient_matches_finite_differences_of_the_energy():
    policy = make_policy(energy_gradient="exact")
    observation, _, _ = random_observation(policy, 7, batch=2)
    graph = NeighbourGraph.from_mask(observation.mask)
    states = policy.energy_states(observation).reshape(-1, 4).index_select(0, graph.token)
    gradient, _ = policy.energy_gradient(states, observation, graph)

    def total_energy(token_states: torch.Tensor) -> torch.Tensor:
        coefficients = policy.token_coefficients(token_states, observation, graph)
        return token_energy(token_states, coefficients[:, 0]).sum()

    step = 1e-6
    numeric = torch.zeros_like(states)
    for index in range(states.numel()):
        delta = torch.zeros_like(states).view(-1)
        delta[index] = step
        delta = delta.view_as(states)
        numeric.view(-1)[index] = (total_energy(states + delta) - total_energy(states - delta)) / (2 * step)
    torch.testing.assert_close(gradient, numeric, rtol=1e-5, atol=1e-7)


def test_fast_and_exact_fields_differ_moderately_on_random_inputs():
    """The fast field drops the attention's dependence on s from grad H: a different, close model.

    On random inputs of a freshly initialised policy the two actions differ by about 20 % (relative
    norm over a batch); the bound guards against either path being broken.
    """
    differences = []
    for seed in range(3):
        policy = make_policy(seed=seed)
        generator = torch.Generator().manual_seed(seed)
        states, goals = random_team(generator, 50, 6, torch.float64)
        fast = policy.actions(states, goals)
        policy.config.energy_gradient = "exact"
        exact = policy.actions(states, goals)
        differences.append(((fast - exact).norm() / exact.norm()).item())
    assert all(0.01 < difference < 0.5 for difference in differences), differences


def test_exact_mode_trains_through_the_double_backward():
    policy = make_policy(energy_gradient="exact")
    generator = torch.Generator().manual_seed(8)
    states, goals = random_team(generator, 4, 6, torch.float64)
    window = policy.rollout(states, goals, None, 3)
    loss, _ = policy.loss_on_window(window + 0.01, goals, None, horizon=3)
    loss.backward()
    gradients = [p.grad for p in policy.parameters()]
    assert all(g is not None and torch.isfinite(g).all() for g in gradients)
    assert sum(g.abs().sum() for g in gradients) > 0
