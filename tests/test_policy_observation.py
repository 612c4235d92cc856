"""The egocentric observation model h_i: neighbours, relative frames, geometry and noise."""

from __future__ import annotations

import pytest
import torch
from synthetic import random_team

from cilm_data.schema import GEOMETRY_NAMES
from cilm_policy.observation import neighbour_mask, observe, passage_features


def test_neighbours_are_within_the_radius_and_include_self():
    generator = torch.Generator().manual_seed(0)
    states, _ = random_team(generator, 20, 8)
    positions = states[..., :2]
    mask = neighbour_mask(positions[:, None] - positions[:, :, None], comm_radius_m=1.2)
    distance = (positions[:, :, None] - positions[:, None]).norm(dim=-1)
    assert torch.equal(mask, distance <= 1.2)
    assert mask.diagonal(dim1=1, dim2=2).all()
    assert 0 < mask.float().mean() < 1


def test_k_nearest_keeps_the_closest_neighbours_counting_self():
    generator = torch.Generator().manual_seed(1)
    states, _ = random_team(generator, 30, 10)
    positions = states[..., :2]
    offsets = positions[:, None] - positions[:, :, None]
    full = neighbour_mask(offsets, comm_radius_m=3.0)
    limited = neighbour_mask(offsets, comm_radius_m=3.0, k_nearest=3)
    assert (limited <= full).all()
    assert limited.diagonal(dim1=1, dim2=2).all()
    assert torch.equal(limited.sum(-1), full.sum(-1).clamp_max(3))
    distance = (positions[:, :, None] - positions[:, None]).norm(dim=-1)
    # Every kept neighbour is at least as close as every dropped one.
    kept = torch.where(limited, distance, -torch.inf).amax(-1)
    dropped = torch.where(full & ~limited, distance, torch.inf).amin(-1)
    assert (kept <= dropped).all()


def test_tokens_are_relative_states_and_the_own_token_is_relative_to_the_goal():
    generator = torch.Generator().manual_seed(2)
    states, goals = random_team(generator, 5, 6)
    obs = observe(states, goals, states.new_zeros(5, 0), comm_radius_m=2.0)
    n = states.shape[1]
    for i in range(n):
        for j in range(n):
            if i == j:
                expected = torch.cat([states[:, i, :2] - goals[:, i], states[:, i, 2:]], -1)
            else:
                expected = states[:, j] - states[:, i]
            expected = torch.where(obs.mask[:, i, j, None], expected, 0.0)
            torch.testing.assert_close(obs.state[:, i, j], expected)
    assert obs.geometry.shape == (5, n, 0)


def test_passage_geometry_is_seen_relative_to_each_robot():
    names = GEOMETRY_NAMES["passage"]
    geometry = torch.zeros(1, len(names))
    geometry[0, names.index("gap_centre_x_m")] = 0.7
    geometry[0, names.index("wall_y_m")] = -0.2
    geometry[0, names.index("gap_width_m")] = 0.5
    geometry[0, names.index("wall_thickness_m")] = 0.1
    positions = torch.tensor([[[0.0, 0.0], [1.0, -1.0]]])
    features = passage_features(geometry, positions)
    torch.testing.assert_close(features[0, 0], torch.tensor([0.7, -0.2, 0.5, 0.1]))
    torch.testing.assert_close(features[0, 1], torch.tensor([-0.3, 0.8, 0.5, 0.1]))
    states = torch.cat([positions, torch.zeros(1, 2, 2)], -1)
    obs = observe(states, torch.zeros(1, 2, 2), geometry, comm_radius_m=1.0)
    torch.testing.assert_close(obs.geometry, features)


def test_unknown_geometry_is_rejected():
    states = torch.zeros(1, 2, 4)
    with pytest.raises(ValueError, match="environment state has 3 values"):
        observe(states, torch.zeros(1, 2, 2), torch.zeros(1, 3), comm_radius_m=1.0)


def test_zero_noise_is_exact_and_seeded_noise_is_reproducible():
    generator = torch.Generator().manual_seed(3)
    states, goals = random_team(generator, 4, 5)
    geometry = states.new_zeros(4, 0)
    clean = observe(states, goals, geometry, 5.0, sigma=0.0, generator=torch.Generator().manual_seed(9))
    again = observe(states, goals, geometry, 5.0, sigma=0.0, generator=torch.Generator().manual_seed(10))
    assert torch.equal(clean.state, again.state)
    noisy = observe(states, goals, geometry, 5.0, sigma=0.1, generator=torch.Generator().manual_seed(9))
    same = observe(states, goals, geometry, 5.0, sigma=0.1, generator=torch.Generator().manual_seed(9))
    other = observe(states, goals, geometry, 5.0, sigma=0.1, generator=torch.Generator().manual_seed(11))
    assert torch.equal(noisy.state, same.state)
    assert not torch.equal(noisy.state, other.state)
    # Noise does not change who is a neighbour: the mask uses the true positions.
    assert torch.equal(noisy.mask, clean.mask)


def test_noise_is_independent_per_observer_and_neighbour():
    sigma = 0.25
    states = torch.zeros(2000, 3, 4)
    states[:, 1, 0] = 0.5
    states[:, 2, 1] = 0.5
    obs = observe(states, torch.zeros(2000, 3, 2), states.new_zeros(2000, 0), 2.0, sigma=sigma)
    clean = observe(states, torch.zeros(2000, 3, 2), states.new_zeros(2000, 0), 2.0)
    noise = obs.state - clean.state
    assert noise.std().item() == pytest.approx(sigma, rel=0.05)
    assert noise.mean().abs().item() < 0.02
    # Robots 0 and 2 both observe robot 1: their errors are different draws, uncorrelated.
    seen_by_0, seen_by_2 = noise[:, 0, 1].flatten(), noise[:, 2, 1].flatten()
    assert not torch.equal(seen_by_0, seen_by_2)
    correlation = torch.corrcoef(torch.stack([seen_by_0, seen_by_2]))[0, 1]
    assert abs(correlation.item()) < 0.05
    # The four components of one observation are independent too.
    components = torch.corrcoef(noise[:, 0, 1].T)
    assert (components - torch.eye(4)).abs().max() < 0.1


def test_moving_one_robot_keeps_the_noise_of_the_other_pairs():
    generator = torch.Generator().manual_seed(4)
    states, goals = random_team(generator, 3, 6)
    moved = states.clone()
    moved[:, 5, :2] += 0.3
    a = observe(
        states, goals, states.new_zeros(3, 0), 10.0, sigma=0.1, generator=torch.Generator().manual_seed(5)
    )
    b = observe(
        moved, goals, states.new_zeros(3, 0), 10.0, sigma=0.1, generator=torch.Generator().manual_seed(5)
    )
    others = torch.ones(6, 6, dtype=torch.bool)
    others[5, :] = False
    others[:, 5] = False
    torch.testing.assert_close(a.state[:, others], b.state[:, others])
    assert not torch.allclose(a.state[:, :5, 5], b.state[:, :5, 5])
