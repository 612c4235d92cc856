"""Closed-loop evaluation: roll a controller out from frame 0 of held-out episodes and score it.

Two simulators replay the episodes' initial states, goals and geometry:

- ``"dynamics"``: :func:`cilm_data.physics.step`, the batched torch robot model used in training
  (no contacts), one tensor loop over all episodes at once;
- ``"vmas"``: the VMAS scenario with contacts, through :func:`cilm_data.simulate.simulate`.

Each rollout lasts as many steps as the longest selected episode; the metrics
(:mod:`cilm_policy.metrics`) ignore frames past each episode's own length.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch
from tqdm import tqdm

from cilm_data.episode import Episode, EpisodeBatch
from cilm_data.physics import Physics, step
from cilm_data.schema import check_scenario, geometry_dim
from cilm_policy.metrics import episode_metrics, episode_outcomes, summarise, summarise_outcomes

SIMS = ("dynamics", "vmas")
SELECTIONS = ("first", "random")


class Controller(Protocol):
    """What :func:`evaluate` drives: a batched, possibly noisy, state-feedback controller.

    The LEMURS policy provides this method; so does :class:`GoalController`.
    """

    def actions(
        self,
        states: torch.Tensor,
        goals: torch.Tensor,
        geometry: torch.Tensor,
        sigma: float | None = None,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """Acceleration commands ``(B, n, 2)``, m/s^2, for states ``(B, n, 4)``, goals ``(B, n, 2)``
        and geometry ``(B, E)``, observed with noise of standard deviation ``sigma`` metres drawn from
        ``generator``."""
        ...


@dataclass(frozen=True)
class GoalController:
    """Saturated PD control of each robot towards its own goal, blind to the others and the walls.

    A non-learned reference: the floor a learned policy should beat on ``F`` and collisions, and a
    cheap, exactly reproducible controller for tests and benchmarks.

    Args:
        gain_pos: Proportional gain on the goal offset, 1/s^2.
        gain_vel: Damping gain on the velocity, 1/s.
        accel_limit_mps2: Per-axis saturation of the command, m/s^2.
    """

    gain_pos: float = 2.0
    gain_vel: float = 2.0
    accel_limit_mps2: float = 2.0

    def __post_init__(self) -> None:
        for name in ("gain_pos", "gain_vel", "accel_limit_mps2"):
            if not getattr(self, name) > 0:
                raise ValueError(f"GoalController {name} must be > 0, got {getattr(self, name)}")

    def actions(
        self,
        states: torch.Tensor,
        goals: torch.Tensor,
        geometry: torch.Tensor,
        sigma: float | None = None,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """Commands ``(B, n, 2)``; with ``sigma`` each robot sees its own position with that noise."""
        position = states[..., :2]
        if sigma:
            noise = torch.randn(position.shape, generator=generator, device=position.device)
            position = position + sigma * noise.to(position.dtype)
        accel = self.gain_pos * (goals - position) - self.gain_vel * states[..., 2:]
        return accel.clamp(-self.accel_limit_mps2, self.accel_limit_mps2)


@dataclass
class EvaluationResult:
    """Metrics and trajectories of one evaluation.

    Args:
        metrics: The controller's ``METRIC_NAMES`` figures.
        expert_metrics: ``n_comp``, ``collisions_per_episode`` and ``success_rate`` of the
            demonstrations themselves, for reference.
        per_episode: :func:`cilm_policy.metrics.episode_metrics` arrays ``(N,)`` of the controller.
        sim: ``"dynamics"`` or ``"vmas"``.
        sigma: Observation noise standard deviation used, metres.
        tolerance_m: Goal tolerance of ``n_comp`` and ``success_rate``, metres.
        selection: ``"first"`` (the first ``N`` episodes in the order given) or ``"random"`` (a
            subset drawn with ``seed``, kept in the order given).
        seed: Seed of the noise generator (and of the random selection).
        scenario: Scenario name.
        physics: The robot model of the rollouts.
        episode_index: int64 ``(N,)`` the evaluated episodes' dataset indices.
        lengths: int64 ``(N,)`` frames ``K+1`` of each episode.
        predicted: ``(N, K_max+1, n, 4)`` rolled-out states (frames past an episode's length
            continue the rollout and are not scored).
        expert: ``(N, K_max+1, n, 4)`` demonstrated states (padded by repeating the last frame).
        goals: ``(N, n, 2)``.
        geometry: ``(N, E)``.
    """

    metrics: dict[str, float]
    expert_metrics: dict[str, float]
    per_episode: dict[str, np.ndarray]
    sim: str
    sigma: float
    tolerance_m: float
    selection: str
    seed: int
    scenario: str
    physics: Physics
    episode_index: torch.Tensor
    lengths: torch.Tensor
    predicted: torch.Tensor = field(repr=False)
    expert: torch.Tensor = field(repr=False)
    goals: torch.Tensor = field(repr=False)
    geometry: torch.Tensor = field(repr=False)

    @property
    def n_episodes(self) -> int:
        return len(self.episode_index)

    @property
    def n_robots(self) -> int:
        return self.predicted.shape[2]

    def episode(self, row: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Expert and predicted states ``(K+1, n, 4)`` of evaluated episode ``row``, cut to its
        length, with its goals ``(n, 2)`` and geometry ``(E,)``: the arguments of
        :func:`cilm_policy.plots.plot_trajectories`."""
        frames = int(self.lengths[row])
        return self.expert[row, :frames], self.predicted[row, :frames], self.goals[row], self.geometry[row]

    def to_dict(self) -> dict[str, Any]:
        """Everything but the trajectories, JSON-serialisable."""
        return {
            "metrics": self.metrics,
            "expert_metrics": self.expert_metrics,
            "sim": self.sim,
            "sigma": self.sigma,
            "tolerance_m": self.tolerance_m,
            "selection": self.selection,
            "seed": self.seed,
            "scenario": self.scenario,
            "n_robots": self.n_robots,
            "n_episodes": self.n_episodes,
            "physics": self.physics.to_dict(),
            "episode_index": self.episode_index.tolist(),
            "per_episode": {key: value.tolist() for key, value in self.per_episode.items()},
        }

    def to_json(self, path: Path | str) -> Path:
        """Write :meth:`to_dict` to ``path``, which must not exist yet; returns the path."""
        path = Path(path)
        if path.exists():
            raise FileExistsError(f"{path} already exists: choose another path or remove it first")
        tmp = path.with_name(f".{path.name}.tmp")
        tmp.write_text(json.dumps(self.to_dict(), indent=2) + "\n")
        os.replace(tmp, path)
        return path

    def to_markdown(self, title: str | None = None) -> str:
        """A Markdown table of the controller's and the demonstrations' figures.

        Args:
            title: A line put above the table, e.g. which checkpoint was evaluated on which data.
        """
        header = (
            "| trajectories | sim | σ (m) | episodes | L | E_pos (m) | F (m) | n_comp (of n) "
            "| collisions / episode | success rate |"
        )
        rule = "|" + "---|" * 10
        setting = f"{self.sim} | {self.sigma:g} | {self.n_episodes}"
        n = self.n_robots
        policy = self.metrics
        expert = self.expert_metrics
        rows = [
            f"| policy | {setting} | {policy['L']:.4f} | {policy['E_pos']:.3f} | {policy['F']:.3f} "
            f"| {policy['n_comp']:.3f} (of {n}) | {policy['collisions_per_episode']:.2f} "
            f"| {policy['success_rate']:.3f} |",
            f"| expert | - | - | {self.n_episodes} | - | - | - | {expert['n_comp']:.3f} (of {n}) "
            f"| {expert['collisions_per_episode']:.2f} | {expert['success_rate']:.3f} |",
        ]
        chosen = (
            f"the first {self.n_episodes} episodes given"
            if self.selection == "first"
            else f"{self.n_episodes} episodes drawn at random (seed {self.seed})"
        )
        lines = [header, rule, *rows, "", f"goal tolerance {self.tolerance_m:g} m; {chosen}"]
        return "\n".join(([title, ""] if title else []) + lines)


