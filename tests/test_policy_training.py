"""A short curriculum training run with a plain loop clearly beats the untrained policy."""

from __future__ import annotations

import pytest
import torch
from synthetic import make_navigation_episodes, team_features

from cilm_data.episode import EpisodeBatch
from cilm_data.sampling import WindowSampler
from cilm_policy import LEMURSConfig, LEMURSPolicy


def full_horizon_loss(policy: LEMURSPolicy, episodes: EpisodeBatch) -> float:
    """The loss of rollouts from frame 0 over whole episodes (the paper's validation)."""
    with torch.no_grad():
        loss, _ = policy.loss_on_window(
            episodes.states, episodes.goals, episodes.geometry, episodes.states.shape[1] - 1
        )
    return loss.item()


@pytest.fixture
def one_thread():
    """LEMURS is thousands of tiny operations: a second thread only adds contention on 2 cores."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def test_curriculum_training_reduces_the_full_horizon_validation_loss(one_thread):
    torch.set_flush_denormal(True)
    n_robots, n_frames, steps = 4, 30, 100
    episodes = make_navigation_episodes(60, n_robots, n_frames, seed=3)
    train, val = EpisodeBatch.from_episodes(episodes[:50]), EpisodeBatch.from_episodes(episodes[50:])
    torch.manual_seed(0)
    config = LEMURSConfig(device="cpu", k_start=5, c_n=4, k_max=n_frames - 1, **team_features(n_robots))
    policy = LEMURSPolicy(config)
    untrained = full_horizon_loss(policy, val)
    optimizer = config.get_optimizer_preset().build(policy.get_optim_params())
    sampler = WindowSampler(train, torch.Generator().manual_seed(0), replacement=True)
    horizons = []
    for _ in range(steps):
        horizons.append(policy.current_horizon)
        window = sampler.sample(32, policy.current_horizon)
        loss, _ = policy.loss_on_window(window.states, window.goals, window.geometry, policy.current_horizon)
        optimizer.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), config.optimizer_grad_clip_norm)
        optimizer.step()
        policy.update()
    assert horizons[0] == 5 and horizons[-1] == n_frames - 1
    trained = full_horizon_loss(policy, val)
    assert trained < 0.5 * untrained, (trained, untrained)
