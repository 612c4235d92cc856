"""Each robot's goal: its final position, or a goal marker detected on the floor.

Goal markers are small rings (hollow, so they do not bias a robot's centroid when it sits on one).
They never move, so they are part of the estimated background: rings are found there as outlines
with a hole, of at most a robot's size, and matched one-to-one to the robots' final positions.
"""

from __future__ import annotations

import cv2
import numpy as np
from scipy.optimize import linear_sum_assignment

from cilm_data.video.calibration import Calibration
from cilm_data.video.detection import channel_medians, max_channel_difference

GOAL_SOURCES = ("final", "markers")
_MARKER_THRESHOLD = 40


def check_goal_source(goals: str) -> str:
    if goals not in GOAL_SOURCES:
        raise ValueError(f"unknown goal source {goals!r}: choose one of {', '.join(GOAL_SOURCES)}")
    return goals


def detect_goal_markers(
    background: np.ndarray, calibration: Calibration, robot_radius_m: float
) -> np.ndarray:
    """``(g, 2)`` world centres of the ring markers in a background image ``(H, W, 3)``."""
    floor = np.full_like(background, np.round(channel_medians(background)).astype(np.uint8))
    difference = max_channel_difference(background, floor)
    _, mask = cv2.threshold(difference, _MARKER_THRESHOLD, 255, cv2.THRESH_BINARY)
    contours, hierarchy = cv2.findContours(mask, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_NONE)
    if hierarchy is None:
        return np.zeros((0, 2))
    robot_area_m2 = np.pi * robot_radius_m**2
    centres = []
    for contour, (_, _, child, parent) in zip(contours, hierarchy[0], strict=True):
        if parent >= 0 or child < 0:
            continue
        moments = cv2.moments(contour)
        if moments["m00"] <= 0:
            continue
        centre = np.array([moments["m10"] / moments["m00"], moments["m01"] / moments["m00"]])
        if moments["m00"] * calibration.area_scale(centre) <= robot_area_m2:
            centres.append(centre)
    return calibration.to_world(np.array(centres)) if centres else np.zeros((0, 2))


def goals_from_markers(markers_m: np.ndarray, final_positions_m: np.ndarray, video: str) -> np.ndarray:
    """``(n, 2)`` goals: the markers matched one-to-one to the robots' final positions ``(n, 2)``."""
    n = len(final_positions_m)
    if len(markers_m) != n:
        raise ValueError(
            f"found {len(markers_m)} goal markers in video {video}, expected one per robot ({n}); use the "
            "default final-position goals or check the markers"
        )
    distance = np.linalg.norm(final_positions_m[:, None, :] - markers_m[None, :, :], axis=-1)
    _, columns = linear_sum_assignment(distance)
    return markers_m[columns]
