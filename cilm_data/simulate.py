"""Batched closed-loop rollouts in VMAS: one function for generating demonstrations and for evaluation.

:func:`simulate` builds a cilm scenario in VMAS with ``num_envs`` environments, starts it from a
seeded random reset or from given states, goals and geometry, and steps it with a controller (an
:class:`~cilm_data.experts.Expert`, a policy, any ``(states, goals, geometry) -> accel`` callable)
through VMAS's fast path: ``agent.action.u = a``, ``agent.dynamics.process_action()``,
``world.step()``, with accelerations clamped to the limit. It also measures each episode's quality.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
import vmas
from tqdm import tqdm

from cilm_data.physics import Physics
from cilm_data.scenarios import make_scenario
from cilm_data.schema import check_scenario, geometry_dim

Controller = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]


@dataclass
class SimResult:
    """A batch of simulated episodes and their quality figures.

    Args:
        states: ``(B, K+1, n, 4)`` robot states, frame 0 is the start.
        actions: ``(B, K+1, n, 2)`` applied (clamped) accelerations, m/s^2; frame k's command took
            frame k to k+1; the last frame's is the controller's command there, not applied.
        goals: ``(B, n, 2)``.
        geometry: ``(B, E)``.
        final_distance_m: ``(B, n)`` distance of each robot to its goal at the last frame.
        min_separation_m: ``(B,)`` smallest centre distance between two robots over the episode
            (``inf`` with one robot).
        robot_collisions: int64 ``(B,)`` robot-robot collisions: the number of times a pair's
            centre distance drops below ``2 r``.
        max_obstacle_penetration_m: ``(B,)`` deepest reach of a robot into an obstacle.
        success: bool ``(B,)`` every robot within the goal tolerance at the last frame.
        collided: bool ``(B,)`` two robots closer than ``2 r`` or a robot inside an obstacle at some frame.
    """

    states: torch.Tensor
    actions: torch.Tensor
    goals: torch.Tensor
    geometry: torch.Tensor
    final_distance_m: torch.Tensor
    min_separation_m: torch.Tensor
    robot_collisions: torch.Tensor
    max_obstacle_penetration_m: torch.Tensor
    success: torch.Tensor
    collided: torch.Tensor

    @property
    def num_envs(self) -> int:
        return self.states.shape[0]


class _QualityTracker:
    """Running per-episode separation, collision and penetration figures, one frame at a time."""

    def __init__(self, batch: int, n: int, radius_m: float, device: torch.device):
        self.contact_m = 2 * radius_m
        self.min_separation = torch.full((batch,), torch.inf, device=device)
        self.collisions = torch.zeros(batch, dtype=torch.int64, device=device)
        self.penetration = torch.zeros(batch, device=device)
        self.pairs = torch.triu_indices(n, n, offset=1, device=device)
        self.touching = torch.zeros(batch, self.pairs.shape[1], dtype=torch.bool, device=device)

    def update(self, positions: torch.Tensor, penetration: torch.Tensor) -> None:
        if self.pairs.shape[1]:
            distance = torch.linalg.vector_norm(
                positions[:, self.pairs[0]] - positions[:, self.pairs[1]], dim=-1
            )
            self.min_separation = torch.minimum(self.min_separation, distance.min(dim=-1).values)
            touching = distance < self.contact_m
            self.collisions += (touching & ~self.touching).sum(dim=-1)
            self.touching = touching
        self.penetration = torch.maximum(self.penetration, penetration.max(dim=-1).values)


def _check_given(name: str, value: torch.Tensor | None, shape: tuple[int, ...]) -> torch.Tensor | None:
    if value is None:
        return None
    value = torch.as_tensor(value, dtype=torch.float32)
    if tuple(value.shape) != shape:
        raise ValueError(f"{name} has shape {tuple(value.shape)}, expected {shape}")
    if not torch.isfinite(value).all():
        raise ValueError(f"{name} contains NaN or infinite values")
    return value


def simulate(
    scenario: str,
    controller: Controller,
    n_robots: int,
    steps: int,
    num_envs: int,
    physics: Physics | None = None,
    seed: int | None = None,
    initial_states: torch.Tensor | None = None,
    goals: torch.Tensor | None = None,
    geometry: torch.Tensor | None = None,
    contacts: bool = True,
    progress: bool = False,
    goal_tolerance_m: float = 0.25,
    device: torch.device | str = "cpu",
) -> SimResult:
    """Roll ``controller`` out in ``num_envs`` VMAS environments of ``scenario`` for ``steps`` steps.

    Args:
        scenario: Scenario name (``schema.SCENARIOS``).
        controller: ``controller(states (B, n, 4), goals (B, n, 2), geometry (B, E)) -> (B, n, 2)``
            accelerations in m/s^2; its ``reset(goals, geometry)`` is called first if it has one.
        n_robots: Team size ``n``.
        steps: Number of steps ``K``; the result has ``K + 1`` frames.
        num_envs: Number of environments ``B``.
        physics: The robot model (default ``Physics()``).
        seed: Seed of VMAS's random reset (robots, goals, geometry); ``None`` continues VMAS's
            global random state.
        initial_states: ``(B, n, 4)`` start states instead of the random ones.
        goals: ``(B, n, 2)`` goals instead of the random ones.
        geometry: ``(B, E)`` scenario geometry instead of the random one (passage: the wall
            thickness must be the same in every environment).
        contacts: Robot/robot and robot/wall contact forces on.
        progress: Show a tqdm bar over steps.
        goal_tolerance_m: Success radius around each goal, metres.
        device: Torch device of the simulation.
    """
    check_scenario(scenario)
    physics = physics if physics is not None else Physics()
    if n_robots < 1 or steps < 1 or num_envs < 1:
        raise ValueError(
            f"need n_robots >= 1, steps >= 1 and num_envs >= 1; got {n_robots}, {steps}, {num_envs}"
        )
    n, e = n_robots, geometry_dim(scenario)
    initial_states = _check_given("initial_states", initial_states, (num_envs, n, 4))
    goals = _check_given("goals", goals, (num_envs, n, 2))
    geometry = _check_given("geometry", geometry, (num_envs, e))
    scenario_kwargs = {}
    if geometry is not None and e:
        scenario_kwargs["wall_thickness_m"] = float(geometry[0, 3])

    env = vmas.make_env(
        make_scenario(scenario),
        num_envs=num_envs,
        device=device,
        continuous_actions=True,
        seed=seed,
        n_robots=n,
        physics=physics,
        contacts=contacts,
        goal_tolerance_m=goal_tolerance_m,
        **scenario_kwargs,
    )
    world, cilm_scenario = env.world, env.scenario
    cilm_scenario.set_initial_conditions(initial_states, goals, geometry)
    goal_positions = cilm_scenario.goal_positions().clone()
    scene = cilm_scenario.geometry.clone()
    limit = physics.accel_limit_mps2

    reset = getattr(controller, "reset", None)
    if callable(reset):
        reset(goal_positions, scene)

    states = torch.empty(num_envs, steps + 1, n, 4, device=world.device)
    actions = torch.empty(num_envs, steps + 1, n, 2, device=world.device)
    quality = _QualityTracker(num_envs, n, physics.robot_radius_m, world.device)
    with torch.no_grad():
        current = cilm_scenario.states()
        for k in tqdm(range(steps + 1), desc=f"simulating {scenario}", disable=not progress, leave=False):
            states[:, k] = current
            quality.update(current[..., :2], cilm_scenario.obstacle_penetration_m(current[..., :2], scene))
            accel = torch.as_tensor(controller(current, goal_positions, scene), dtype=torch.float32)
            accel = accel.to(world.device).clamp(-limit, limit)
            if tuple(accel.shape) != (num_envs, n, 2):
                raise ValueError(
                    f"controller returned shape {tuple(accel.shape)}, expected {(num_envs, n, 2)}"
                )
            actions[:, k] = accel
            if k == steps:
                break
            for i, robot in enumerate(cilm_scenario.robots):
                robot.action.u = accel[:, i].contiguous()
                robot.dynamics.process_action()
            world.step()
            current = cilm_scenario.states()

    final_distance = torch.linalg.vector_norm(states[:, -1, :, :2] - goal_positions, dim=-1)
    collided = (quality.min_separation < quality.contact_m) | (quality.penetration > 0)
    return SimResult(
        states=states,
        actions=actions,
        goals=goal_positions,
        geometry=scene,
        final_distance_m=final_distance,
        min_separation_m=quality.min_separation,
        robot_collisions=quality.collisions,
        max_obstacle_penetration_m=quality.penetration,
        success=(final_distance <= goal_tolerance_m).all(dim=-1),
        collided=collided,
    )
