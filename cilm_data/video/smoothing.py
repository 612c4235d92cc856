"""Tracked positions to physics-consistent states at the dataset's frame rate.

Gaps (frames where a robot was not measured) are bridged by linear interpolation; positions and
velocities come from a Savitzky-Golay fit (:func:`scipy.signal.savgol_filter`), not from raw
differences; a cubic Hermite spline through them resamples to the dataset's period ``T``.

The physics integrates semi-implicitly (``p[k+1] = p[k] + v[k+1] T``): the velocity stored at frame
``k`` is the one that moved the robot over ``(k-1, k]``. The spline's derivative at the middle of
that interval, ``t_k - T/2``, is that velocity to second order, so rolling the episode's states
forward with :func:`cilm_data.physics.step` and its actions reproduces it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.interpolate import CubicHermiteSpline
from scipy.signal import savgol_filter


@dataclass(frozen=True)
class SmootherConfig:
    """Savitzky-Golay smoothing of tracked positions.

    Args:
        window_s: Length of the fitting window, seconds (rounded to an odd number of frames).
        polyorder: Degree of the local polynomial.
    """

    window_s: float = 0.3
    polyorder: int = 3

    def __post_init__(self) -> None:
        if not self.window_s > 0 or not 1 <= self.polyorder <= 5:
            raise ValueError(
                f"smoother needs window_s > 0 and polyorder in 1..5, got {self.window_s}, {self.polyorder}"
            )


def bridge_gaps(positions_m: np.ndarray) -> tuple[np.ndarray, list[tuple[int, int, int]]]:
    """Fill unmeasured (NaN) frames by linear interpolation in time; hold the ends.

    Args:
        positions_m: ``(F, n, 2)`` positions with NaN where a robot was not measured.

    Returns:
        ``(F, n, 2)`` filled positions and the gaps as ``(robot, first_frame, last_frame)``.
    """
    filled = positions_m.copy()
    frames = np.arange(len(positions_m))
    gaps = []
    for robot in range(positions_m.shape[1]):
        measured = ~np.isnan(positions_m[:, robot, 0])
        if not measured.any():
            raise ValueError(f"robot {robot} was never measured; check --n-robots and the video")
        for axis in range(2):
            filled[:, robot, axis] = np.interp(frames, frames[measured], positions_m[measured, robot, axis])
        changes = np.diff(np.concatenate([[0], (~measured).astype(np.int8), [0]]))
        starts, ends = np.flatnonzero(changes == 1), np.flatnonzero(changes == -1) - 1
        gaps.extend((robot, int(a), int(b)) for a, b in zip(starts, ends, strict=True))
    gaps.sort(key=lambda gap: (gap[1], gap[0]))
    return filled, gaps


def smooth(
    positions_m: np.ndarray, fps: float, config: SmootherConfig | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Savitzky-Golay positions and velocities.

    Args:
        positions_m: ``(F, n, 2)`` gap-free positions sampled at ``fps``.
        fps: Their frame rate.
        config: Window and degree.

    Returns:
        ``(F, n, 2)`` positions, metres, and ``(F, n, 2)`` velocities, m/s.
    """
    config = config or SmootherConfig()
    frames = len(positions_m)
    window = max(int(round(config.window_s * fps)) | 1, config.polyorder + 2 | 1)
    window = min(window, frames if frames % 2 else frames - 1)
    if window <= config.polyorder:
        raise ValueError(
            f"a video of {frames} frames is too short to smooth with polynomials of degree "
            f"{config.polyorder}; use a longer video"
        )
    position = savgol_filter(positions_m, window, config.polyorder, axis=0, mode="interp")
    velocity = savgol_filter(
        positions_m, window, config.polyorder, deriv=1, delta=1.0 / fps, axis=0, mode="interp"
    )
    return position, velocity


def check_fps(fps: float, video_fps: float) -> None:
    """Reject a dataset frame rate the video cannot be resampled to."""
    if not fps > 0:
        raise ValueError(f"--fps must be > 0, got {fps}")
    if fps > video_fps * (1 + 1e-6):
        raise ValueError(
            f"cannot resample a {video_fps:g} fps video to {fps:g} fps (that would invent motion between "
            f"frames); choose --fps of at most {video_fps:g}"
        )


def resample(positions_m: np.ndarray, velocities_mps: np.ndarray, video_fps: float, fps: float) -> np.ndarray:
    """States at the dataset rate from smoothed positions and velocities at the video rate.

    Args:
        positions_m: ``(F, n, 2)`` smoothed positions at ``video_fps``.
        velocities_mps: ``(F, n, 2)`` their velocities.
        video_fps: The video's frame rate.
        fps: The dataset's frame rate, at most ``video_fps``.

    Returns:
        ``(K+1, n, 4)`` ``[px, py, vx, vy]`` at ``t_k = k / fps``, velocities as the physics stores
        them (see the module docstring).
    """
    check_fps(fps, video_fps)
    video_times = np.arange(len(positions_m)) / video_fps
    spline = CubicHermiteSpline(video_times, positions_m, velocities_mps, axis=0)
    times = np.arange(int(np.floor(video_times[-1] * fps + 1e-9)) + 1) / fps
    if len(times) < 2:
        raise ValueError(f"the video lasts {video_times[-1]:.3f} s, less than one period at {fps:g} fps")
    position = spline(times)
    velocity = spline.derivative()(np.maximum(times - 0.5 / fps, 0.0))
    return np.concatenate([position, velocity], axis=-1)
