"""Where each robot heads next: its goal, or waypoints through the passage gap, and at what speed.

Shared by the ORCA and potential-field experts; stateless (everything follows from the current
positions), batched torch. For a robot whose goal lies across the wall:

1. align under the gap at ``approach`` = ``(gap_x, wall_y - s (t/2 + r + 0.15))``;
2. once in sight of the exit (the straight line to it passes the wall's near face close to the gap
   centre line) or inside the gap, head for ``exit`` = ``(gap_x, wall_y + s (t/2 + r + 0.25))``;
3. once past ``wall_y + s (t/2 + r + 0.05)``, head for the goal;

with ``s = ±1`` the crossing direction, ``t`` the wall thickness and ``r`` the robot radius. Robots
waiting on the start side queue: all but the two closest to the gap slow down within
``0.7 m + 0.3 m * rank`` of it, which removes the jams that otherwise cause overlaps.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from cilm_data.physics import Physics


@dataclass(frozen=True)
class PlannerConfig:
    """Waypoint and speed parameters.

    Args:
        gain_per_s: Saturated P-control gain: desired speed ``min(v_max, gain * distance)``, 1/s.
        approach_offset_m: Approach waypoint distance from the wall surface beyond one radius, m.
        exit_offset_m: Exit waypoint distance from the wall surface beyond one radius, m.
        switch_offset_m: A robot has crossed once this far past the wall surface beyond one radius, m.
        align_fraction: A robot heads for the exit once its straight line to the exit point crosses
            the wall's near face within this fraction of the free half-gap ``(gap_width / 2 - r)``
            of the gap centre line.
        queue_leaders: How many robots closest to the gap move at full speed.
        queue_base_m: Queueing robots slow down within ``queue_base_m + queue_step_m * rank``.
        queue_step_m: See ``queue_base_m``.
        queue_speed_fraction: Speed factor of a queueing robot.
    """

    gain_per_s: float = 2.0
    approach_offset_m: float = 0.15
    exit_offset_m: float = 0.25
    switch_offset_m: float = 0.05
    align_fraction: float = 0.75
    queue_leaders: int = 2
    queue_base_m: float = 0.7
    queue_step_m: float = 0.3
    queue_speed_fraction: float = 0.5

    def __post_init__(self) -> None:
        if self.gain_per_s <= 0:
            raise ValueError(f"gain_per_s must be > 0, got {self.gain_per_s}")
        if not 0 < self.queue_speed_fraction <= 1 or not 0 < self.align_fraction <= 1:
            raise ValueError("queue_speed_fraction and align_fraction must be in (0, 1]")
        if self.queue_leaders < 1:
            raise ValueError(f"queue_leaders must be >= 1, got {self.queue_leaders}")


@dataclass
class Plan:
    """Per-robot targets.

    Args:
        targets: ``(B, n, 2)`` the point each robot heads for now, metres.
        speed_scale: ``(B, n)`` factor on the desired speed (queueing), in (0, 1].
    """

    targets: torch.Tensor
    speed_scale: torch.Tensor


def plan(
    positions: torch.Tensor,
    goals: torch.Tensor,
    geometry: torch.Tensor,
    physics: Physics,
    config: PlannerConfig,
) -> Plan:
    """Targets for robots at ``positions`` ``(B, n, 2)`` with goals ``(B, n, 2)`` and geometry ``(B, E)``."""
    if geometry.shape[-1] == 0:
        return Plan(goals, torch.ones(goals.shape[:-1], dtype=goals.dtype, device=goals.device))
    radius = physics.robot_radius_m
    gap_x, wall_y, gap_width, thickness = (geometry[..., k, None] for k in range(4))
    x, y = positions[..., 0], positions[..., 1]
    side = torch.where(goals[..., 1] >= wall_y, 1.0, -1.0)
    progress = side * (y - wall_y)
    surface = thickness / 2 + radius
    pending = progress < surface + config.switch_offset_m
    lateral = (x - gap_x).abs()
    # In sight of the exit: the straight line to the exit point crosses the wall's near face close
    # enough to the gap centre line.
    exit_progress = surface + config.exit_offset_m
    near_face = -thickness / 2
    before = progress < near_face
    at_face = (
        lateral * (exit_progress - near_face) / (exit_progress - torch.where(before, progress, near_face - 1))
    )
    in_sight = before & (at_face < config.align_fraction * (gap_width / 2 - radius))
    in_gap = (progress > -surface) & (lateral < gap_width / 2)
    through = in_sight | in_gap
    waypoint_y = torch.where(
        through,
        wall_y + side * (surface + config.exit_offset_m),
        wall_y - side * (surface + config.approach_offset_m),
    )
    waypoints = torch.stack([gap_x.expand_as(x), waypoint_y], dim=-1)
    targets = torch.where(pending[..., None], waypoints, goals)

    # Queue: rank the robots still to cross by their distance to the gap centre.
    to_gap = torch.hypot(x - gap_x, y - wall_y)
    ranked = torch.where(pending, to_gap, torch.inf)
    rank = ranked.argsort(dim=-1).argsort(dim=-1)
    queueing = (
        pending
        & (rank >= config.queue_leaders)
        & (to_gap < config.queue_base_m + config.queue_step_m * rank.to(positions.dtype))
    )
    speed_scale = torch.where(queueing, config.queue_speed_fraction, 1.0).to(positions.dtype)
    return Plan(targets, speed_scale)


def approach_velocity(
    positions: torch.Tensor, the_plan: Plan, physics: Physics, config: PlannerConfig
) -> torch.Tensor:
    """Saturated P-control towards the plan's targets: ``(B, n, 2)`` desired velocities, m/s."""
    offset = the_plan.targets - positions
    distance = torch.linalg.vector_norm(offset, dim=-1, keepdim=True)
    speed = (
        torch.minimum(torch.full_like(distance, physics.max_speed_mps), config.gain_per_s * distance)
        * the_plan.speed_scale[..., None]
    )
    return offset / distance.clamp_min(1e-9) * speed
