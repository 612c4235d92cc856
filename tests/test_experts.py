"""The experts: protocol, one-step velocity tracking, waypoints, and closed-loop quality in VMAS."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from cilm_data.experts import (
    CallableExpert,
    Expert,
    OrcaExpert,
    PlannerConfig,
    PotentialFieldExpert,
    make_expert,
    track_velocity,
)
from cilm_data.experts.planning import plan
from cilm_data.physics import Physics, step
from cilm_data.simulate import simulate

PHYSICS = Physics()
GEOMETRY = torch.tensor([[0.0, 0.0, 0.6, 0.1]])


def test_experts_follow_the_protocol_and_registry() -> None:
    for name, cls in (("orca", OrcaExpert), ("potential_field", PotentialFieldExpert)):
        expert = make_expert(name, physics=PHYSICS)
        assert isinstance(expert, cls) and isinstance(expert, Expert)
        assert expert.name == name
    assert isinstance(CallableExpert(lambda s, g, e: s[..., 2:]), Expert)
    with pytest.raises(ValueError, match="unknown expert 'rvo'"):
        make_expert("rvo")


def test_track_velocity_reaches_reachable_velocities_in_one_step() -> None:
    physics = Physics(drag=0.1)
    generator = torch.Generator().manual_seed(0)
    states = torch.cat([torch.zeros(64, 3, 2), torch.rand(64, 3, 2, generator=generator) - 0.5], dim=-1)
    nudge = (torch.rand(64, 3, 2, generator=generator) - 0.5) * 0.1
    desired = (1 - physics.drag) * states[..., 2:] + nudge
    reached = step(states, track_velocity(desired, states, physics), physics)[..., 2:]
    torch.testing.assert_close(reached, desired, atol=1e-6, rtol=0)
    # An unreachable velocity gives the full acceleration in its direction.
    far = torch.tensor([[[10.0, 0.0]]])
    accel = track_velocity(far, torch.zeros(1, 1, 4), physics)
    torch.testing.assert_close(accel, torch.tensor([[[physics.accel_limit_mps2, 0.0]]]))


def test_passage_plan_aligns_passes_and_queues() -> None:
    config = PlannerConfig()
    positions = torch.tensor(
        [
            [
                [0.02, -0.4],  # aligned under the gap, closest: straight for the exit point
                [0.4, -0.5],  # second closest: approach point, full speed
                [-0.6, -0.6],  # third closest and near the gap: approach point, queueing
                [1.5, -1.0],  # fourth, but far from the gap: approach point, full speed
                [0.0, 0.3],  # crossed: its goal
            ]
        ]
    )
    goals = torch.tensor([[[0.0, 1.5], [0.5, 2.0], [-1.0, 1.0], [1.0, 1.0], [0.2, 1.2]]])
    the_plan = plan(positions, goals, GEOMETRY, PHYSICS, config)
    surface = 0.05 + PHYSICS.robot_radius_m
    exit_point = torch.tensor([0.0, surface + config.exit_offset_m])
    approach_point = torch.tensor([0.0, -(surface + config.approach_offset_m)])
    torch.testing.assert_close(the_plan.targets[0, 0], exit_point)
    for robot in (1, 2, 3):
        torch.testing.assert_close(the_plan.targets[0, robot], approach_point)
    torch.testing.assert_close(the_plan.targets[0, 4], goals[0, 4])
    slow = config.queue_speed_fraction
    assert the_plan.speed_scale[0].tolist() == pytest.approx([1.0, 1.0, slow, 1.0, 1.0])
    # Navigation has no geometry: every robot heads for its goal at full speed.
    open_plan = plan(positions, goals, torch.zeros(1, 0), PHYSICS, config)
    assert torch.equal(open_plan.targets, goals) and (open_plan.speed_scale == 1).all()


@pytest.mark.parametrize("name", ["orca", "potential_field"])
def test_expert_commands_stay_within_the_limit(name: str) -> None:
    generator = torch.Generator().manual_seed(1)
    states = torch.cat(
        [torch.rand(4, 5, 2, generator=generator) * 4 - 2, torch.rand(4, 5, 2, generator=generator) - 0.5], -1
    )
    goals = torch.rand(4, 5, 2, generator=generator) * 4 - 2
    geometry = GEOMETRY.expand(4, 4)
    expert = make_expert(name, physics=PHYSICS)
    expert.reset(goals, geometry)
    accel = expert(states, goals, geometry)
    assert accel.shape == (4, 5, 2) and accel.dtype == torch.float32
    assert torch.linalg.vector_norm(accel, dim=-1).max() <= PHYSICS.accel_limit_mps2 + 1e-5


def test_orca_navigation_reaches_every_goal_without_overlap() -> None:
    result = simulate("navigation", OrcaExpert(PHYSICS), 6, 200, 8, physics=PHYSICS, seed=1)
    assert result.success.all()
    assert not result.collided.any()
    assert result.min_separation_m.min() >= 2 * PHYSICS.robot_radius_m


def test_orca_passage_crosses_through_the_gap() -> None:
    result = simulate("passage", OrcaExpert(PHYSICS), 6, 300, 8, physics=PHYSICS, seed=2)
    assert result.success.float().mean() >= 7 / 8
    assert not result.collided.any()
    assert (result.max_obstacle_penetration_m == 0).all()
    # Every robot crossed the wall inside the gap.
    heights = result.states[..., 1]
    crossing = (heights[:, :-1] < 0) & (heights[:, 1:] >= 0)
    gap_x = result.geometry[:, None, None, 0]
    x_at_crossing = result.states[:, 1:, :, 0]
    assert ((x_at_crossing - gap_x).abs()[crossing] < 0.3 - PHYSICS.robot_radius_m + 1e-3).all()


def test_potential_field_navigation_reaches_goals() -> None:
    result = simulate("navigation", PotentialFieldExpert(PHYSICS), 4, 200, 8, physics=PHYSICS, seed=3)
    assert result.success.float().mean() >= 7 / 8


def test_callable_expert_wraps_any_controller() -> None:
    calls = []

    class Controller:
        def reset(self, goals, geometry):
            calls.append(goals.shape)

        def __call__(self, states, goals, geometry):
            return np.asarray(goals - states[..., :2], dtype=np.float64)

    expert = CallableExpert(Controller(), name="p-control")
    states = torch.zeros(2, 3, 4)
    goals = torch.ones(2, 3, 2)
    expert.reset(goals, torch.zeros(2, 0))
    assert calls == [(2, 3, 2)]
    accel = expert(states, goals, torch.zeros(2, 0))
    assert accel.dtype == torch.float32 and torch.equal(accel, goals)
    with pytest.raises(ValueError, match="returned accelerations of shape"):
        CallableExpert(lambda s, g, e: s)(states, goals, torch.zeros(2, 0))
    with pytest.raises(ValueError, match="needs a callable"):
        CallableExpert(3)