def _as_batch(episodes: EpisodeBatch | list[Episode], scenario: str | None) -> tuple[EpisodeBatch, str]:
    if isinstance(episodes, EpisodeBatch):
        if scenario is None:
            raise ValueError(
                "an EpisodeBatch carries no scenario name: pass scenario= (e.g. data.info.scenario)"
            )
        batch = episodes
    else:
        episodes = list(episodes)
        if not episodes:
            raise ValueError("no episodes to evaluate: the episode list is empty")
        names = {ep.scenario for ep in episodes}
        if len(names) != 1:
            raise ValueError(f"episodes mix scenarios {sorted(names)}; evaluate one scenario at a time")
        (found,) = names
        if scenario is not None and scenario != found:
            raise ValueError(f"scenario={scenario!r} but the episodes are {found!r} episodes")
        scenario = found
        batch = EpisodeBatch.from_episodes(episodes)
    check_scenario(scenario)
    if batch.geometry.shape[1] != geometry_dim(scenario):
        raise ValueError(
            f"episodes have {batch.geometry.shape[1]} geometry features but {scenario!r} has "
            f"{geometry_dim(scenario)}: is scenario={scenario!r} the episodes' scenario?"
        )
    return batch, scenario


def _select(n_available: int, n_episodes: int | None, selection: str, seed: int) -> torch.Tensor:
    if selection not in SELECTIONS:
        raise ValueError(f"unknown selection {selection!r}: choose one of {', '.join(SELECTIONS)}")
    if n_episodes is None:
        n_episodes = n_available
    if not 1 <= n_episodes <= n_available:
        raise ValueError(
            f"asked for {n_episodes} episodes but {n_available} are available: pass n_episodes between 1 "
            f"and {n_available} (or None for all)"
        )
    if selection == "first":
        return torch.arange(n_episodes)
    generator = torch.Generator().manual_seed(seed)
    return torch.randperm(n_available, generator=generator)[:n_episodes].sort().values


