"""With contacts off, VMAS stepping a cilm scenario equals ``cilm_data.physics.step`` to 1e-5."""

from __future__ import annotations

import pytest
import torch

from cilm_data.physics import Physics, step
from cilm_data.simulate import simulate


class Replay:
    """Plays back pre-drawn accelerations ``(K+1, B, n, 2)``, one frame per call."""

    def __init__(self, accelerations: torch.Tensor):
        self.accelerations = accelerations
        self.k = 0

    def reset(self, goals: torch.Tensor, geometry: torch.Tensor) -> None:
        self.k = 0

    def __call__(self, states: torch.Tensor, goals: torch.Tensor, geometry: torch.Tensor) -> torch.Tensor:
        accel = self.accelerations[self.k]
        self.k += 1
        return accel


# With drag 0.2 per step the terminal speed at full command is 0.71 m/s, so that case lowers the limit.
@pytest.mark.parametrize(
    ("scenario", "physics"), [("navigation", Physics()), ("passage", Physics(drag=0.2, max_speed_mps=0.5))]
)
def test_vmas_rollout_matches_physics_step(scenario: str, physics: Physics) -> None:
    batch, n, steps = 6, 5, 150
    limit = physics.accel_limit_mps2
    generator = torch.Generator().manual_seed(3)
    # Random commands up to twice the limit; robot 0 pushes diagonally at full force all along, so
    # it reaches the speed limit and then the arena corner.
    accelerations = (torch.rand(steps + 1, batch, n, 2, generator=generator) * 2 - 1) * 2 * limit
    accelerations[:, :, 0] = 1.5 * limit

    result = simulate(
        scenario, Replay(accelerations), n, steps, batch, physics=physics, seed=0, contacts=False
    )

    torch.testing.assert_close(result.actions, accelerations.transpose(0, 1).clamp(-limit, limit))
    predicted = result.states[:, 0]
    worst = 0.0
    for k in range(steps):
        predicted = step(predicted, accelerations[k], physics)
        worst = max(worst, (predicted - result.states[:, k + 1]).abs().max().item())
    assert worst < 1e-5

    # The rollout exercised every clamp of the model.
    assert (accelerations.abs() > limit).any()
    speed = torch.linalg.vector_norm(result.states[..., 2:], dim=-1)
    assert (speed > physics.max_speed_mps - 1e-5).any()
    assert (result.states[..., :2].abs() >= physics.arena_half_size_m - 1e-6).any()
