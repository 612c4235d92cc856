"""``passage``: a wall across the arena with one gap; robots start below it and reach goals above it.

The wall lies along ``y = wall_y`` (0), ``wall_thickness_m`` thick, and is made of two arena-long
``Box`` landmarks whose inner ends bound a gap of ``gap_width_m``. The gap centre is drawn per
environment in a batched reset (shape ``(B,)``), unlike stock VMAS ``passage`` whose batched reset
puts the gap at the same x in every environment. Geometry, as ``observation.environment_state``:
``[gap_centre_x_m, wall_y_m, gap_width_m, wall_thickness_m]``.
"""

from __future__ import annotations

from typing import Any

import torch
from vmas.simulator.core import Box, Landmark, World
from vmas.simulator.utils import Color

from cilm_data.scenarios.base import Box2D, CilmScenario

# The gap centre stays this far from the arena border (plus half the gap), metres.
GAP_BORDER_CLEARANCE_M = 0.5
# Spawned robots and goals stay this far from the wall surface (beyond one radius), metres.
WALL_SPAWN_CLEARANCE_M = 0.3


def nearest_wall_points(positions: torch.Tensor, geometry: torch.Tensor) -> torch.Tensor:
    """The point of the wall nearest to each position.

    Args:
        positions: ``(..., n, 2)`` metres.
        geometry: ``(..., 4)`` ``[gap_centre_x, wall_y, gap_width, wall_thickness]``.

    Returns:
        ``(..., n, 2)`` nearest wall points (the position itself when inside the wall).
    """
    gap_x, wall_y, gap_width, thickness = (geometry[..., k, None] for k in range(4))
    x, y = positions[..., 0], positions[..., 1]
    left_edge, right_edge = gap_x - gap_width / 2, gap_x + gap_width / 2
    # Nearest point of each box: clamp into its x-range, and into the wall's y-band.
    y_near = torch.minimum(torch.maximum(y, wall_y - thickness / 2), wall_y + thickness / 2)
    x_left = torch.minimum(x, left_edge)
    x_right = torch.maximum(x, right_edge)
    to_left = torch.hypot(x - x_left, y - y_near)
    to_right = torch.hypot(x - x_right, y - y_near)
    x_near = torch.where(to_left <= to_right, x_left, x_right)
    return torch.stack([x_near, y_near], dim=-1)


def wall_penetration_m(positions: torch.Tensor, geometry: torch.Tensor, radius_m: float) -> torch.Tensor:
    """How far robots of radius ``radius_m`` at ``positions`` ``(..., n, 2)`` reach into the wall.

    Returns:
        ``(..., n)`` metres, 0 for robots clear of the wall.
    """
    distance = torch.linalg.vector_norm(positions - nearest_wall_points(positions, geometry), dim=-1)
    return (radius_m - distance).clamp_min(0.0)


class PassageScenario(CilmScenario):
    """The passage task of the paper.

    Kwargs: those of :class:`~cilm_data.scenarios.base.CilmScenario`, plus
        gap_width_m: Width of the gap, metres (default 0.6).
        wall_thickness_m: Thickness of the wall, metres (default 0.1).
    """

    name = "passage"

    def read_kwargs(self, kwargs: dict[str, Any]) -> None:
        self.gap_width_m = float(kwargs.pop("gap_width_m", 0.6))
        self.wall_thickness_m = float(kwargs.pop("wall_thickness_m", 0.1))
        if self.wall_thickness_m <= 0:
            raise ValueError(f"wall_thickness_m must be > 0, got {self.wall_thickness_m}")

    def add_obstacles(self, world: World) -> None:
        half = self.physics.arena_half_size_m
        if not 2 * self.physics.robot_radius_m < self.gap_width_m < 2 * (half - GAP_BORDER_CLEARANCE_M):
            raise ValueError(
                f"gap_width_m {self.gap_width_m} must exceed a robot diameter "
                f"({2 * self.physics.robot_radius_m} m) and fit in the arena"
            )
        # Each half is long enough to span the arena wherever the gap is.
        self.wall_length_m = 4 * half
        self.walls = [
            Landmark(
                name=f"wall_{side}",
                shape=Box(length=self.wall_length_m, width=self.wall_thickness_m),
                collide=self.contacts,
                color=Color.BLACK,
            )
            for side in ("left", "right")
        ]
        for wall in self.walls:
            world.add_landmark(wall)

    def gap_centre_limit_m(self) -> float:
        return self.physics.arena_half_size_m - self.gap_width_m / 2 - GAP_BORDER_CLEARANCE_M

    def spawn_boxes(self) -> tuple[Box2D, Box2D]:
        physics = self.physics
        outer = physics.arena_half_size_m - physics.robot_radius_m - self.spawn_margin_m
        inner = self.wall_thickness_m / 2 + physics.robot_radius_m + WALL_SPAWN_CLEARANCE_M
        return ((-outer, outer), (-outer, -inner)), ((-outer, outer), (inner, outer))

    def reset_geometry(self, env_index: int | None) -> None:
        batch = self.world.batch_dim if env_index is None else 1
        limit = self.gap_centre_limit_m()
        gap_x = torch.empty(batch, device=self.world.device).uniform_(-limit, limit)
        geometry = torch.stack(
            [
                gap_x,
                torch.zeros_like(gap_x),
                torch.full_like(gap_x, self.gap_width_m),
                torch.full_like(gap_x, self.wall_thickness_m),
            ],
            dim=-1,
        )
        if env_index is None:
            self.set_geometry(geometry)
        else:
            self.geometry[env_index] = geometry[0]
            self._place_walls(env_index)

    def set_geometry(self, geometry: torch.Tensor) -> None:
        if not torch.allclose(geometry[:, 3], torch.tensor(self.wall_thickness_m, device=geometry.device)):
            raise ValueError(
                f"geometry wall thickness {geometry[:, 3].unique().tolist()} differs from this scenario's "
                f"{self.wall_thickness_m} m; make the scenario with wall_thickness_m set to it"
            )
        if (geometry[:, 2] <= 2 * self.physics.robot_radius_m).any():
            raise ValueError("geometry gap widths must exceed a robot diameter")
        self.geometry = geometry.to(self.world.device, torch.float32).clone()
        self._place_walls(None)

    def _place_walls(self, env_index: int | None) -> None:
        rows = self.geometry if env_index is None else self.geometry[env_index : env_index + 1]
        gap_x, wall_y, gap_width = rows[:, 0], rows[:, 1], rows[:, 2]
        offset = gap_width / 2 + self.wall_length_m / 2
        for wall, sign in zip(self.walls, (-1.0, 1.0), strict=True):
            position = torch.stack([gap_x + sign * offset, wall_y], dim=-1)
            wall.set_pos(position if env_index is None else position[0], batch_index=env_index)

    def obstacle_penetration_m(self, positions: torch.Tensor, geometry: torch.Tensor) -> torch.Tensor:
        return wall_penetration_m(positions, geometry, self.physics.robot_radius_m)


if __name__ == "__main__":
    from vmas import render_interactively

    render_interactively(PassageScenario(), control_two_agents=True)