def _checked(accel: torch.Tensor, shape: torch.Size, frame: int) -> torch.Tensor:
    if tuple(accel.shape) != tuple(shape):
        raise ValueError(
            f"the controller returned actions of shape {tuple(accel.shape)}, expected {tuple(shape)}"
        )
    if not torch.isfinite(accel).all():
        raise ValueError(
            f"the controller returned NaN or infinite actions at frame {frame}: the policy is unstable there"
        )
    return accel


def _rollout_dynamics(
    controller: Controller,
    batch: EpisodeBatch,
    physics: Physics,
    steps: int,
    sigma: float,
    generator: torch.Generator,
    progress: bool,
) -> torch.Tensor:
    states = batch.states[:, 0]
    frames = [states]
    action_shape = states.shape[:-1] + (2,)
    for k in tqdm(range(steps), desc="evaluate (dynamics)", unit="step", disable=not progress):
        accel = controller.actions(states, batch.goals, batch.geometry, sigma=sigma, generator=generator)
        states = step(states, _checked(accel, action_shape, k), physics)
        frames.append(states)
    return torch.stack(frames, dim=1)


def _rollout_vmas(
    controller: Controller,
    batch: EpisodeBatch,
    scenario: str,
    physics: Physics,
    steps: int,
    sigma: float,
    seed: int,
    generator: torch.Generator,
    progress: bool,
) -> torch.Tensor:
    from cilm_data.simulate import simulate

    # simulate asks the controller once more at the last frame (a command it does not apply).
    bar = tqdm(total=steps + 1, desc="evaluate (vmas)", unit="step", disable=not progress)
    frame = 0

    def controller_fn(states: torch.Tensor, goals: torch.Tensor, geometry: torch.Tensor) -> torch.Tensor:
        nonlocal frame
        # VMAS may hand over states on its own device or dtype; the controller gets the episodes'.
        device, dtype = batch.states.device, batch.states.dtype
        accel = controller.actions(
            states.to(device, dtype), goals.to(device, dtype), geometry.to(device, dtype), sigma, generator
        )
        accel = _checked(accel, states.shape[:-1] + (2,), frame)
        frame += 1
        bar.update()
        return accel.to(states.device, states.dtype)

    try:
        result = simulate(
            scenario,
            controller_fn,
            n_robots=batch.n_robots,
            steps=steps,
            num_envs=len(batch),
            physics=physics,
            seed=seed,
            initial_states=batch.states[:, 0],
            goals=batch.goals,
            geometry=batch.geometry,
            contacts=True,
            device=batch.states.device,
        )
    finally:
        bar.close()
    return result.states.to(batch.states.device, batch.states.dtype)


