"""Small synthetic navigation demonstrations and team inputs for tests: no VMAS, no expert package.

Robots start and have goals at random, non-overlapping places in the arena; a vectorised
controller (saturated proportional-derivative control to the goal plus pairwise repulsion) is
rolled out through :func:`cilm_data.physics.step`, the robot model the policy trains with.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from lerobot.configs.types import FeatureType, PolicyFeature

from cilm_data.episode import Episode
from cilm_data.lerobot_io import DatasetInfo, split_episodes, write_dataset
from cilm_data.physics import Physics, step
from cilm_data.schema import ACTION, ACTION_DIM, GOAL_DIM, OBS_ENV, OBS_GOAL, OBS_STATE, STATE_DIM


def random_placements(
    rng: np.random.Generator, n_robots: int, half_size_m: float, min_separation_m: float
) -> np.ndarray:
    """``(n, 2)`` positions uniform in ``[-half_size_m, half_size_m]^2``, pairwise apart by the separation."""
    placed: list[np.ndarray] = []
    for _ in range(1000 * n_robots):
        candidate = rng.uniform(-half_size_m, half_size_m, size=2)
        if all(np.linalg.norm(candidate - other) >= min_separation_m for other in placed):
            placed.append(candidate)
            if len(placed) == n_robots:
                return np.stack(placed)
    raise ValueError(f"could not place {n_robots} robots {min_separation_m} m apart in the arena")


def controller(states: torch.Tensor, goals: torch.Tensor, physics: Physics) -> torch.Tensor:
    """Saturated PD control to the goal plus repulsion from robots closer than 0.6 m.

    Args:
        states: ``(L, n, 4)``; goals: ``(L, n, 2)``.

    Returns:
        ``(L, n, 2)`` accelerations, m/s^2, within the physics limit.
    """
    attraction = 2.0 * (goals - states[..., :2]) - 2.5 * states[..., 2:]
    offset = states[..., :, None, :2] - states[..., None, :, :2]
    distance = offset.norm(dim=-1, keepdim=True).clamp_min(1e-6)
    push = torch.where(distance < 0.6, (1.0 / distance - 1.0 / 0.6) / distance, 0.0)
    repulsion = (offset / distance * push).sum(dim=-2)
    return (attraction + 5.0 * repulsion).clamp(-physics.accel_limit_mps2, physics.accel_limit_mps2)


def make_navigation_episodes(
    n_episodes: int, n_robots: int, n_frames: int, seed: int = 0, physics: Physics | None = None
) -> list[Episode]:
    """Navigation demonstrations of ``n_frames`` frames each.

    Args:
        n_episodes: Number of episodes ``L``.
        n_robots: Team size.
        n_frames: Frames per episode ``K + 1``.
        seed: Seed of the placements.
        physics: Robot model (``Physics()`` by default).
    """
    physics = physics or Physics()
    rng = np.random.default_rng(seed)
    half = physics.arena_half_size_m - 0.2
    starts = np.stack([random_placements(rng, n_robots, half, 0.5) for _ in range(n_episodes)])
    goals = torch.from_numpy(
        np.stack([random_placements(rng, n_robots, half, 0.5) for _ in range(n_episodes)])
    ).float()
    states = torch.cat([torch.from_numpy(starts).float(), torch.zeros(n_episodes, n_robots, 2)], dim=-1)
    frames, actions = [states], []
    for _ in range(n_frames - 1):
        accel = controller(states, goals, physics)
        states = step(states, accel, physics)
        frames.append(states)
        actions.append(accel)
    actions.append(actions[-1])
    trajectory, commands = torch.stack(frames, 1).numpy(), torch.stack(actions, 1).numpy()
    return [
        Episode(
            states=trajectory[index],
            goals=goals[index].numpy(),
            actions=commands[index],
            scenario="navigation",
            metadata={"source": "sim", "expert": "tests.synthetic", "seed": seed, "index": index},
        )
        for index in range(n_episodes)
    ]


def write_navigation_dataset(
    root: Path,
    n_episodes: int = 20,
    n_robots: int = 4,
    n_frames: int = 60,
    seed: int = 0,
    physics: Physics | None = None,
) -> Path:
    """Write :func:`make_navigation_episodes` as a cilm LeRobot dataset at ``root`` (80/10/10 split)."""
    physics = physics or Physics()
    episodes = make_navigation_episodes(n_episodes, n_robots, n_frames, seed, physics)
    info = DatasetInfo(
        scenario="navigation",
        n_robots=n_robots,
        physics=physics,
        split=split_episodes(n_episodes),
        source={"kind": "sim", "expert": "tests.synthetic"},
    )
    return write_dataset(episodes, root, info, repo_id="local/synthetic", progress=False)


def team_features(n_robots: int, geometry_dim: int = 0) -> dict[str, dict[str, PolicyFeature]]:
    """``input_features``/``output_features`` of a cilm dataset of ``n_robots`` robots, for configs."""
    inputs = {
        OBS_STATE: PolicyFeature(FeatureType.STATE, (n_robots, STATE_DIM)),
        OBS_GOAL: PolicyFeature(FeatureType.STATE, (n_robots, GOAL_DIM)),
    }
    if geometry_dim:
        inputs[OBS_ENV] = PolicyFeature(FeatureType.ENV, (geometry_dim,))
    outputs = {ACTION: PolicyFeature(FeatureType.ACTION, (n_robots, ACTION_DIM))}
    return {"input_features": inputs, "output_features": outputs}


def random_team(
    generator: torch.Generator, batch: int, n_robots: int, dtype: torch.dtype = torch.float32
) -> tuple[torch.Tensor, torch.Tensor]:
    """Random states ``(B, n, 4)`` in the 5 x 5 m arena (speeds up to ~0.7 m/s) and goals ``(B, n, 2)``."""
    positions = torch.rand(batch, n_robots, 2, generator=generator, dtype=dtype) * 5 - 2.5
    velocities = torch.rand(batch, n_robots, 2, generator=generator, dtype=dtype) - 0.5
    goals = torch.rand(batch, n_robots, 2, generator=generator, dtype=dtype) * 5 - 2.5
    return torch.cat([positions, velocities], dim=-1), goals
