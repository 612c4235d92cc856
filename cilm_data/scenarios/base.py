"""What the navigation and passage scenarios share: the robot model, goals, observations, start states.

Both are VMAS ``BaseScenario`` subclasses batched over environments on dim 0. The physics comes from
a :class:`~cilm_data.physics.Physics` and is mapped onto VMAS exactly as ``cilm_data.physics.step``
models it: ``World(dt=T, substeps=1, drag=drag, x_semidim=y_semidim=h)``, unit-mass holonomic
agents whose action is the acceleration command (``u_range`` = the acceleration limit).
"""

from __future__ import annotations

import math
from abc import abstractmethod
from typing import Any, ClassVar

import torch
from vmas.simulator.core import Agent, Sphere, World
from vmas.simulator.scenario import BaseScenario
from vmas.simulator.utils import ScenarioUtils

from cilm_data.physics import Physics
from cilm_data.schema import geometry_dim

# Distinct colours for rendering (robot i and its goal share colour i modulo the palette).
PALETTE = (
    (0.12, 0.47, 0.71),
    (1.00, 0.50, 0.05),
    (0.17, 0.63, 0.17),
    (0.84, 0.15, 0.16),
    (0.58, 0.40, 0.74),
    (0.55, 0.34, 0.29),
    (0.89, 0.47, 0.76),
    (0.50, 0.50, 0.50),
    (0.74, 0.74, 0.13),
    (0.09, 0.75, 0.81),
    (0.00, 0.00, 0.55),
    (0.60, 0.90, 0.30),
)
GOAL_RADIUS_M = 0.05
Box2D = tuple[tuple[float, float], tuple[float, float]]


