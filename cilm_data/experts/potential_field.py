"""Potential-field expert (the paper's passage controller): attraction to waypoints, repulsion.

Vectorised torch over environments and robots. The desired velocity is the planner's saturated
P-control towards the current target, plus a quadratic repulsion (with a tangential part that
breaks head-on symmetry) from robots within ``influence_m``, plus a repulsion from the wall. Fast,
but soft: robots can come closer than ``2 r`` in crowds, and such episodes are dropped.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

from cilm_data.experts.base import track_velocity
from cilm_data.experts.planning import PlannerConfig, approach_velocity, plan
from cilm_data.physics import Physics, clamp_norm
from cilm_data.scenarios.passage import nearest_wall_points


@dataclass(frozen=True)
class PotentialFieldConfig:
    """Potential-field parameters.

    Args:
        influence_m: Other robots repel within this centre distance, metres.
        repulsion_mps: Repulsive speed at contact (centre distance ``2 r``), m/s; falls off
            quadratically to 0 at ``influence_m``.
        tangential_fraction: Sideways (counter-clockwise) part of the repulsion, relative to it.
        wall_influence_m: The wall repels within this surface distance, metres.
        wall_repulsion_mps: Repulsive speed at wall contact, m/s.
        planner: Waypoints, speed profile and queueing.
    """

    influence_m: float = 0.6
    repulsion_mps: float = 1.5
    tangential_fraction: float = 0.5
    wall_influence_m: float = 0.2
    wall_repulsion_mps: float = 1.0
    planner: PlannerConfig = field(default_factory=PlannerConfig)

    def __post_init__(self) -> None:
        for name in ("influence_m", "repulsion_mps", "wall_influence_m", "wall_repulsion_mps"):
            if not getattr(self, name) > 0:
                raise ValueError(f"potential field {name} must be > 0, got {getattr(self, name)}")


class PotentialFieldExpert:
    """Potential fields plus waypoints, after the paper's analytical passage controller.

    Args:
        physics: The robot model.
        config: Field and planner parameters.
    """

    name = "potential_field"

    def __init__(self, physics: Physics | None = None, config: PotentialFieldConfig | None = None):
        self.physics = physics if physics is not None else Physics()
        self.config = config if config is not None else PotentialFieldConfig()
        if self.config.influence_m <= 2 * self.physics.robot_radius_m:
            raise ValueError("potential field influence_m must exceed a robot diameter")

    def reset(self, goals: torch.Tensor, geometry: torch.Tensor) -> None:
        """Stateless: nothing to prepare."""

    def __call__(self, states: torch.Tensor, goals: torch.Tensor, geometry: torch.Tensor) -> torch.Tensor:
        physics, config = self.physics, self.config
        positions = states[..., :2]
        velocity = approach_velocity(
            positions, plan(positions, goals, geometry, physics, config.planner), physics, config.planner
        )
        velocity = velocity + self._robot_repulsion(positions)
        if geometry.shape[-1]:
            velocity = velocity + self._wall_repulsion(positions, geometry)
        return track_velocity(clamp_norm(velocity, physics.max_speed_mps), states, physics)

    def _robot_repulsion(self, positions: torch.Tensor) -> torch.Tensor:
        config, contact = self.config, 2 * self.physics.robot_radius_m
        offset = positions[..., :, None, :] - positions[..., None, :, :]
        distance = torch.linalg.vector_norm(offset, dim=-1)
        n = positions.shape[-2]
        others = ~torch.eye(n, dtype=torch.bool, device=positions.device)
        closeness = ((config.influence_m - distance) / (config.influence_m - contact)).clamp(0.0, 1.0)
        weight = config.repulsion_mps * closeness**2 * others
        away = offset / distance.clamp_min(1e-6)[..., None]
        sideways = torch.stack([-away[..., 1], away[..., 0]], dim=-1)
        return (weight[..., None] * (away + config.tangential_fraction * sideways)).sum(dim=-2)

    def _wall_repulsion(self, positions: torch.Tensor, geometry: torch.Tensor) -> torch.Tensor:
        config = self.config
        offset = positions - nearest_wall_points(positions, geometry)
        distance = torch.linalg.vector_norm(offset, dim=-1, keepdim=True)
        gap = distance - self.physics.robot_radius_m
        weight = (
            config.wall_repulsion_mps
            * ((config.wall_influence_m - gap) / config.wall_influence_m).clamp(0.0, 1.0) ** 2
        )
        return weight * offset / distance.clamp_min(1e-6)