@torch.no_grad()
def evaluate(
    controller: Controller,
    episodes: EpisodeBatch | list[Episode],
    physics: Physics,
    sim: str,
    sigma: float,
    tolerance_m: float = 0.25,
    n_episodes: int | None = 200,
    seed: int = 0,
    progress: bool = True,
    scenario: str | None = None,
    selection: str = "first",
    device: torch.device | str = "cpu",
) -> EvaluationResult:
    """Roll ``controller`` out from frame 0 of held-out episodes for their whole length and score it.

    Args:
        controller: Anything with the :class:`Controller` method ``actions``.
        episodes: The held-out (test split) episodes, of one team size.
        physics: The robot model of the rollouts (the dataset's).
        sim: ``"dynamics"`` (torch robot model, no contacts) or ``"vmas"`` (VMAS with contacts).
        sigma: Observation noise standard deviation handed to the controller, metres.
        tolerance_m: Goal tolerance of ``n_comp`` and ``success_rate``, metres.
        n_episodes: How many episodes to evaluate; ``None`` for all.
        seed: Seeds the noise generator, the VMAS simulator and the random selection.
        progress: Show a tqdm bar over the rollout steps.
        scenario: Scenario name; required for an :class:`EpisodeBatch`, read from ``Episode``\\ s.
        selection: ``"first"``: the first ``n_episodes`` in the order given (the paper's code);
            ``"random"``: a subset drawn with ``seed``, kept in the order given.
        device: Where the rollout tensors live (the controller's device).

    Returns:
        The metrics, with the trajectories on the CPU for plots.
    """
    if sim not in SIMS:
        raise ValueError(f"unknown sim {sim!r}: choose one of {', '.join(SIMS)}")
    if not sigma >= 0:
        raise ValueError(f"sigma must be >= 0 (a standard deviation in metres), got {sigma}")
    if not tolerance_m > 0:
        raise ValueError(f"tolerance_m must be > 0 metres, got {tolerance_m}")
    batch, scenario = _as_batch(episodes, scenario)
    rows = _select(len(batch), n_episodes, selection, seed)
    batch = batch.select(rows.to(batch.states.device)).to(device)
    steps = int(batch.lengths.max()) - 1
    generator = torch.Generator(device=device).manual_seed(seed)
    if sim == "dynamics":
        predicted = _rollout_dynamics(controller, batch, physics, steps, sigma, generator, progress)
    else:
        predicted = _rollout_vmas(
            controller, batch, scenario, physics, steps, sigma, seed, generator, progress
        )

    batch = batch.to("cpu")
    predicted = predicted.cpu()
    scored = {"tolerance_m": tolerance_m, "robot_radius_m": physics.robot_radius_m, "lengths": batch.lengths}
    per_episode = episode_metrics(predicted, batch.states, batch.goals, **scored)
    expert = summarise_outcomes(episode_outcomes(batch.states, batch.goals, **scored))
    return EvaluationResult(
        metrics=summarise(per_episode),
        expert_metrics=expert,
        per_episode=per_episode,
        sim=sim,
        sigma=float(sigma),
        tolerance_m=float(tolerance_m),
        selection=selection,
        seed=seed,
        scenario=scenario,
        physics=physics,
        episode_index=batch.episode_index,
        lengths=batch.lengths,
        predicted=predicted,
        expert=batch.states,
        goals=batch.goals,
        geometry=batch.geometry,
    )