class CilmScenario(BaseScenario):
    """Base of cilm's scenarios. Subclasses set ``name`` and place robots, goals and obstacles.

    Scenario kwargs (``vmas.make_env(scenario, ..., **kwargs)``):
        n_robots: Team size, >= 1 (default 6).
        physics: The robot model (default ``Physics()``).
        contacts: Robot/robot and robot/obstacle contact forces on (default True). Off, robots move
            exactly as ``cilm_data.physics.step`` predicts.
        goal_tolerance_m: A robot is on its goal within this distance, metres (default 0.25); used
            by ``done()`` and the reward.
        spawn_margin_m: Extra clearance between spawned robots (and between goals) beyond touching,
            ``2 r + margin``, and from the arena border, metres (default 0.05).
        Unknown kwargs raise ``ValueError``.
    """

    name: ClassVar[str]

    def make_world(self, batch_dim: int, device: torch.device, **kwargs: Any) -> World:
        self.n_robots = int(kwargs.pop("n_robots", 6))
        self.physics: Physics = kwargs.pop("physics", Physics())
        self.contacts = bool(kwargs.pop("contacts", True))
        self.goal_tolerance_m = float(kwargs.pop("goal_tolerance_m", 0.25))
        self.spawn_margin_m = float(kwargs.pop("spawn_margin_m", 0.05))
        self.read_kwargs(kwargs)
        ScenarioUtils.check_kwargs_consumed(kwargs, warn=False)
        if self.n_robots < 1:
            raise ValueError(f"n_robots must be >= 1, got {self.n_robots}")
        if not isinstance(self.physics, Physics):
            raise ValueError(
                f"physics must be a cilm_data.physics.Physics, got {type(self.physics).__name__}"
            )
        if self.goal_tolerance_m <= 0 or self.spawn_margin_m < 0:
            raise ValueError("goal_tolerance_m must be > 0 and spawn_margin_m >= 0")

        physics = self.physics
        half = physics.arena_half_size_m
        world = World(
            batch_dim,
            device,
            dt=physics.dt_s,
            substeps=1,
            drag=physics.drag,
            x_semidim=half,
            y_semidim=half,
        )
        for i in range(self.n_robots):
            world.add_agent(
                Agent(
                    name=f"robot_{i}",
                    shape=Sphere(physics.robot_radius_m),
                    rotatable=False,
                    collide=self.contacts,
                    mass=1.0,
                    u_range=physics.accel_limit_mps2,
                    max_speed=physics.max_speed_mps,
                    color=PALETTE[i % len(PALETTE)],
                    alpha=1.0,
                )
            )
        # Goals are plain tensors drawn by ``extra_render``, not landmarks: VMAS checks every entity
        # pair for contacts in Python at each step, and n goal landmarks would make that ~4x dearer.
        self.goal_pos = torch.zeros(batch_dim, self.n_robots, world.dim_p, device=device)
        self.geometry = torch.zeros(batch_dim, geometry_dim(self.name), device=device)
        self.add_obstacles(world)
        self.check_capacity()
        # A fixed viewport showing the whole arena plus one robot diameter.
        self.viewer_zoom = (half + 2 * physics.robot_radius_m) ** 0.5
        return world

    # Hooks for subclasses.

    def read_kwargs(self, kwargs: dict[str, Any]) -> None:
        """Pop the subclass's own kwargs from ``kwargs``."""

    def add_obstacles(self, world: World) -> None:
        """Add obstacle landmarks to ``world``."""

    @abstractmethod
    def spawn_boxes(self) -> tuple[Box2D, Box2D]:
        """The ``((x0, x1), (y0, y1))`` areas where robots and goals are placed, metres."""

    def reset_geometry(self, env_index: int | None) -> None:
        """Draw new scenario geometry for all environments (``None``) or one."""

    def set_geometry(self, geometry: torch.Tensor) -> None:
        """Place the obstacles for the given geometry ``(B, E)``."""

    def obstacle_penetration_m(self, positions: torch.Tensor, geometry: torch.Tensor) -> torch.Tensor:
        """How deep each robot ``(B, n, 2)`` reaches into an obstacle, metres ``(B, n)`` (0 outside)."""
        return positions.new_zeros(positions.shape[:-1])

    # Shared behaviour.

    @property
    def robots(self) -> list[Agent]:
        return self.world.agents

    def spawn_clearance_m(self) -> float:
        """Minimum centre distance between spawned robots (and between goals), metres."""
        return 2 * self.physics.robot_radius_m + self.spawn_margin_m

    def check_capacity(self) -> None:
        """Fail early when the team cannot be placed with the required clearance."""
        clearance = self.spawn_clearance_m()
        for label, (x_bounds, y_bounds) in zip(("robots", "goals"), self.spawn_boxes(), strict=True):
            area = (x_bounds[1] - x_bounds[0]) * (y_bounds[1] - y_bounds[0])
            # Random sequential placement stalls long before discs pack densely; 30 % is safe.
            if area <= 0 or self.n_robots * math.pi * (clearance / 2) ** 2 > 0.3 * area:
                raise ValueError(
                    f"{self.n_robots} {label} do not fit in the {self.name} spawn area of {max(area, 0):.1f} "
                    f"m^2 with {clearance:.2f} m clearance; use fewer robots or a larger arena_half_size_m"
                )

    def reset_world_at(self, env_index: int | None = None) -> None:
        """Draw new geometry, then robots (at rest) and goals uniformly in their spawn boxes.

        Robots keep ``spawn_clearance_m`` from each other, and goals from each other, in every
        environment (VMAS's batched rejection sampling, under the environment's seed).
        """
        self.reset_geometry(env_index)
        clearance = self.spawn_clearance_m()
        (robot_x, robot_y), (goal_x, goal_y) = self.spawn_boxes()
        ScenarioUtils.spawn_entities_randomly(
            self.robots, self.world, env_index, clearance, x_bounds=robot_x, y_bounds=robot_y
        )
        for robot in self.robots:
            robot.set_vel(torch.zeros(self.world.dim_p, device=self.world.device), batch_index=env_index)
        batch = self.world.batch_dim if env_index is None else 1
        goals = torch.zeros(batch, 0, self.world.dim_p, device=self.world.device)
        for _ in range(self.n_robots):
            goal = ScenarioUtils.find_random_pos_for_entity(
                goals, env_index, self.world, clearance, x_bounds=goal_x, y_bounds=goal_y
            )
            goals = torch.cat([goals, goal], dim=1)
        if env_index is None:
            self.goal_pos = goals
        else:
            self.goal_pos[env_index] = goals[0]

    def states(self) -> torch.Tensor:
        """Robot states ``(B, n, 4)`` ``[px, py, vx, vy]``."""
        return torch.stack([torch.cat([r.state.pos, r.state.vel], dim=-1) for r in self.robots], dim=1)

    def goal_positions(self) -> torch.Tensor:
        """Goal positions ``(B, n, 2)``."""
        return self.goal_pos

    def set_initial_conditions(
        self,
        states: torch.Tensor | None = None,
        goals: torch.Tensor | None = None,
        geometry: torch.Tensor | None = None,
    ) -> None:
        """Overwrite the robots' states ``(B, n, 4)``, goals ``(B, n, 2)`` and/or geometry ``(B, E)``.

        Anything left ``None`` keeps its current (e.g. randomly reset) value.
        """
        batch, n = self.world.batch_dim, self.n_robots
        expected = {
            "states": (batch, n, 4),
            "goals": (batch, n, 2),
            "geometry": (batch, self.geometry.shape[1]),
        }
        for label, value in (("states", states), ("goals", goals), ("geometry", geometry)):
            if value is not None and tuple(value.shape) != expected[label]:
                raise ValueError(
                    f"initial {label} have shape {tuple(value.shape)}, expected {expected[label]}"
                )
        device = self.world.device
        if states is not None:
            states = states.to(device, torch.float32)
            for i, robot in enumerate(self.robots):
                robot.set_pos(states[:, i, :2].contiguous(), batch_index=None)
                robot.set_vel(states[:, i, 2:].contiguous(), batch_index=None)
        if goals is not None:
            self.goal_pos = goals.to(device, torch.float32).clone()
        if geometry is not None:
            self.set_geometry(geometry.to(device, torch.float32))

    def observation(self, agent: Agent) -> torch.Tensor:
        goal = self.goal_pos[:, self.robots.index(agent)]
        return torch.cat([agent.state.pos, agent.state.vel, agent.state.pos - goal, self.geometry], dim=-1)

    def reward(self, agent: Agent) -> torch.Tensor:
        goal = self.goal_pos[:, self.robots.index(agent)]
        return -torch.linalg.vector_norm(agent.state.pos - goal, dim=-1)

    def done(self) -> torch.Tensor:
        distance = torch.linalg.vector_norm(self.states()[..., :2] - self.goal_pos, dim=-1)
        return (distance <= self.goal_tolerance_m).all(dim=-1)

    def extra_render(self, env_index: int = 0) -> list:
        from vmas.simulator import rendering

        geoms = []
        for i, goal in enumerate(self.goal_pos[env_index].tolist()):
            circle = rendering.make_circle(GOAL_RADIUS_M)
            transform = rendering.Transform()
            transform.set_translation(*goal)
            circle.add_attr(transform)
            circle.set_color(*PALETTE[i % len(PALETTE)])
            geoms.append(circle)
        return geoms
