"""The VMAS scenarios: placement, seeding, the per-environment passage gap, contacts, given starts."""

from __future__ import annotations

import pytest
import torch
import vmas

from cilm_data.experts import CallableExpert
from cilm_data.physics import Physics
from cilm_data.scenarios import PassageScenario, make_scenario
from cilm_data.scenarios.passage import GAP_BORDER_CLEARANCE_M
from cilm_data.schema import geometry_dim
from cilm_data.simulate import simulate

PHYSICS = Physics()
RADIUS = PHYSICS.robot_radius_m


def make(name: str, num_envs: int = 16, seed: int = 0, **kwargs):
    return vmas.make_env(make_scenario(name), num_envs=num_envs, seed=seed, **kwargs)


def pair_distances(points: torch.Tensor) -> torch.Tensor:
    """Centre distances of all distinct pairs, ``(B, n(n-1)/2)``."""
    n = points.shape[1]
    i, j = torch.triu_indices(n, n, offset=1)
    return torch.linalg.vector_norm(points[:, i] - points[:, j], dim=-1)


@pytest.mark.parametrize("name", ["navigation", "passage"])
@pytest.mark.parametrize("n", [1, 6, 48])
def test_spawn_is_inside_the_arena_without_overlap(name: str, n: int) -> None:
    env = make(name, n_robots=n)
    scenario = env.scenario
    states, goals = scenario.states(), scenario.goal_positions()
    assert states.shape == (16, n, 4) and goals.shape == (16, n, 2)
    assert (states[..., 2:] == 0).all()
    clearance = scenario.spawn_clearance_m()
    assert clearance >= 2 * RADIUS
    if n > 1:
        assert pair_distances(states[..., :2]).min() >= clearance - 1e-6
        assert pair_distances(goals).min() >= clearance - 1e-6
    inside = PHYSICS.arena_half_size_m - RADIUS
    assert states[..., :2].abs().max() <= inside and goals.abs().max() <= inside
    if name == "passage":
        surface = scenario.wall_thickness_m / 2 + RADIUS
        assert (states[..., 1] < -surface).all() and (goals[..., 1] > surface).all()


def test_reset_is_reproducible_from_the_seed() -> None:
    def draw(seed: int) -> tuple[torch.Tensor, ...]:
        scenario = make("passage", seed=seed, n_robots=6).scenario
        return scenario.states(), scenario.goal_positions(), scenario.geometry

    first, again, other = draw(5), draw(5), draw(6)
    for a, b, c in zip(first, again, other, strict=True):
        assert torch.equal(a, b)
        assert not torch.equal(a, c)


def test_passage_gap_differs_across_environments_and_matches_the_walls() -> None:
    env = make("passage", num_envs=8, n_robots=2)
    scenario: PassageScenario = env.scenario
    geometry = scenario.geometry.clone()
    assert geometry.shape == (8, geometry_dim("passage"))
    gap_x = geometry[:, 0]
    assert gap_x.unique().numel() == 8
    limit = PHYSICS.arena_half_size_m - scenario.gap_width_m / 2 - GAP_BORDER_CLEARANCE_M
    assert gap_x.abs().max() <= limit
    assert torch.equal(geometry[:, 1:], torch.tensor([0.0, 0.6, 0.1]).expand(8, 3))
    # The walls' inner ends bound the gap in every environment.
    left, right = scenario.walls
    half_length = scenario.wall_length_m / 2
    torch.testing.assert_close(left.state.pos[:, 0] + half_length, gap_x - 0.3)
    torch.testing.assert_close(right.state.pos[:, 0] - half_length, gap_x + 0.3)
    # A single-environment reset draws a new gap for that environment only.
    env.reset_at(3)
    assert torch.equal(scenario.geometry[[0, 1, 2, 4]], geometry[[0, 1, 2, 4]])
    assert scenario.geometry[3, 0] != gap_x[3]
    torch.testing.assert_close(left.state.pos[3, 0] + half_length, scenario.geometry[3, 0] - 0.3)


def push(direction: tuple[float, float]) -> CallableExpert:
    accel = torch.tensor(direction) * PHYSICS.accel_limit_mps2
    return CallableExpert(lambda states, goals, geometry: accel.expand(*states.shape[:-1], 2))


