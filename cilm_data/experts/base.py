"""The expert protocol and the conversion from a planned velocity to an acceleration command."""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import torch

from cilm_data.physics import Physics, clamp_norm


@runtime_checkable
class Expert(Protocol):
    """A batched controller for a team: global state in, one acceleration per robot out.

    ``reset`` is called once per batch of episodes, before the first step; ``__call__`` at every
    step. All tensors are batched over environments on dim 0 and live on the caller's device.
    """

    def reset(self, goals: torch.Tensor, geometry: torch.Tensor) -> None:
        """Prepare for new episodes with goals ``(B, n, 2)`` and scenario geometry ``(B, E)``."""

    def __call__(self, states: torch.Tensor, goals: torch.Tensor, geometry: torch.Tensor) -> torch.Tensor:
        """Accelerations ``(B, n, 2)``, m/s^2, for states ``(B, n, 4)``."""


def track_velocity(desired_mps: torch.Tensor, states: torch.Tensor, physics: Physics) -> torch.Tensor:
    """The acceleration that reaches ``desired_mps`` ``(B, n, 2)`` in one step, norm-clamped to the limit.

    Exact one-step tracking of the robot model: ``v' = (1 - drag) v + a dt``, so
    ``a = (v_des - (1 - drag) v) / dt``; clamping the norm keeps the direction of the correction.
    """
    velocity = states[..., 2:]
    accel = (desired_mps - (1.0 - physics.drag) * velocity) / physics.dt_s
    return clamp_norm(accel, physics.accel_limit_mps2)
