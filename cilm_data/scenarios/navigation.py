"""``navigation``: n robots and n goals at random in the open arena; each robot reaches its goal.

Robots and goals are drawn uniformly in the arena shrunk by one robot radius plus the spawn margin,
robots at least ``2 r + margin`` apart and goals at least ``2 r + margin`` apart. There is no
scenario geometry (``E = 0``).
"""

from __future__ import annotations

from cilm_data.scenarios.base import Box2D, CilmScenario


class NavigationScenario(CilmScenario):
    """The navigation task of the paper, in a ``2h x 2h`` arena (5 m x 5 m by default).

    Kwargs: those of :class:`~cilm_data.scenarios.base.CilmScenario`.
    """

    name = "navigation"

    def spawn_boxes(self) -> tuple[Box2D, Box2D]:
        limit = self.physics.arena_half_size_m - self.physics.robot_radius_m - self.spawn_margin_m
        box = ((-limit, limit), (-limit, limit))
        return box, box


if __name__ == "__main__":
    from vmas import render_interactively

    render_interactively(NavigationScenario(), control_two_agents=True)
