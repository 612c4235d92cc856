"""Windowed sub-trajectory sampling: the paper's Difficulty Measurer (Sec. III-A.1, Eq. 5).

Given a horizon ``K_e``, draw episodes and a start ``k0`` uniform in ``[0, K - K_e]`` and return
``states[k0 : k0 + K_e + 1]`` with the episode's goals and geometry. Everything is tensor indexing
on an :class:`~cilm_data.episode.EpisodeBatch` held in memory: no per-frame Python work per batch.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from cilm_data.episode import EpisodeBatch


@dataclass
class Window:
    """A batch of sub-trajectories.

    Args:
        states: ``(B, K_e+1, n, 4)`` demonstrated states from ``k0`` to ``k0 + K_e``.
        goals: ``(B, n, 2)``.
        geometry: ``(B, E)``.
        start: int64 ``(B,)`` the start frames ``k0``.
        episode_index: int64 ``(B,)`` the episodes' dataset indices.
    """

    states: torch.Tensor
    goals: torch.Tensor
    geometry: torch.Tensor
    start: torch.Tensor
    episode_index: torch.Tensor


class WindowSampler:
    """Draws windows of a chosen horizon from episodes held in memory.

    Args:
        episodes: The episodes to draw from; all must have at least ``max_horizon + 1`` frames.
        generator: Source of randomness; seed it for reproducible batches.
        replacement: Draw episodes with replacement (otherwise distinct episodes per batch, as the
            paper's code does, which needs ``batch_size <= len(episodes)``).
    """

    def __init__(
        self, episodes: EpisodeBatch, generator: torch.Generator | None = None, replacement: bool = False
    ):
        self.episodes = episodes
        self.generator = generator if generator is not None else torch.Generator().manual_seed(0)
        self.replacement = replacement
        self._frame = torch.arange(episodes.states.shape[1], device=episodes.states.device)

    @property
    def shortest_episode_frames(self) -> int:
        return int(self.episodes.lengths.min())

    def sample(self, batch_size: int, horizon: int) -> Window:
        """Draw ``batch_size`` windows of ``horizon`` steps (``horizon + 1`` frames)."""
        if horizon < 1:
            raise ValueError(f"horizon must be >= 1 step, got {horizon}")
        if horizon >= self.shortest_episode_frames:
            raise ValueError(
                f"horizon {horizon} needs episodes of at least {horizon + 1} frames, but the shortest has "
                f"{self.shortest_episode_frames}; lower the horizon (K_max) or drop short episodes"
            )
        n_episodes = len(self.episodes)
        if self.replacement or batch_size > n_episodes:
            rows = torch.randint(n_episodes, (batch_size,), generator=self.generator)
        else:
            rows = torch.randperm(n_episodes, generator=self.generator)[:batch_size]
        rows = rows.to(self.episodes.states.device)
        return self.windows(rows, self._random_starts(rows, horizon), horizon)

    def windows(self, rows: torch.Tensor, start: torch.Tensor, horizon: int) -> Window:
        """The windows of ``horizon`` steps that begin at frames ``start`` of episodes ``rows``."""
        frames = start[:, None] + self._frame[None, : horizon + 1]
        return Window(
            states=self.episodes.states[rows[:, None], frames],
            goals=self.episodes.goals[rows],
            geometry=self.episodes.geometry[rows],
            start=start,
            episode_index=self.episodes.episode_index[rows],
        )

    def _random_starts(self, rows: torch.Tensor, horizon: int) -> torch.Tensor:
        # k0 uniform in [0, K - K_e] where K + 1 is the episode's own length.
        choices = (self.episodes.lengths[rows] - horizon).to(torch.float64)
        uniform = torch.rand(rows.shape[0], generator=self.generator, dtype=torch.float64).to(choices.device)
        return (uniform * choices).floor().to(torch.int64).clamp_max(choices.to(torch.int64) - 1)
