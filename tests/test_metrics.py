"""The paper's metrics on hand-checkable trajectories, and Fréchet against similaritymeasures."""

from __future__ import annotations

import numpy as np
import pytest
import similaritymeasures
import torch

from cilm_policy.metrics import (
    METRIC_NAMES,
    episode_metrics,
    episode_outcomes,
    frechet_distance,
    frechet_distances,
    trajectory_metrics,
)


def random_walk(rng: np.random.Generator, points: int, dim: int = 2) -> np.ndarray:
    return rng.normal(scale=0.1, size=(points, dim)).cumsum(axis=0)


def random_states(rng: np.random.Generator, episodes: int, frames: int, robots: int) -> np.ndarray:
    positions = rng.uniform(-2, 2, size=(episodes, 1, robots, 2)) + rng.normal(
        scale=0.05, size=(episodes, frames, robots, 2)
    ).cumsum(axis=1)
    velocities = rng.normal(scale=0.3, size=(episodes, frames, robots, 2))
    return np.concatenate([positions, velocities], axis=-1)


@pytest.mark.parametrize(("k", "m"), [(1, 1), (1, 9), (9, 1), (5, 3), (40, 65), (150, 120)])
def test_frechet_matches_similaritymeasures(k: int, m: int) -> None:
    rng = np.random.default_rng(k * 1000 + m)
    for _ in range(5):
        a, b = random_walk(rng, k), random_walk(rng, m)
        assert frechet_distance(a, b) == pytest.approx(similaritymeasures.frechet_dist(a, b), abs=1e-6)


def test_frechet_batch_matches_pairs_and_reference() -> None:
    rng = np.random.default_rng(1)
    a = np.stack([random_walk(rng, 60) for _ in range(8)])
    b = np.stack([random_walk(rng, 45) for _ in range(8)])
    batched = frechet_distances(torch.from_numpy(a).float(), torch.from_numpy(b).float())
    assert batched.shape == (8,)
    reference = [
        similaritymeasures.frechet_dist(a[p].astype(np.float32), b[p].astype(np.float32)) for p in range(8)
    ]
    np.testing.assert_allclose(batched, reference, atol=1e-6)
    assert batched[3] == frechet_distance(a[3].astype(np.float32), b[3].astype(np.float32))


def test_frechet_of_a_translated_path_is_the_translation() -> None:
    path = random_walk(np.random.default_rng(2), 50)
    shift = np.array([0.3, -0.4])
    assert frechet_distance(path, path) == 0.0
    assert frechet_distance(path, path + shift) == pytest.approx(0.5, abs=1e-12)
    assert frechet_distance(path + shift, path) == frechet_distance(path, path + shift)


def test_frechet_rejects_bad_paths() -> None:
    with pytest.raises(ValueError, match="same number of paths and the same point dimension"):
        frechet_distance(np.zeros((4, 2)), np.zeros((4, 3)))
    with pytest.raises(ValueError, match="at least one point"):
        frechet_distance(np.zeros((0, 2)), np.zeros((4, 2)))
    with pytest.raises(ValueError, match="NaN"):
        frechet_distance(np.full((3, 2), np.nan), np.zeros((4, 2)))
    with pytest.raises(ValueError, match=r"\(P, K, D\)"):
        frechet_distances(np.zeros((4, 2)), np.zeros((4, 2)))
    with pytest.raises(ValueError, match="do not pair up"):
        frechet_distances(np.zeros((2, 4, 2)), np.zeros((3, 4, 2)))


def test_identical_trajectories_score_zero() -> None:
    rng = np.random.default_rng(3)
    states = random_states(rng, episodes=3, frames=30, robots=4)
    metrics = trajectory_metrics(states, states, states[:, -1, :, :2])
    assert set(metrics) == set(METRIC_NAMES)
    assert metrics["L"] == metrics["E_pos"] == metrics["F"] == 0.0
    assert metrics["n_comp"] == 4.0 and metrics["success_rate"] == 1.0


def test_constant_position_offset() -> None:
    rng = np.random.default_rng(4)
    expert = random_states(rng, episodes=2, frames=25, robots=3)
    predicted = expert.copy()
    predicted[..., :2] += np.array([0.06, 0.08])  # an offset of 0.1 m
    metrics = trajectory_metrics(predicted, expert, expert[:, -1, :, :2])
    assert metrics["E_pos"] == pytest.approx(0.1, abs=1e-12)
    assert metrics["F"] == pytest.approx(0.1, abs=1e-12)
    # 0.1^2 spread over the 4 state components.
    assert metrics["L"] == pytest.approx(0.01 / 4, abs=1e-12)


