"""The distributed invariants: locality, relabelling, any team size, noise, padded frames."""

from __future__ import annotations

import pytest
import torch
from synthetic import random_team, team_features

from cilm_policy import LEMURSConfig, LEMURSPolicy


def make_policy(n: int = 6, **overrides) -> LEMURSPolicy:
    torch.manual_seed(0)
    return LEMURSPolicy(LEMURSConfig(device="cpu", **team_features(n), **overrides))


@pytest.mark.parametrize("mode", ["fast", "exact"])
def test_moving_a_robot_outside_the_radius_does_not_change_the_action(mode):
    policy = make_policy(comm_radius_m=1.0, energy_gradient=mode)
    states = torch.tensor(
        [[[0.0, 0.0, 0.1, 0.0], [0.6, 0.2, 0.0, -0.2], [-0.3, 0.7, 0.2, 0.1], [2.0, 2.0, 0.0, 0.0]]]
    ).repeat(3, 1, 1)
    goals = torch.tensor([[[1.0, 1.0], [-1.0, 0.5], [0.5, -1.5], [-2.0, -2.0]]]).repeat(3, 1, 1)
    moved = states.clone()
    moved[0, 3] = torch.tensor([1.5, -1.2, 0.9, 0.3])
    moved[1, 3] = torch.tensor([-2.2, 1.9, -0.5, -0.5])
    moved[2, 3] = torch.tensor([0.0, 1.2, 0.0, 0.0])
    # Robot 3 stays more than 1 m from robot 0 in every sample.
    assert ((moved[:, 3, :2] - moved[:, 0, :2]).norm(dim=-1) > 1.0).all()
    for sigma in (0.0, 0.2):
        before = policy.actions(states, goals, sigma=sigma, generator=torch.Generator().manual_seed(1))
        after = policy.actions(moved, goals, sigma=sigma, generator=torch.Generator().manual_seed(1))
        torch.testing.assert_close(after[:, 0], before[:, 0], rtol=1e-6, atol=1e-6)
        # Robot 3's own action does change, so the comparison is not vacuous.
        assert not torch.allclose(after[:, 3], before[:, 3])
    # Moving robot 3 inside the radius of robot 0 changes robot 0's action.
    inside = states.clone()
    inside[:, 3] = torch.tensor([0.5, -0.5, 0.0, 0.0])
    assert not torch.allclose(policy.actions(inside, goals)[:, 0], policy.actions(states, goals)[:, 0])


def test_relabelling_robots_permutes_the_actions():
    policy = make_policy(comm_radius_m=1.5)
    generator = torch.Generator().manual_seed(2)
    states, goals = random_team(generator, 10, 6)
    permutation = torch.randperm(6, generator=generator)
    actions = policy.actions(states, goals)
    relabelled = policy.actions(states[:, permutation], goals[:, permutation])
    torch.testing.assert_close(relabelled, actions[:, permutation], rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("n", [1, 12, 48])
def test_a_policy_built_for_six_robots_runs_on_other_team_sizes(n):
    policy = make_policy(6)
    generator = torch.Generator().manual_seed(n)
    states, goals = random_team(generator, 3, n)
    trajectory = policy.rollout(states, goals, None, steps=4, sigma=0.1, generator=generator)
    assert trajectory.shape == (3, 5, n, 4)
    assert torch.isfinite(trajectory).all()
    assert not torch.equal(trajectory[:, -1], trajectory[:, 0])


def test_sigma_zero_is_deterministic_and_noise_changes_the_rollout():
    policy = make_policy(obs_noise_sigma=0.1)
    generator = torch.Generator().manual_seed(3)
    states, goals = random_team(generator, 4, 6)
    clean = [policy.rollout(states, goals, None, 5, sigma=0.0) for _ in range(2)]
    assert torch.equal(clean[0], clean[1])
    noisy = [
        policy.rollout(states, goals, None, 5, generator=torch.Generator().manual_seed(s)) for s in (1, 1, 2)
    ]
    assert torch.equal(noisy[0], noisy[1])
    assert not torch.equal(noisy[0], noisy[2])
    assert not torch.equal(noisy[0], clean[0])


def test_actions_are_differentiable_with_respect_to_the_state():
    policy = make_policy()
    generator = torch.Generator().manual_seed(4)
    states, goals = random_team(generator, 4, 6)
    states.requires_grad_(True)
    (gradient,) = torch.autograd.grad(policy.actions(states, goals).square().sum(), states)
    assert gradient.abs().sum() > 0


def test_the_loss_ignores_padded_frames():
    policy = make_policy()
    generator = torch.Generator().manual_seed(5)
    states, goals = random_team(generator, 6, 6)
    window = policy.rollout(states, goals, None, steps=8) + 0.05 * torch.randn(
        6, 9, 6, 4, generator=generator
    )
    pad = torch.zeros(6, 9, dtype=torch.bool)
    pad[0, 5:] = True
    pad[3, 2:] = True
    loss, metrics = policy.loss_on_window(window, goals, None, horizon=8, pad=pad)
    garbage = window.clone()
    garbage[pad] = 100.0
    loss_garbage, _ = policy.loss_on_window(garbage, goals, None, horizon=8, pad=pad)
    torch.testing.assert_close(loss_garbage, loss)
    unpadded, _ = policy.loss_on_window(garbage, goals, None, horizon=8)
    assert unpadded > 10 * loss
    assert metrics["horizon"] == 8
    assert metrics["loss_pos"] + metrics["loss_vel"] == pytest.approx(loss.item(), rel=1e-5)
    # Each window is normalised by its own number of valid steps, then windows are averaged.
    predicted = policy.rollout(window[:, 0], goals, None, steps=8)[:, 1:]
    per_step = (predicted - window[:, 1:]).square().sum((-1, -2)) / (4 * 6)
    valid = ~pad[:, 1:]
    expected = ((per_step * valid).sum(1) / valid.sum(1)).mean()
    torch.testing.assert_close(loss, expected, rtol=1e-5, atol=1e-8)


def test_a_fully_padded_window_does_not_count():
    policy = make_policy()
    generator = torch.Generator().manual_seed(6)
    states, goals = random_team(generator, 3, 6)
    window = policy.rollout(states, goals, None, steps=4) + 0.05
    pad = torch.zeros(3, 5, dtype=torch.bool)
    pad[1, 1:] = True
    loss, _ = policy.loss_on_window(window, goals, None, horizon=4, pad=pad)
    keep = torch.tensor([0, 2])
    loss_kept, _ = policy.loss_on_window(window[keep], goals[keep], None, horizon=4)
    torch.testing.assert_close(loss, loss_kept)
