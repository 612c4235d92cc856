"""cilm's VMAS scenarios, one per module, and a lookup by name.

``vmas.make_env(make_scenario("passage"), num_envs=B, n_robots=12, physics=Physics())`` builds a
batched environment; :func:`cilm_data.simulate.simulate` drives one with a controller.
"""

from __future__ import annotations

from cilm_data.scenarios.base import CilmScenario
from cilm_data.scenarios.navigation import NavigationScenario
from cilm_data.scenarios.passage import PassageScenario, nearest_wall_points, wall_penetration_m
from cilm_data.schema import check_scenario

SCENARIO_CLASSES: dict[str, type[CilmScenario]] = {
    NavigationScenario.name: NavigationScenario,
    PassageScenario.name: PassageScenario,
}


def make_scenario(name: str) -> CilmScenario:
    """A new scenario object of the given name (one of ``schema.SCENARIOS``)."""
    return SCENARIO_CLASSES[check_scenario(name)]()


__all__ = [
    "SCENARIO_CLASSES",
    "CilmScenario",
    "NavigationScenario",
    "PassageScenario",
    "make_scenario",
    "nearest_wall_points",
    "wall_penetration_m",
]
