"""Gap bridging, Savitzky-Golay smoothing and resampling to the dataset rate."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from cilm_data.physics import Physics, finite_difference_accel
from cilm_data.video.smoothing import bridge_gaps, check_fps, resample, smooth


def _cubic(times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(F, 1, 2)`` positions and velocities of a cubic path, which a degree-3 fit reproduces exactly."""
    coefficients = np.array([[0.1, -0.4], [0.5, 0.3], [-0.2, 0.6], [0.15, -0.1]])
    powers = np.stack([times**p for p in range(4)], axis=-1)
    slopes = np.stack([p * times ** max(p - 1, 0) for p in range(4)], axis=-1)
    return (powers @ coefficients)[:, None, :], (slopes @ coefficients)[:, None, :]


def test_gaps_are_interpolated_and_reported():
    positions = np.stack([np.arange(10.0), np.zeros(10)], axis=-1)[:, None, :].repeat(2, axis=1)
    positions[3:6, 0] = np.nan
    positions[0, 1] = np.nan
    filled, gaps = bridge_gaps(positions)
    np.testing.assert_allclose(filled[:, 0, 0], np.arange(10.0))
    assert filled[0, 1, 0] == 1.0  # the first frame holds the first measurement
    assert gaps == [(1, 0, 0), (0, 3, 5)]


def test_a_robot_never_measured_is_an_error():
    with pytest.raises(ValueError, match="never measured"):
        bridge_gaps(np.full((5, 1, 2), np.nan))


def test_smoothing_keeps_a_cubic_path_and_its_velocity():
    times = np.arange(40) / 30.0
    positions, velocities = _cubic(times)
    smoothed, speed = smooth(positions, 30.0)
    np.testing.assert_allclose(smoothed, positions, atol=1e-9)
    np.testing.assert_allclose(speed, velocities, atol=1e-8)


def test_smoothing_reduces_position_and_velocity_noise():
    times = np.arange(120) / 20.0
    positions, velocities = _cubic(times)
    noisy = positions + np.random.default_rng(0).normal(0, 0.003, positions.shape)
    smoothed, speed = smooth(noisy, 20.0)

    def rms(x: np.ndarray) -> float:
        return float(np.sqrt(np.mean(x**2)))

    assert rms(smoothed - positions) < 0.7 * rms(noisy - positions)
    # Raw backward differences, the velocity the physics stores, against the true mean velocity.
    raw_speed = np.diff(noisy, axis=0) * 20.0
    assert rms(speed[1:] - velocities[1:]) < 0.5 * rms(raw_speed - (velocities[1:] + velocities[:-1]) / 2)


def test_resampling_30_to_20_fps_gives_physics_consistent_states():
    times = np.arange(61) / 30.0
    positions, velocities = _cubic(times)
    states = resample(positions, velocities, 30.0, 20.0)
    assert states.shape == (41, 1, 4)
    expected, _ = _cubic(np.arange(41) / 20.0)
    np.testing.assert_allclose(states[..., :2], expected, atol=1e-9)
    # The stored velocity moves the robot over the preceding period, as the physics integrates.
    step = states[1:, :, :2] - states[:-1, :, :2]
    np.testing.assert_allclose(step, states[1:, :, 2:] * 0.05, atol=2e-5)
    physics = Physics(dt_s=0.05)
    accel = finite_difference_accel(torch.from_numpy(states), physics).numpy()
    np.testing.assert_allclose(accel[:-1], (states[1:, :, 2:] - states[:-1, :, 2:]) / 0.05, atol=1e-9)


@pytest.mark.parametrize(("fps", "message"), [(0, "> 0"), (-5, "> 0"), (40, "at most 30")])
def test_fps_that_cannot_be_resampled_to_is_rejected(fps, message):
    with pytest.raises(ValueError, match=message):
        check_fps(fps, 30.0)
