"""Ground-truth robot motion for exercising the video pipeline, independent of the experts.

Robots and goals are placed without overlap and driven by a saturated proportional controller with
pairwise repulsion, through :func:`cilm_data.physics.step` (real physics, known ground truth). In
the passage scenario a wall at ``wall_y_m`` with one gap splits the arena: robots start below it,
head for the gap, go up through it and on to their goals above.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from cilm_data.episode import Episode
from cilm_data.physics import Physics, clamp_norm, step
from cilm_data.schema import check_scenario


@dataclass(frozen=True)
class SceneConfig:
    """A synthetic scene.

    Args:
        scenario: ``navigation`` or ``passage``.
        n_robots: Team size.
        n_frames: Frames ``K + 1`` of the episode.
        seed: Seed of the placement.

        min_separation_m: Smallest distance between two starts or two goals, metres.
        margin_m: Starts and goals stay this far inside the arena edge, metres.

        speed_gain_per_s: Desired velocity per metre of distance to the target, 1/s.
        velocity_time_constant_s: The command steers the velocity to the desired one in this time.
        repulsion_radius_m: Robots closer than this push each other away, metres.
        repulsion_speed_mps: Desired speed away from a neighbour at contact (2 r), m/s.

        gap_width_m: Passage gap width, metres.
        wall_thickness_m: Passage wall thickness, metres.
    """

    scenario: str = "navigation"
    n_robots: int = 6
    n_frames: int = 80
    seed: int = 0

    min_separation_m: float = 0.45
    margin_m: float = 0.3

    speed_gain_per_s: float = 1.5
    velocity_time_constant_s: float = 0.25
    repulsion_radius_m: float = 0.6
    repulsion_speed_mps: float = 1.5

    gap_width_m: float = 0.7
    wall_thickness_m: float = 0.1

    def __post_init__(self) -> None:
        check_scenario(self.scenario)
        if self.n_robots < 1 or self.n_frames < 2:
            raise ValueError(
                f"a scene needs n_robots >= 1 and n_frames >= 2, got {self.n_robots}, {self.n_frames}"
            )


def synthetic_episode(config: SceneConfig, physics: Physics | None = None) -> Episode:
    """Roll the scene out through the physics; the episode's actions are the commands applied."""
    physics = physics or Physics()
    rng = np.random.default_rng(config.seed)
    half = physics.arena_half_size_m - config.margin_m
    if config.scenario == "passage":
        gap_x = float(rng.uniform(-half + config.gap_width_m, half - config.gap_width_m))
        geometry = np.array([gap_x, 0.0, config.gap_width_m, config.wall_thickness_m], np.float32)
        low_band = (-half, -config.wall_thickness_m / 2 - 2 * physics.robot_radius_m)
        high_band = (config.wall_thickness_m / 2 + 2 * physics.robot_radius_m, half)
        starts = _place(rng, config.n_robots, (-half, half), low_band, config.min_separation_m)
        goals = _place(rng, config.n_robots, (-half, half), high_band, config.min_separation_m)
    else:
        geometry = np.zeros(0, np.float32)
        starts = _place(rng, config.n_robots, (-half, half), (-half, half), config.min_separation_m)
        goals = _place(rng, config.n_robots, (-half, half), (-half, half), config.min_separation_m)

    goals_t = torch.from_numpy(goals)
    state = torch.cat([torch.from_numpy(starts), torch.zeros(config.n_robots, 2)], dim=-1)
    states, actions = [state], []
    for _ in range(config.n_frames - 1):
        targets = _targets(state, goals_t, geometry, physics) if geometry.size else goals_t
        command = _command(state, targets, config, physics)
        actions.append(command)
        state = step(state, command, physics)
        states.append(state)
    actions.append(actions[-1])
    return Episode(
        states=torch.stack(states).numpy(),
        goals=goals,
        actions=torch.stack(actions).numpy(),
        scenario=config.scenario,
        geometry=geometry,
        metadata={"source": "synthetic", "seed": config.seed},
    )


def _place(
    rng: np.random.Generator,
    n: int,
    x_range: tuple[float, float],
    y_range: tuple[float, float],
    separation: float,
) -> np.ndarray:
    """``(n, 2)`` points in the box, pairwise at least ``separation`` apart (rejection sampling)."""
    points: list[np.ndarray] = []
    for _ in range(200 * n):
        candidate = rng.uniform((x_range[0], y_range[0]), (x_range[1], y_range[1]))
        if all(np.hypot(*(candidate - p)) >= separation for p in points):
            points.append(candidate)
            if len(points) == n:
                return np.array(points, np.float32)
    raise ValueError(
        f"cannot place {n} points {separation} m apart in {x_range} x {y_range}; lower the separation"
    )


def _targets(
    state: torch.Tensor, goals: torch.Tensor, geometry: np.ndarray, physics: Physics
) -> torch.Tensor:
    """Passage waypoints: below the wall, line up under the gap, then go up through it."""
    gap_x, wall_y, gap_width, thickness = (float(g) for g in geometry)
    position = state[:, :2]
    below = position[:, 1] < wall_y + thickness / 2 + physics.robot_radius_m
    aligned = (position[:, 0] - gap_x).abs() < gap_width / 2 - physics.robot_radius_m - 0.05
    approach = torch.tensor([gap_x, wall_y - thickness / 2 - 0.3]).expand_as(position)
    through = torch.tensor([gap_x, wall_y + thickness / 2 + 0.4]).expand_as(position)
    waypoint = torch.where(aligned[:, None], through, approach)
    return torch.where(below[:, None], waypoint, goals)


def _command(
    state: torch.Tensor, targets: torch.Tensor, config: SceneConfig, physics: Physics
) -> torch.Tensor:
    position, velocity = state[:, :2], state[:, 2:]
    desired = clamp_norm(config.speed_gain_per_s * (targets - position), physics.max_speed_mps)
    offset = position[:, None, :] - position[None, :, :]
    distance = offset.norm(dim=-1).fill_diagonal_(float("inf"))
    # Full repulsion speed at contact (2 r), more when closer, none beyond the repulsion radius.
    contact = 2 * physics.robot_radius_m
    push = ((config.repulsion_radius_m - distance) / (config.repulsion_radius_m - contact)).clamp_min(0)
    push = push * config.repulsion_speed_mps
    desired = desired + (push[..., None] * offset / distance.clamp_min(1e-6)[..., None]).sum(dim=1)
    desired = clamp_norm(desired, physics.max_speed_mps)
    return (desired - velocity) / config.velocity_time_constant_s
