"""Expert controllers behind one protocol, :class:`Expert`, and a registry by name.

``make_expert("orca", physics=physics)`` is the default expert for generation;
``make_expert("potential_field")`` the paper's potential-field controller; any callable
``(states, goals, geometry) -> accel`` becomes an expert through :class:`CallableExpert`.
"""

from __future__ import annotations

from typing import Any

from cilm_data.experts.base import Expert, track_velocity
from cilm_data.experts.callable import CallableExpert
from cilm_data.experts.orca import OrcaConfig, OrcaExpert
from cilm_data.experts.planning import PlannerConfig
from cilm_data.experts.potential_field import PotentialFieldConfig, PotentialFieldExpert

EXPERTS: dict[str, type] = {OrcaExpert.name: OrcaExpert, PotentialFieldExpert.name: PotentialFieldExpert}


def make_expert(name: str, **kwargs: Any) -> Expert:
    """A new expert of the given registered name; ``kwargs`` go to its constructor (e.g. ``physics``)."""
    if name not in EXPERTS:
        raise ValueError(f"unknown expert {name!r}: choose one of {', '.join(EXPERTS)}")
    return EXPERTS[name](**kwargs)


__all__ = [
    "EXPERTS",
    "CallableExpert",
    "Expert",
    "OrcaConfig",
    "OrcaExpert",
    "PlannerConfig",
    "PotentialFieldConfig",
    "PotentialFieldExpert",
    "make_expert",
    "track_velocity",
]
