"""Closed-loop evaluation on small episodes made by rolling a controller through the robot model."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from cilm_data.episode import Episode, EpisodeBatch
from cilm_data.physics import Physics, step
from cilm_policy.evaluation import GoalController, evaluate
from cilm_policy.metrics import METRIC_NAMES

PHYSICS = Physics()


def rollout_episodes(
    controller: GoalController,
    count: int,
    robots: int,
    frames: list[int] | int,
    scenario: str = "navigation",
    seed: int = 0,
) -> list[Episode]:
    """Demonstrations: ``controller`` driven through :func:`cilm_data.physics.step` from random starts."""
    rng = np.random.default_rng(seed)
    lengths = frames if isinstance(frames, list) else [frames] * count
    episodes = []
    for length in lengths:
        # Robots on a grid with jitter, so that starts do not overlap; goals mirrored across the origin.
        grid = np.stack(np.meshgrid(np.arange(robots), [0.0]), axis=-1).reshape(-1, 2)[:robots]
        start = grid * 0.5 - np.array([robots * 0.25, 1.5]) + rng.uniform(-0.05, 0.05, size=(robots, 2))
        goals = torch.tensor(
            -start[::-1].copy() + rng.uniform(-0.3, 0.3, size=(robots, 2)), dtype=torch.float32
        )
        states = torch.zeros(length, robots, 4)
        states[0, :, :2] = torch.tensor(start, dtype=torch.float32)
        actions = torch.zeros(length, robots, 2)
        geometry = torch.tensor([0.3, 0.0, 0.5, 0.1]) if scenario == "passage" else torch.zeros(0)
        for k in range(length - 1):
            actions[k] = controller.actions(states[k : k + 1], goals[None], geometry[None])[0]
            states[k + 1] = step(states[k], actions[k], PHYSICS)
        episodes.append(
            Episode(
                states.numpy(), goals.numpy(), actions.numpy(), scenario, geometry.numpy(), {"seed": seed}
            )
        )
    return episodes


class ConstantController:
    """Returns a fixed array, to check how evaluate handles what a broken policy may return."""

    def __init__(self, value: torch.Tensor):
        self.value = value

    def actions(self, states, goals, geometry, sigma=None, generator=None):
        return self.value.expand(states.shape[0], *self.value.shape[1:])


def test_dynamics_replays_the_expert_exactly() -> None:
    expert = GoalController()
    episodes = rollout_episodes(expert, count=6, robots=4, frames=60)
    result = evaluate(expert, episodes, PHYSICS, sim="dynamics", sigma=0.0, n_episodes=None, progress=False)
    assert set(result.metrics) == set(METRIC_NAMES)
    assert result.metrics["L"] < 1e-12
    assert result.metrics["E_pos"] < 1e-6 and result.metrics["F"] < 1e-6
    assert result.metrics["n_comp"] == result.expert_metrics["n_comp"]
    assert result.predicted.shape == (6, 60, 4, 4)
    torch.testing.assert_close(result.predicted, result.expert)


def test_another_controller_scores_worse() -> None:
    episodes = rollout_episodes(GoalController(), count=5, robots=3, frames=80)
    result = evaluate(
        GoalController(gain_pos=0.5), episodes, PHYSICS, "dynamics", 0.0, progress=False, n_episodes=5
    )
    assert result.metrics["L"] > 1e-3 and result.metrics["F"] > 0.05
    # The rollout is the physics driven by the controller, frame by frame.
    states = result.expert[:, 0]
    for k in range(3):
        states = step(
            states, GoalController(gain_pos=0.5).actions(states, result.goals, result.geometry), PHYSICS
        )
        torch.testing.assert_close(result.predicted[:, k + 1], states)


def test_noise_is_seeded() -> None:
    controller = GoalController()
    episodes = rollout_episodes(controller, count=4, robots=3, frames=40)
    runs = [
        evaluate(
            controller, episodes, PHYSICS, "dynamics", sigma=0.1, n_episodes=4, seed=seed, progress=False
        )
        for seed in (7, 7, 8)
    ]
    torch.testing.assert_close(runs[0].predicted, runs[1].predicted)
    assert not torch.equal(runs[0].predicted, runs[2].predicted)
    assert runs[0].metrics["L"] > 0 and runs[0].sigma == 0.1


def test_selection_first_and_random() -> None:
    episodes = rollout_episodes(GoalController(), count=10, robots=2, frames=15)
    batch = EpisodeBatch.from_episodes(episodes, episode_index=list(range(100, 110)))
    first = evaluate(GoalController(), batch, PHYSICS, "dynamics", 0.0, n_episodes=4, scenario="navigation")
    assert first.episode_index.tolist() == [100, 101, 102, 103] and first.selection == "first"
    random = evaluate(
        GoalController(),
        batch,
        PHYSICS,
        "dynamics",
        0.0,
        n_episodes=4,
        scenario="navigation",
        selection="random",
    )
    again = evaluate(
        GoalController(),
        batch,
        PHYSICS,
        "dynamics",
        0.0,
        n_episodes=4,
        scenario="navigation",
        selection="random",
    )
    assert random.episode_index.tolist() == again.episode_index.tolist()
    assert random.episode_index.tolist() == sorted(random.episode_index.tolist())
    assert random.episode_index.tolist() != first.episode_index.tolist()
    torch.testing.assert_close(random.expert, batch.select(random.episode_index - 100).states)
    with pytest.raises(ValueError, match="asked for 11 episodes but 10 are available"):
        evaluate(GoalController(), batch, PHYSICS, "dynamics", 0.0, n_episodes=11, scenario="navigation")


def test_episodes_of_different_lengths() -> None:
    expert = GoalController()
    episodes = rollout_episodes(expert, count=3, robots=3, frames=[30, 50, 20], scenario="passage")
    result = evaluate(expert, episodes, PHYSICS, "dynamics", 0.0, n_episodes=None, progress=False)
    assert result.scenario == "passage"
    assert result.lengths.tolist() == [30, 50, 20] and result.predicted.shape[1] == 50
    assert result.per_episode["frames"].tolist() == [30, 50, 20]
    assert result.metrics["L"] < 1e-12
    demo, pred, goals, geometry = result.episode(2)
    assert demo.shape == pred.shape == (20, 3, 4) and geometry.shape == (4,)
    torch.testing.assert_close(demo, torch.from_numpy(episodes[2].states))


def test_result_to_json_and_markdown(tmp_path) -> None:
    episodes = rollout_episodes(GoalController(), count=3, robots=2, frames=25)
    result = evaluate(GoalController(gain_pos=1.0), episodes, PHYSICS, "dynamics", 0.25, n_episodes=3, seed=3)
    path = result.to_json(tmp_path / "metrics.json")
    saved = json.loads(path.read_text())
    assert saved["metrics"] == pytest.approx(result.metrics)
    assert saved["sim"] == "dynamics" and saved["sigma"] == 0.25 and saved["seed"] == 3
    assert saved["selection"] == "first" and saved["episode_index"] == [0, 1, 2]
    assert Physics.from_dict(saved["physics"]) == PHYSICS
    assert len(saved["per_episode"]["F"]) == 3
    with pytest.raises(FileExistsError, match="already exists"):
        result.to_json(path)
    table = result.to_markdown(title="checkpoint last (step 10)")
    assert table.startswith("checkpoint last (step 10)\n")
    assert f"{result.metrics['F']:.3f}" in table and "| expert |" in table
    assert "goal tolerance 0.25 m" in table


def test_bad_input_is_rejected() -> None:
    episodes = rollout_episodes(GoalController(), count=2, robots=2, frames=10)
    with pytest.raises(ValueError, match="unknown sim"):
        evaluate(GoalController(), episodes, PHYSICS, "mujoco", 0.0, n_episodes=2)
    with pytest.raises(ValueError, match="sigma must be >= 0"):
        evaluate(GoalController(), episodes, PHYSICS, "dynamics", -0.1, n_episodes=2)
    with pytest.raises(ValueError, match="tolerance_m must be > 0"):
        evaluate(GoalController(), episodes, PHYSICS, "dynamics", 0.0, tolerance_m=0.0, n_episodes=2)
    with pytest.raises(ValueError, match="pass scenario="):
        evaluate(
            GoalController(), EpisodeBatch.from_episodes(episodes), PHYSICS, "dynamics", 0.0, n_episodes=2
        )
    with pytest.raises(ValueError, match="geometry features"):
        evaluate(
            GoalController(),
            EpisodeBatch.from_episodes(episodes),
            PHYSICS,
            "dynamics",
            0.0,
            0.25,
            2,
            scenario="passage",
        )
    with pytest.raises(ValueError, match="unknown selection"):
        evaluate(GoalController(), episodes, PHYSICS, "dynamics", 0.0, n_episodes=2, selection="best")
    with pytest.raises(ValueError, match=r"shape \(2, 1, 2\), expected \(2, 2, 2\)"):
        evaluate(ConstantController(torch.zeros(1, 1, 2)), episodes, PHYSICS, "dynamics", 0.0, n_episodes=2)
    with pytest.raises(ValueError, match="NaN or infinite actions at frame 0"):
        evaluate(
            ConstantController(torch.full((1, 2, 2), torch.nan)),
            episodes,
            PHYSICS,
            "dynamics",
            0.0,
            n_episodes=2,
        )


def test_vmas_without_contact_matches_the_robot_model() -> None:
    # Robots spread out and driving to goals along separate lanes never touch: VMAS then steps the
    # same robot model as cilm_data.physics.step, so the expert's own rollout comes back.
    expert = GoalController()
    episodes = rollout_episodes(expert, count=3, robots=4, frames=60)
    result = evaluate(expert, episodes, PHYSICS, "vmas", 0.0, n_episodes=None, progress=False)
    assert result.sim == "vmas" and result.predicted.shape == (3, 60, 4, 4)
    torch.testing.assert_close(result.predicted, result.expert, atol=1e-5, rtol=0)
    assert result.metrics["L"] < 1e-9


def head_on_pair(frames: int) -> Episode:
    states = np.zeros((frames, 2, 4), np.float32)
    states[:, 0, :2], states[:, 1, :2] = (-1.0, 0.0), (1.0, 0.0)
    return Episode(states, -states[0, :, :2], np.zeros((frames, 2, 2)), "navigation")


def test_vmas_has_contacts_and_the_robot_model_has_none() -> None:
    episode = head_on_pair(80)
    free = evaluate(GoalController(), [episode], PHYSICS, "dynamics", 0.0, n_episodes=1, progress=False)
    blocked = evaluate(GoalController(), [episode], PHYSICS, "vmas", 0.0, n_episodes=1, progress=False)
    # Without contacts the robots pass through each other to their goals; in VMAS they push against
    # each other and stay on their own sides.
    assert free.metrics["n_comp"] == 2 and free.metrics["collisions_per_episode"] >= 1
    assert blocked.metrics["n_comp"] == 0 and blocked.metrics["collisions_per_episode"] >= 1
    final = blocked.predicted[0, -1, :, 0]
    assert final[0] < 0 < final[1] and final[1] - final[0] > 1.5 * PHYSICS.robot_radius_m


def test_vmas_passage_wall_stops_robots_outside_the_gap() -> None:
    frames, geometry = 80, np.array([0.0, 0.0, 0.5, 0.1], np.float32)  # gap at x = 0, wall at y = 0
    states = np.zeros((frames, 2, 4), np.float32)
    states[:, 0, :2], states[:, 1, :2] = (-1.5, -1.0), (0.0, -1.0)
    goals = states[0, :, :2] * np.array([1.0, -1.0], np.float32)
    episode = Episode(states, goals, np.zeros((frames, 2, 2)), "passage", geometry)
    highest = {
        sim: evaluate(GoalController(), [episode], PHYSICS, sim, 0.0, n_episodes=1, progress=False)
        .predicted[0, :, :, 1]
        .max(dim=0)
        .values
        for sim in ("dynamics", "vmas")
    }
    assert highest["dynamics"].min() > 0.9  # both cross: no wall in the robot model
    assert highest["vmas"][0] < 0 < 0.9 < highest["vmas"][1]  # robot 0 meets the wall, robot 1 the gap