def test_velocity_offset_counts_in_loss_only() -> None:
    rng = np.random.default_rng(5)
    expert = random_states(rng, episodes=2, frames=10, robots=2)
    predicted = expert.copy()
    predicted[..., 2:] += 0.2
    metrics = trajectory_metrics(predicted, expert, expert[:, -1, :, :2])
    assert metrics["E_pos"] == 0.0 and metrics["F"] == 0.0
    assert metrics["L"] == pytest.approx(0.2**2 / 2, abs=1e-12)


def test_goals_reached_and_success() -> None:
    frames, robots = 5, 4
    states = np.zeros((2, frames, robots, 4))
    states[:, :, :, 0] = np.arange(robots) * 1.0  # robots 1 m apart: no contacts
    goals = states[:, -1, :, :2].copy()
    goals[0, 0, 0] += 0.26  # just outside the 0.25 m tolerance
    goals[0, 1, 1] += 0.24  # just inside
    goals[1, 3] += np.array([0.15, 0.2])  # exactly 0.25 m away: within
    outcomes = episode_outcomes(states, goals, tolerance_m=0.25)
    np.testing.assert_array_equal(outcomes["n_comp"], [3, 4])
    np.testing.assert_array_equal(outcomes["success"], [False, True])
    metrics = trajectory_metrics(states, states, goals, tolerance_m=0.25)
    assert metrics["n_comp"] == 3.5 and metrics["success_rate"] == 0.5
    assert trajectory_metrics(states, states, goals, tolerance_m=0.3)["n_comp"] == 4.0


def test_collision_onsets() -> None:
    # Robot 1 sits at x = 0; robot 0's gap to it over 8 frames; robot 2 stays far away.
    gaps = np.array([0.15, 0.3, 0.19, 0.1, 0.18, 0.5, 0.199, 0.25])
    states = np.zeros((1, len(gaps), 3, 4))
    states[0, :, 0, 0] = gaps
    states[0, :, 2, :2] = 2.0
    outcomes = episode_outcomes(states, states[:, -1, :, :2], robot_radius_m=0.1)
    # Contact (< 0.2 m) at frames 0, 2-4 and 6: three onsets, frame 0 included.
    assert outcomes["collisions"].tolist() == [3]
    assert episode_outcomes(states, states[:, -1, :, :2], robot_radius_m=0.06)["collisions"].tolist() == [1]
    one_robot = states[:, :, :1]
    assert episode_outcomes(one_robot, one_robot[:, -1, :, :2])["collisions"].tolist() == [0]


def test_lengths_ignore_padding() -> None:
    rng = np.random.default_rng(6)
    expert = random_states(rng, episodes=2, frames=20, robots=3)
    predicted = expert + rng.normal(scale=0.05, size=expert.shape)
    lengths = np.array([20, 12])
    padded_pred, padded_expert = predicted.copy(), expert.copy()
    padded_pred[1, 12:] = 50.0  # garbage past the second episode's end
    per_episode = episode_metrics(
        padded_pred, padded_expert, expert[:, -1, :, :2], lengths=torch.tensor(lengths)
    )
    short = episode_metrics(predicted[1:, :12], expert[1:, :12], expert[1:, -1, :, :2])
    for key in ("L", "E_pos", "F", "n_comp", "collisions"):
        assert per_episode[key][1] == pytest.approx(short[key][0], abs=1e-12)
    summary = trajectory_metrics(padded_pred, padded_expert, expert[:, -1, :, :2], lengths=lengths)
    # L and E_pos are one mean over all valid frames: episodes weigh by their length.
    assert summary["E_pos"] == pytest.approx((per_episode["E_pos"] * lengths).sum() / lengths.sum())
    assert summary["F"] == pytest.approx(per_episode["F"].mean())


def test_metrics_reject_bad_input() -> None:
    states = np.zeros((2, 5, 3, 4))
    goals = np.zeros((2, 3, 2))
    with pytest.raises(ValueError, match="same shape"):
        trajectory_metrics(states, states[:, :4], goals)
    with pytest.raises(ValueError, match="goals must have shape"):
        trajectory_metrics(states, states, goals[:, :2])
    with pytest.raises(ValueError, match="lengths must be"):
        trajectory_metrics(states, states, goals, lengths=[5, 6])
    with pytest.raises(ValueError, match="> 0"):
        trajectory_metrics(states, states, goals, tolerance_m=0.0)
    with pytest.raises(ValueError, match="L >= 1"):
        trajectory_metrics(states[:0], states[:0], goals[:0])
    bad = states.copy()
    bad[0, 2, 1, 0] = np.inf
    with pytest.raises(ValueError, match="NaN or infinite"):
        trajectory_metrics(bad, states, goals)