@pytest.mark.parametrize("contacts", [True, False])
def test_wall_blocks_robots_only_with_contacts(contacts: bool) -> None:
    # One robot 1 m to the side of the gap, driven straight up into the wall.
    states = torch.tensor([[[1.0, -0.6, 0.0, 0.0]]])
    goals = torch.tensor([[[1.0, 1.0]]])
    geometry = torch.tensor([[0.0, 0.0, 0.6, 0.1]])
    result = simulate(
        "passage",
        push((0.0, 1.0)),
        1,
        60,
        1,
        initial_states=states,
        goals=goals,
        geometry=geometry,
        contacts=contacts,
    )
    heights = result.states[0, :, 0, 1]
    assert result.collided[0]
    if contacts:
        # VMAS contacts are soft penalty forces: the robot dents the wall but never crosses it.
        assert heights.max() < 0
    else:
        assert heights[-1] > 0.5


@pytest.mark.parametrize("contacts", [True, False])
def test_robots_collide_only_with_contacts(contacts: bool) -> None:
    states = torch.tensor([[[-1.0, 0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0]]])
    goals = torch.tensor([[[1.0, 0.0], [-1.0, 0.0]]])

    def head_on(states, goals, geometry):
        return torch.tensor([[[2.0, 0.0], [-2.0, 0.0]]])

    result = simulate(
        "navigation", CallableExpert(head_on), 2, 60, 1, initial_states=states, goals=goals, contacts=contacts
    )
    assert result.collided[0] and result.robot_collisions[0] >= 1
    order = result.states[0, :, 0, 0] < result.states[0, :, 1, 0]
    if contacts:
        # Soft contacts let the discs overlap at 2 m/s closing speed, but they bounce back.
        assert order.all()
        assert result.min_separation_m[0] > 0.02
    else:
        assert not order[-1]


def test_simulation_starts_from_given_states_goals_and_geometry() -> None:
    generator = torch.Generator().manual_seed(0)
    states = torch.zeros(3, 2, 4)
    states[:, 0, :2] = torch.tensor([-1.0, -1.0])
    states[:, 1, :2] = torch.tensor([1.0, -1.5])
    states[:, :, 2:] = torch.rand(3, 2, 2, generator=generator) * 0.2
    goals = torch.tensor([[-1.0, 1.0], [1.0, 1.5]]).expand(3, 2, 2).clone()
    geometry = torch.tensor([[-1.0, 0.2, 0.8, 0.1], [0.0, 0.0, 0.6, 0.1], [1.0, -0.2, 0.5, 0.1]])
    result = simulate(
        "passage", push((0.0, 0.0)), 2, 3, 3, initial_states=states, goals=goals, geometry=geometry, seed=1
    )
    assert torch.equal(result.states[:, 0], states)
    assert torch.equal(result.goals, goals)
    assert torch.equal(result.geometry, geometry)
    with pytest.raises(ValueError, match="initial_states has shape"):
        simulate("passage", push((0.0, 0.0)), 2, 3, 2, initial_states=states)
    with pytest.raises(ValueError, match="wall thickness"):
        env = make("passage", num_envs=3, n_robots=2)
        env.scenario.set_initial_conditions(geometry=geometry * torch.tensor([1.0, 1.0, 1.0, 2.0]))


def test_observations_and_done() -> None:
    env = make("passage", num_envs=4, n_robots=3)
    observations = env.reset()
    assert len(observations) == 3
    assert observations[0].shape == (4, 6 + geometry_dim("passage"))
    assert not env.scenario.done().any()
    env.scenario.set_initial_conditions(
        states=torch.cat([env.scenario.goal_positions(), torch.zeros(4, 3, 2)], dim=-1)
    )
    assert env.scenario.done().all()


def test_bad_scenario_arguments_are_rejected() -> None:
    with pytest.raises(ValueError, match="not used by the scenario"):
        make("navigation", n_robots=2, n_agent=3)
    with pytest.raises(ValueError, match="do not fit"):
        make("passage", num_envs=1, n_robots=400)
    with pytest.raises(ValueError, match="n_robots must be >= 1"):
        make("navigation", n_robots=0)
    with pytest.raises(ValueError, match="unknown scenario"):
        make_scenario("maze")
