"""The horizon schedulers: baby steps, fixed and adaptive."""

from __future__ import annotations

import math

import pytest

from cilm_policy.curriculum import Adaptive, AdaptiveState, BabySteps, Fixed


def test_baby_steps_follows_the_papers_formula():
    schedule = BabySteps(k_start=5, c_k=1, c_n=150, k_max=40)
    for step in range(0, 7000, 7):
        assert schedule.horizon(step) == min(40, 5 + step // 150)
    # The paper's 5000 steps end at K_e = 38 (5 + floor(4999 / 150)).
    assert schedule.horizon(4999) == 38
    assert schedule.horizon(149) == 5 and schedule.horizon(150) == 6


def test_baby_steps_with_larger_increments_saturates_at_k_max():
    schedule = BabySteps(k_start=2, c_k=3, c_n=10, k_max=9)
    horizons = [schedule.horizon(step) for step in range(0, 60, 10)]
    assert horizons == [2, 5, 8, 9, 9, 9]
    assert all(b >= a for a, b in zip(horizons, horizons[1:], strict=False))


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"k_start": 0}, "k_start must be >= 1"),
        ({"c_n": 0}, "c_n must be >= 1"),
        ({"k_start": 50, "k_max": 40}, "k_start \\(50\\) must be <= k_max \\(40\\)"),
    ],
)
def test_baby_steps_rejects_bad_settings(kwargs, message):
    with pytest.raises(ValueError, match=message):
        BabySteps(**kwargs)


def test_baby_steps_rejects_negative_steps():
    with pytest.raises(ValueError, match="step must be >= 0"):
        BabySteps().horizon(-1)


def test_fixed_is_constant():
    schedule = Fixed(k=7)
    assert {schedule.horizon(step) for step in range(0, 1000, 37)} == {7}
    with pytest.raises(ValueError, match="k must be >= 1"):
        Fixed(k=0)


def test_adaptive_advances_only_after_patience_plateaus():
    schedule = Adaptive(k_start=5, c_k=2, k_max=8, patience=2, min_improvement=0.1)
    state = schedule.initial()
    assert state == AdaptiveState(horizon=5, best=math.inf, stale=0)
    state = schedule.observe(state, 1.0)
    assert (state.horizon, state.best, state.stale) == (5, 1.0, 0)
    # 0.95 is lower but not 10 % lower: a plateau, recorded as the new best.
    state = schedule.observe(state, 0.95)
    assert (state.horizon, state.best, state.stale) == (5, 0.95, 1)
    state = schedule.observe(state, 0.8)
    assert (state.horizon, state.stale) == (5, 0)
    state = schedule.observe(state, 0.9)
    state = schedule.observe(state, 0.85)
    assert (state.horizon, state.stale) == (7, 0)
    for _ in range(4):
        state = schedule.observe(state, 2.0)
    assert state.horizon == 8
    assert state.best == 0.8


def test_adaptive_rejects_bad_settings_and_losses():
    with pytest.raises(ValueError, match="min_improvement"):
        Adaptive(min_improvement=1.0)
    with pytest.raises(ValueError, match="patience must be >= 1"):
        Adaptive(patience=0)
    with pytest.raises(ValueError, match="must be finite"):
        Adaptive().observe(Adaptive().initial(), math.nan)
