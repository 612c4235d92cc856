"""ORCA expert: reciprocal collision avoidance (RVO2, PyPI ``pyrvo``) around planned waypoints.

One ``pyrvo.RVOSimulator`` per environment, built at :meth:`OrcaExpert.reset` with the passage wall
as two polygon obstacles. Every step the robots' true positions and velocities are written into it,
the planner's velocities become ORCA's preferred velocities, one ORCA step picks collision-free
velocities, and :func:`~cilm_data.experts.base.track_velocity` turns them into accelerations.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pyrvo
import torch

from cilm_data.experts.base import track_velocity
from cilm_data.experts.planning import PlannerConfig, approach_velocity, plan
from cilm_data.physics import Physics

# A robot whose true state is within this of ORCA's own prediction is not rewritten, m and m/s.
STATE_TOLERANCE = 1e-6


@dataclass(frozen=True)
class OrcaConfig:
    """ORCA parameters.

    Args:
        radius_margin_m: ORCA plans with the robot radius plus this margin, metres; it absorbs the
            acceleration limit that ORCA does not model.
        time_horizon_s: How far ahead ORCA keeps clear of other robots, seconds.
        obstacle_time_horizon_s: How far ahead ORCA keeps clear of walls, seconds.
        neighbour_distance_m: Robots farther than this are ignored, metres.
        max_neighbours: At most this many nearest robots are considered.
        stall_speed_mps: A robot slower than this while still ``stall_distance_m`` from its target
            counts as stalled, m/s.
        stall_distance_m: See ``stall_speed_mps``, metres.
        stall_radius_margin_m: A stalled robot plans with this smaller margin, so that it fits
            through gaps between robots resting on their goals (it moves slowly, so the full
            margin is not needed), metres.
        planner: Waypoints, speed profile and queueing.
    """

    radius_margin_m: float = 0.03
    time_horizon_s: float = 1.0
    obstacle_time_horizon_s: float = 0.4
    neighbour_distance_m: float = 1.5
    max_neighbours: int = 10
    stall_speed_mps: float = 0.1
    stall_distance_m: float = 0.2
    stall_radius_margin_m: float = 0.005
    planner: PlannerConfig = field(default_factory=PlannerConfig)

    def __post_init__(self) -> None:
        positive = ("time_horizon_s", "obstacle_time_horizon_s", "neighbour_distance_m")
        for name in positive:
            if not getattr(self, name) > 0:
                raise ValueError(f"ORCA {name} must be > 0, got {getattr(self, name)}")
        if not 0 <= self.stall_radius_margin_m <= self.radius_margin_m:
            raise ValueError("ORCA needs 0 <= stall_radius_margin_m <= radius_margin_m")
        if self.max_neighbours < 1 or self.stall_speed_mps < 0 or self.stall_distance_m < 0:
            raise ValueError("ORCA needs max_neighbours >= 1 and non-negative stall thresholds")


def wall_polygons(geometry: list[float], reach_m: float) -> list[list[tuple[float, float]]]:
    """The two wall halves as counter-clockwise rectangles, each ``reach_m`` long (RVO2's convention)."""
    gap_x, wall_y, gap_width, thickness = geometry
    bottom, top = wall_y - thickness / 2, wall_y + thickness / 2
    left, right = gap_x - gap_width / 2, gap_x + gap_width / 2
    return [
        [(left - reach_m, bottom), (left, bottom), (left, top), (left - reach_m, top)],
        [(right, bottom), (right + reach_m, bottom), (right + reach_m, top), (right, top)],
    ]


class OrcaExpert:
    """The default expert: ORCA with passage waypoints and queueing.

    It keeps per-episode state (the ORCA simulators, which robots are stalled): call :meth:`reset`
    before each batch of episodes; a call with a new batch shape resets it.

    Args:
        physics: The robot model (radius, limits, period).
        config: ORCA and planner parameters.
    """

    name = "orca"

    def __init__(self, physics: Physics | None = None, config: OrcaConfig | None = None):
        self.physics = physics if physics is not None else Physics()
        self.config = config if config is not None else OrcaConfig()
        self._simulators: list[pyrvo.RVOSimulator] = []
        self._shape: tuple[int, int] | None = None
        self._stalled = np.zeros((0, 0), dtype=bool)
        self._predicted = np.zeros((0, 0, 4), dtype=np.float32)

    def reset(self, goals: torch.Tensor, geometry: torch.Tensor) -> None:
        batch, n = goals.shape[:2]
        physics, config = self.physics, self.config
        reach = 4 * physics.arena_half_size_m
        rows = geometry.detach().cpu().tolist()
        self._simulators = []
        for b in range(batch):
            simulator = pyrvo.RVOSimulator()
            simulator.set_time_step(physics.dt_s)
            simulator.set_agent_defaults(
                config.neighbour_distance_m,
                min(config.max_neighbours, max(n - 1, 1)),
                config.time_horizon_s,
                config.obstacle_time_horizon_s,
                physics.robot_radius_m + config.radius_margin_m,
                physics.max_speed_mps,
            )
            for _ in range(n):
                simulator.add_agent((0.0, 0.0))
            if rows[b]:
                for polygon in wall_polygons(rows[b], reach):
                    simulator.add_obstacle(polygon)
                simulator.process_obstacles()
            self._simulators.append(simulator)
        self._shape = (batch, n)
        self._stalled = np.zeros((batch, n), dtype=bool)
        self._predicted = np.full((batch, n, 4), np.inf, dtype=np.float32)

    def __call__(self, states: torch.Tensor, goals: torch.Tensor, geometry: torch.Tensor) -> torch.Tensor:
        batch, n = states.shape[:2]
        if self._shape != (batch, n):
            self.reset(goals, geometry)
        positions = states[..., :2]
        the_plan = plan(positions, goals, geometry, self.physics, self.config.planner)
        preferred = approach_velocity(positions, the_plan, self.physics, self.config.planner)
        self._unstall(states, the_plan.targets)
        # numpy's tolist and array constructors are several times faster than torch's for this.
        cpu_states = states.detach().cpu().numpy()
        # ORCA already holds the state it predicted last step; rewrite only the robots whose true
        # state differs (clamped acceleration, contacts, arena bound), saving most binding calls.
        stale = (np.abs(cpu_states - self._predicted) > STATE_TOLERANCE).any(axis=-1)
        rows = np.concatenate([cpu_states, preferred.detach().cpu().numpy()], axis=-1).tolist()
        chosen = []
        for simulator, env_rows, env_stale in zip(self._simulators, rows, stale.tolist(), strict=True):
            for i in range(n):
                row = env_rows[i]
                if env_stale[i]:
                    simulator.set_agent_position(i, row[0:2])
                    simulator.set_agent_velocity(i, row[2:4])
                simulator.set_agent_pref_velocity(i, row[4:6])
            simulator.do_step()
            chosen.append([simulator.get_agent_velocity(i).to_tuple() for i in range(n)])
        velocity = np.array(chosen, dtype=np.float32)
        orca_positions = np.where(stale[..., None], cpu_states[..., :2], self._predicted[..., :2])
        dt = np.float32(self.physics.dt_s)
        self._predicted = np.concatenate([orca_positions + velocity * dt, velocity], axis=-1)
        return track_velocity(
            torch.from_numpy(velocity).to(states.device, states.dtype), states, self.physics
        )

    def _unstall(self, states: torch.Tensor, targets: torch.Tensor) -> None:
        """Shrink stalled robots' ORCA radius, and restore it once they move again."""
        config, radius = self.config, self.physics.robot_radius_m
        speed = torch.linalg.vector_norm(states[..., 2:], dim=-1)
        distance = torch.linalg.vector_norm(targets - states[..., :2], dim=-1)
        stalled = ((speed < config.stall_speed_mps) & (distance > config.stall_distance_m)).cpu().numpy()
        for b, i in np.argwhere(stalled != self._stalled).tolist():
            margin = config.stall_radius_margin_m if stalled[b, i] else config.radius_margin_m
            self._simulators[b].set_agent_radius(i, radius + margin)
        self._stalled = stalled
