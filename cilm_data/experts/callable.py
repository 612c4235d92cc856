"""Any user controller (for example a trained BenchMARL policy) as an :class:`Expert`."""

from __future__ import annotations

from collections.abc import Callable

import torch

Controller = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]


class CallableExpert:
    """Wrap ``fn(states (B, n, 4), goals (B, n, 2), geometry (B, E)) -> accel (B, n, 2)``.

    The result may be any array-like; it is returned as a float32 tensor on the states' device.
    If ``fn`` has a ``reset(goals, geometry)`` method, :meth:`reset` forwards to it.

    Args:
        fn: The controller.
        name: Recorded as the expert's name in episode metadata.
    """

    def __init__(self, fn: Controller, name: str = "callable"):
        if not callable(fn):
            raise ValueError(f"CallableExpert needs a callable, got {type(fn).__name__}")
        self.fn = fn
        self.name = name

    def reset(self, goals: torch.Tensor, geometry: torch.Tensor) -> None:
        reset = getattr(self.fn, "reset", None)
        if callable(reset):
            reset(goals, geometry)

    def __call__(self, states: torch.Tensor, goals: torch.Tensor, geometry: torch.Tensor) -> torch.Tensor:
        accel = torch.as_tensor(self.fn(states, goals, geometry), dtype=torch.float32, device=states.device)
        expected = (*states.shape[:-1], 2)
        if tuple(accel.shape) != expected:
            raise ValueError(
                f"controller {self.name!r} returned accelerations of shape {tuple(accel.shape)}, "
                f"expected {expected}"
            )
        return accel
