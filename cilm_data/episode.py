"""The trajectory, cilm's one data object, and its in-memory batch form.

Simulation, video tracking, the LeRobot writer and reader, the windowed sampler and the evaluation
all convert to and from :class:`Episode`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from cilm_data.schema import ACTION_DIM, GOAL_DIM, STATE_DIM, check_scenario, geometry_dim


@dataclass
class Episode:
    """A demonstration of ``n`` robots over ``K+1`` frames.

    Args:
        states: float32 ``(K+1, n, 4)`` per robot ``[px, py, vx, vy]``, world frame, m and m/s.
        goals: float32 ``(n, 2)`` goal positions, world frame, metres.
        actions: float32 ``(K+1, n, 2)`` acceleration commands, m/s^2 (the expert's command in
            simulation, a smoothed estimate from video); the last frame's is not applied.
        scenario: Scenario name, one of ``schema.SCENARIOS``.
        geometry: float32 ``(E,)`` scenario geometry in the order of ``schema.GEOMETRY_NAMES``.
        metadata: JSON-serialisable source description: ``{"source": "sim", "expert": ..., "seed":
            ...}`` or ``{"source": "video", "video": ..., "quality": {...}}``, plus per-episode
            figures such as success and minimum separation.
    """

    states: np.ndarray
    goals: np.ndarray
    actions: np.ndarray
    scenario: str
    geometry: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))
    metadata: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.states = np.ascontiguousarray(self.states, dtype=np.float32)
        self.goals = np.ascontiguousarray(self.goals, dtype=np.float32)
        self.actions = np.ascontiguousarray(self.actions, dtype=np.float32)
        self.geometry = np.ascontiguousarray(self.geometry, dtype=np.float32).reshape(-1)
        check_scenario(self.scenario)
        frames, n = self.states.shape[:2]
        expected = {
            "states": ((frames, n, STATE_DIM), self.states.shape),
            "goals": ((n, GOAL_DIM), self.goals.shape),
            "actions": ((frames, n, ACTION_DIM), self.actions.shape),
            "geometry": ((geometry_dim(self.scenario),), self.geometry.shape),
        }
        for name, (want, got) in expected.items():
            if tuple(got) != want:
                raise ValueError(f"episode {name} has shape {tuple(got)}, expected {want}")
        if frames < 2:
            raise ValueError(f"an episode needs at least 2 frames, got {frames}")

    @property
    def n_robots(self) -> int:
        return self.states.shape[1]

    @property
    def n_frames(self) -> int:
        """``K + 1``."""
        return self.states.shape[0]


@dataclass
class EpisodeBatch:
    """Episodes of one team size held as padded tensors, for sampling windows by indexing.

    Args:
        states: ``(L, K_max+1, n, 4)``; frames past an episode's length repeat its last frame.
        goals: ``(L, n, 2)``.
        geometry: ``(L, E)``.
        lengths: int64 ``(L,)`` number of frames ``K+1`` of each episode.
        episode_index: int64 ``(L,)`` the episodes' indices in their dataset.
    """

    states: torch.Tensor
    goals: torch.Tensor
    geometry: torch.Tensor
    lengths: torch.Tensor
    episode_index: torch.Tensor

    @classmethod
    def from_episodes(cls, episodes: list[Episode], episode_index: list[int] | None = None) -> EpisodeBatch:
        if not episodes:
            raise ValueError("no episodes to batch: the selection is empty")
        team_sizes = {ep.n_robots for ep in episodes}
        if len(team_sizes) != 1:
            raise ValueError(f"episodes mix team sizes {sorted(team_sizes)}; batch one team size at a time")
        lengths = [ep.n_frames for ep in episodes]
        longest = max(lengths)
        states = np.stack(
            [
                np.concatenate([ep.states, np.repeat(ep.states[-1:], longest - ep.n_frames, 0)])
                for ep in episodes
            ]
        )
        return cls(
            states=torch.from_numpy(states),
            goals=torch.from_numpy(np.stack([ep.goals for ep in episodes])),
            geometry=torch.from_numpy(np.stack([ep.geometry for ep in episodes])),
            lengths=torch.tensor(lengths, dtype=torch.int64),
            episode_index=torch.tensor(
                episode_index if episode_index is not None else range(len(episodes)), dtype=torch.int64
            ),
        )

    def __len__(self) -> int:
        return self.states.shape[0]

    @property
    def n_robots(self) -> int:
        return self.states.shape[2]

    def to(self, device: torch.device | str) -> EpisodeBatch:
        return EpisodeBatch(
            *(
                t.to(device)
                for t in (self.states, self.goals, self.geometry, self.lengths, self.episode_index)
            )
        )

    def select(self, rows: torch.Tensor | list[int]) -> EpisodeBatch:
        """The episodes at positions ``rows`` (not dataset indices)."""
        rows = torch.as_tensor(rows, dtype=torch.int64, device=self.states.device)
        return EpisodeBatch(
            self.states[rows],
            self.goals[rows],
            self.geometry[rows],
            self.lengths[rows],
            self.episode_index[rows],
        )
