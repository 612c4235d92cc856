"""Training schedulers for the rollout horizon ``K_e``: the paper's Training Scheduler (Sec. III-A.2).

Each scheduler is a pure function of its inputs; the policy keeps the step counter (and the adaptive
scheduler's state) in persistent buffers so that checkpoints and resumed runs continue the schedule.

- :class:`BabySteps`: ``K_e = min(k_max, k_start + c_k * floor(step / c_n))`` (the paper's schedule).
- :class:`Fixed`: a constant horizon (the paper's non-curriculum baseline uses ``K = 5``).
- :class:`Adaptive`: advance by ``c_k`` when the validation loss has stopped improving (the paper
  leaves adaptive schedules to future work; this one is an option, not a reproduction).
"""

from __future__ import annotations

import math
from dataclasses import dataclass


def _check_positive(**values: int) -> None:
    for name, value in values.items():
        if value < 1:
            raise ValueError(f"curriculum {name} must be >= 1, got {value}")


@dataclass(frozen=True)
class BabySteps:
    """Grow the horizon by ``c_k`` steps every ``c_n`` optimiser steps, up to ``k_max``.

    Args:
        k_start: Horizon at step 0, in rollout steps.
        c_k: Horizon increment, in rollout steps.
        c_n: Optimiser steps between increments.
        k_max: Largest horizon, in rollout steps.
    """

    k_start: int = 5
    c_k: int = 1
    c_n: int = 150
    k_max: int = 40

    def __post_init__(self) -> None:
        _check_positive(k_start=self.k_start, c_k=self.c_k, c_n=self.c_n, k_max=self.k_max)
        if self.k_start > self.k_max:
            raise ValueError(f"curriculum k_start ({self.k_start}) must be <= k_max ({self.k_max})")

    def horizon(self, step: int) -> int:
        """``K_e`` at optimiser step ``step`` (0-based)."""
        if step < 0:
            raise ValueError(f"step must be >= 0, got {step}")
        return min(self.k_max, self.k_start + self.c_k * (step // self.c_n))


@dataclass(frozen=True)
class Fixed:
    """A constant horizon.

    Args:
        k: The horizon, in rollout steps.
    """

    k: int = 5

    def __post_init__(self) -> None:
        _check_positive(k=self.k)

    def horizon(self, step: int) -> int:
        if step < 0:
            raise ValueError(f"step must be >= 0, got {step}")
        return self.k


@dataclass(frozen=True)
class AdaptiveState:
    """What :class:`Adaptive` remembers between validation losses.

    Args:
        horizon: Current ``K_e``.
        best: Lowest validation loss seen so far (``inf`` before the first).
        stale: Validation losses seen since the last sufficient improvement or advance.
    """

    horizon: int
    best: float = math.inf
    stale: int = 0


@dataclass(frozen=True)
class Adaptive:
    """Advance the horizon by ``c_k`` once the validation loss plateaus.

    A loss improves when it is below ``best * (1 - min_improvement)``. After ``patience``
    validation losses in a row without improvement the horizon grows by ``c_k`` (up to ``k_max``)
    and the count restarts; ``best`` is kept, so feed it a loss on a fixed validation set (for
    example the full-horizon loss), not one measured at the current horizon.

    Args:
        k_start: Initial horizon, in rollout steps.
        c_k: Horizon increment, in rollout steps.
        k_max: Largest horizon, in rollout steps.
        patience: Validation losses without improvement before advancing.
        min_improvement: Relative decrease that counts as an improvement, in [0, 1).
    """

    k_start: int = 5
    c_k: int = 1
    k_max: int = 40
    patience: int = 3
    min_improvement: float = 0.01

    def __post_init__(self) -> None:
        _check_positive(k_start=self.k_start, c_k=self.c_k, k_max=self.k_max, patience=self.patience)
        if self.k_start > self.k_max:
            raise ValueError(f"curriculum k_start ({self.k_start}) must be <= k_max ({self.k_max})")
        if not 0 <= self.min_improvement < 1:
            raise ValueError(f"curriculum min_improvement must be in [0, 1), got {self.min_improvement}")

    def initial(self) -> AdaptiveState:
        return AdaptiveState(horizon=self.k_start)

    def observe(self, state: AdaptiveState, loss: float) -> AdaptiveState:
        """The state after seeing validation loss ``loss``."""
        if not math.isfinite(loss):
            raise ValueError(f"validation loss must be finite, got {loss}")
        if loss < state.best * (1.0 - self.min_improvement):
            return AdaptiveState(horizon=state.horizon, best=loss, stale=0)
        best = min(state.best, loss)
        if state.stale + 1 < self.patience:
            return AdaptiveState(horizon=state.horizon, best=best, stale=state.stale + 1)
        return AdaptiveState(horizon=min(self.k_max, state.horizon + self.c_k), best=best, stale=0)
