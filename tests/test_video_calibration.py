"""Calibration: the homography from point pairs or arena corners, and its rejection of bad input."""

from __future__ import annotations

import json

import numpy as np
import pytest

from cilm_data.video.calibration import Calibration, write_calibration
from cilm_data.video.render import RenderConfig, world_to_image_homography

WORLD_CORNERS = [[-2.5, -2.5], [2.5, -2.5], [2.5, 2.5], [-2.5, 2.5]]


def _tilted_pairs(count: int) -> tuple[np.ndarray, np.ndarray]:
    homography = world_to_image_homography(RenderConfig(tilt_deg=20))
    rng = np.random.default_rng(0)
    world = np.concatenate([WORLD_CORNERS, rng.uniform(-2.4, 2.4, (count - 4, 2))])
    mapped = world @ homography[:, :2].T + homography[:, 2]
    return mapped[:, :2] / mapped[:, 2:], world


def test_homography_from_pairs_maps_both_ways(tmp_path):
    image, world = _tilted_pairs(9)
    calibration = Calibration.from_file(write_calibration(tmp_path / "c.json", image, world))
    assert calibration.reprojection_rms_m < 1e-6
    points = np.random.default_rng(1).uniform(-2.5, 2.5, (50, 2))
    np.testing.assert_allclose(calibration.to_world(calibration.to_image(points)), points, atol=1e-9)
    np.testing.assert_allclose(calibration.to_world(image), world, atol=1e-6)


def test_area_scale_matches_a_small_square_under_tilt():
    image, world = _tilted_pairs(4)
    calibration = Calibration.from_points(image, world)
    centre = np.array([300.0, 200.0])
    side = 1e-3
    square = centre + np.array([[0, 0], [side, 0], [side, side], [0, side]])
    x, y = calibration.to_world(square).T
    shoelace = 0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))
    np.testing.assert_allclose(calibration.area_scale(centre), shoelace / side**2, rtol=1e-3)


def test_arena_corners_give_the_same_homography(tmp_path):
    image, world = _tilted_pairs(4)
    path = tmp_path / "corners.json"
    path.write_text(json.dumps({"arena_corners_px": image.tolist(), "arena_size_m": [5.0, 5.0]}))
    from_corners = Calibration.from_file(path)
    from_pairs = Calibration.from_points(image, world)
    points = np.array([[10.0, 20.0], [350.0, 350.0], [600.0, 100.0]])
    np.testing.assert_allclose(from_corners.to_world(points), from_pairs.to_world(points), atol=1e-9)


@pytest.mark.parametrize(
    ("values", "message"),
    [
        ({"image_points": [[0, 0], [1, 0], [1, 1]], "world_points": [[0, 0], [1, 0], [1, 1]]}, "at least 4"),
        ({"image_points": [[0, 0], [1, 0], [2, 0], [3, 0]], "world_points": WORLD_CORNERS}, "collinear"),
        ({"image_points": [[0, 0], [1, 0], [2, 0], [1, 5]], "world_points": WORLD_CORNERS}, "collinear"),
        (
            {"image_points": [[0, 0], [1, 0], [1, 1], [0, 1], [5, 5]], "world_points": WORLD_CORNERS},
            "one world point",
        ),
        (
            {
                "image_points": [[0, 0], [9, 0], [9, 9], [0, 9], [3, 7]],
                "world_points": [*WORLD_CORNERS, [2, -2]],
            },
            "do not fit",
        ),
        ({"points": []}, "needs either"),
        ({"arena_corners_px": [[0, 0], [1, 0], [1, 1]], "arena_size_m": [5, 5]}, "exactly 4"),
        ({"arena_corners_px": [[0, 0], [1, 0], [1, 1], [0, 1]], "arena_size_m": [5, -1]}, "arena_size_m"),
    ],
)
def test_bad_calibrations_are_rejected_with_the_problem_named(tmp_path, values, message):
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(values))
    with pytest.raises(ValueError, match=message):
        Calibration.from_file(path)


def test_missing_and_malformed_files_are_rejected(tmp_path):
    with pytest.raises(FileNotFoundError, match="not found"):
        Calibration.from_file(tmp_path / "absent.json")
    broken = tmp_path / "broken.json"
    broken.write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        Calibration.from_file(broken)
