"""The robot model shared by the VMAS scenarios, the training rollouts and the evaluation.

A robot is a holonomic point mass of unit mass. Each step of period ``dt_s`` VMAS does, in order
(``vmas.simulator.core.World._integrate_state`` with one substep):

1. ``v <- (1 - drag) v``  (drag is a fraction removed per step, not per second);
2. ``v <- v + a dt``, with the command ``a`` clamped per axis to ``±accel_limit_mps2``;
3. ``|v|`` clamped to ``max_speed_mps``;
4. ``p <- p + v dt``, then clamped to the arena ``±arena_half_size_m``.

:func:`step` is that update in batched, differentiable torch. With contacts off it matches VMAS
stepping the same actions to 1e-5 (``tests/test_physics.py``).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, fields
from typing import Any

import torch


@dataclass(frozen=True)
class Physics:
    """Parameters of the robot model; saved with every dataset and checkpoint.

    Args:
        dt_s: Sampling and integration period T, seconds.
        accel_limit_mps2: Per-axis limit on the acceleration command, m/s^2.
        max_speed_mps: Limit on the speed (velocity norm), m/s.
        drag: Fraction of the velocity removed at the start of every step, in [0, 1).
        robot_radius_m: Robot radius, metres (collisions, contacts and rendering).
        arena_half_size_m: Positions are clamped to ``[-h, h]`` on both axes, metres.
    """

    dt_s: float = 0.05
    accel_limit_mps2: float = 2.0
    max_speed_mps: float = 1.0
    drag: float = 0.0
    robot_radius_m: float = 0.1
    arena_half_size_m: float = 2.5

    def __post_init__(self) -> None:
        positive = ("dt_s", "accel_limit_mps2", "max_speed_mps", "robot_radius_m", "arena_half_size_m")
        for name in positive:
            if not getattr(self, name) > 0:
                raise ValueError(f"physics {name} must be > 0, got {getattr(self, name)}")
        if not 0 <= self.drag < 1:
            raise ValueError(f"physics drag must be in [0, 1), got {self.drag}")

    @property
    def fps(self) -> int:
        """Frames per second ``1 / dt_s``, rounded to an integer as LeRobot stores it."""
        return round(1.0 / self.dt_s)

    def to_dict(self) -> dict[str, float]:
        return asdict(self)

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> Physics:
        """Build from a dict, rejecting unknown keys so that typos are not silently ignored."""
        known = {f.name for f in fields(cls)}
        unknown = set(values) - known
        if unknown:
            raise ValueError(f"unknown physics keys {sorted(unknown)}; known keys are {sorted(known)}")
        return cls(**{k: float(v) for k, v in values.items()})

    def mismatch(self, other: Physics, rtol: float = 1e-6) -> list[str]:
        """Names of the parameters that differ between ``self`` and ``other``."""
        return [
            f.name
            for f in fields(self)
            if abs(getattr(self, f.name) - getattr(other, f.name))
            > rtol * max(1.0, abs(getattr(self, f.name)))
        ]

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)


def clamp_norm(vectors: torch.Tensor, max_norm: float) -> torch.Tensor:
    """Scale the last-axis vectors whose norm exceeds ``max_norm`` back onto that norm.

    Same rule as VMAS's ``TorchUtils.clamp_with_norm``, written so that gradients stay finite at 0.
    """
    norm = vectors.norm(dim=-1, keepdim=True)
    scale = torch.where(norm > max_norm, max_norm / norm.clamp_min(1e-12), torch.ones_like(norm))
    return vectors * scale


def step(states: torch.Tensor, accel_mps2: torch.Tensor, physics: Physics) -> torch.Tensor:
    """Advance robot states by one period.

    Args:
        states: ``(..., n, 4)`` ``[px, py, vx, vy]``, metres and m/s.
        accel_mps2: ``(..., n, 2)`` acceleration commands, clamped here per axis.
        physics: The robot model.

    Returns:
        ``(..., n, 4)`` the states one period later.
    """
    accel = accel_mps2.clamp(-physics.accel_limit_mps2, physics.accel_limit_mps2)
    velocity = states[..., 2:] * (1.0 - physics.drag) + accel * physics.dt_s
    velocity = clamp_norm(velocity, physics.max_speed_mps)
    half = physics.arena_half_size_m
    position = (states[..., :2] + velocity * physics.dt_s).clamp(-half, half)
    return torch.cat([position, velocity], dim=-1)


def finite_difference_accel(states: torch.Tensor, physics: Physics) -> torch.Tensor:
    """Acceleration that took each frame's velocity to the next one, as :func:`step` would apply it.

    Args:
        states: ``(K+1, n, 4)`` a trajectory sampled at ``physics.dt_s``.

    Returns:
        ``(K+1, n, 2)`` accelerations, m/s^2; the last frame repeats the one before it.
    """
    velocity = states[..., 2:]
    accel = (velocity[1:] - (1.0 - physics.drag) * velocity[:-1]) / physics.dt_s
    return torch.cat([accel, accel[-1:]], dim=0) if accel.shape[0] else torch.zeros_like(velocity)
