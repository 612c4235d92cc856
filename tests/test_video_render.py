"""The renderer: real mp4 files, the calibration that maps the world onto them, and the ground truth."""

from __future__ import annotations

import cv2
import numpy as np
import pandas as pd
import pytest

from cilm_data.video.calibration import Calibration
from cilm_data.video.render import FLOOR_BGR, WALL_BGR, RenderConfig, render_episode, robot_colours
from cilm_data.video.synthetic import SceneConfig, synthetic_episode


@pytest.fixture(scope="module")
def passage():
    return synthetic_episode(SceneConfig("passage", 12, 30, seed=1))


def _first_frame(path) -> np.ndarray:
    capture = cv2.VideoCapture(str(path))
    ok, frame = capture.read()
    capture.release()
    assert ok
    return frame


@pytest.mark.parametrize("tilt_deg", [0.0, 20.0])
def test_robots_and_walls_are_drawn_where_the_calibration_says(tmp_path, passage, tilt_deg):
    rendered = render_episode(
        passage, tmp_path / "v.mp4", RenderConfig(width_px=640, height_px=480, tilt_deg=tilt_deg)
    )
    capture = cv2.VideoCapture(str(rendered.video))
    assert capture.get(cv2.CAP_PROP_FRAME_WIDTH) == 640 and capture.get(cv2.CAP_PROP_FRAME_HEIGHT) == 480
    assert capture.get(cv2.CAP_PROP_FPS) == 20
    assert capture.get(cv2.CAP_PROP_FRAME_COUNT) == rendered.n_frames == 30
    capture.release()

    calibration = Calibration.from_file(rendered.calibration)
    frame = _first_frame(rendered.video).astype(int)
    pixels = np.round(calibration.to_image(passage.states[0, :, :2])).astype(int)
    colours = robot_colours(12).astype(int)
    for (u, v), colour in zip(pixels, colours, strict=True):
        assert np.abs(frame[v, u] - colour).max() < 25
    gap_x, wall_y, gap_width, _ = passage.geometry
    for x, expected in ((gap_x + gap_width, WALL_BGR), (gap_x, FLOOR_BGR)):
        u, v = np.round(calibration.to_image(np.array([x, wall_y]))).astype(int)
        assert np.abs(frame[v, u] - np.array(expected)).max() < 25
    corners = calibration.to_image(np.array([[-2.5, -2.5], [2.5, 2.5]]))
    assert np.all((corners >= 0) & (corners <= [639, 479]))


def test_ground_truth_is_interpolated_at_video_frames(tmp_path, passage):
    rendered = render_episode(passage, tmp_path / "v30.mp4", RenderConfig(fps=30))
    table = pd.read_csv(rendered.ground_truth)
    assert list(table.columns) == ["frame", "robot_id", "x_m", "y_m"]
    assert rendered.n_frames == 44 and len(table) == 44 * 12  # 29 periods of 0.05 s at 30 fps
    row = table[(table.frame == 3) & (table.robot_id == 5)].iloc[0]
    # Video frame 3 is at 0.1 s, exactly episode frame 2.
    np.testing.assert_allclose([row.x_m, row.y_m], passage.states[2, 5, :2], atol=1e-5)
    row = table[(table.frame == 1) & (table.robot_id == 5)].iloc[0]
    halfway = passage.states[0, 5, :2] / 3 + 2 * passage.states[1, 5, :2] / 3
    np.testing.assert_allclose([row.x_m, row.y_m], halfway, atol=1e-5)


def test_palette_keeps_robots_apart_and_off_the_floor():
    colours = robot_colours(24).astype(float)
    pairwise = np.linalg.norm(colours[:, None] - colours[None], axis=-1) + np.eye(24) * 1e9
    assert pairwise.min() >= 60
    assert np.abs(colours - np.array(FLOOR_BGR)).max(axis=1).min() >= 150
    assert len(np.unique(robot_colours(5, distinct=False), axis=0)) == 1


def test_degradations_change_the_frames(tmp_path, passage):
    clean = _first_frame(
        render_episode(passage, tmp_path / "c.mp4", RenderConfig(width_px=320, height_px=320)).video
    )
    noisy = _first_frame(
        render_episode(
            passage,
            tmp_path / "n.mp4",
            RenderConfig(width_px=320, height_px=320, noise_std=15, jpeg_quality=10),
        ).video
    )
    assert clean.shape == noisy.shape == (320, 320, 3)
    assert np.abs(clean.astype(int) - noisy.astype(int)).mean() > 3


@pytest.mark.parametrize(
    "kwargs",
    [
        {"width_px": 8},
        {"fps": 0},
        {"tilt_deg": 75},
        {"noise_std": -1},
        {"jpeg_quality": 0},
        {"brightness_flicker": 0.7},
    ],
)
def test_bad_render_settings_are_rejected(kwargs):
    with pytest.raises(ValueError):
        RenderConfig(**kwargs)
