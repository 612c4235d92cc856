"""Video to episode on rendered clips of real physics rollouts, against their ground truth.

Covers the accuracy targets (position RMSE, IDF1, ID switches) under each test condition, spread
over n = 6, 12, 24 and both scenarios, plus the hard cases: touching and crossing robots, missing
detections, robots standing still, brightness flicker, resampling and goal markers.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch
from scipy.optimize import linear_sum_assignment

from cilm_data.episode import Episode
from cilm_data.physics import Physics, step
from cilm_data.video.pipeline import video_to_episode
from cilm_data.video.render import FLOOR_BGR, RenderConfig, render_episode, world_to_image_homography
from cilm_data.video.synthetic import SceneConfig, synthetic_episode

CONDITIONS = {
    "clean": RenderConfig(),
    "tilted": RenderConfig(tilt_deg=20),
    "same_colour": RenderConfig(distinct_colours=False),
    "noise_blur": RenderConfig(noise_std=12, blur_sigma_px=1.5),
    "compressed_320": RenderConfig(width_px=320, height_px=320, jpeg_quality=10),
}
# condition: (largest position RMSE m, smallest IDF1, ID switches or None when not a target)
TARGETS = {
    "clean": (0.01, 0.99, 0),
    "tilted": (0.01, 0.99, 0),
    "same_colour": (0.01, 0.99, 0),
    "noise_blur": (0.02, 0.99, None),
    "compressed_320": (0.03, 0.97, None),
}
CASES = [
    ("clean", "navigation", 12),
    ("clean", "passage", 6),
    ("tilted", "passage", 24),
    ("tilted", "navigation", 6),
    ("same_colour", "navigation", 24),
    ("same_colour", "passage", 12),
    ("noise_blur", "passage", 6),
    ("noise_blur", "navigation", 12),
    ("compressed_320", "navigation", 24),
    ("compressed_320", "passage", 12),
]


def _convert(episode: Episode, rendered, **kwargs):
    return video_to_episode(
        rendered.video,
        episode.n_robots,
        rendered.calibration,
        episode.scenario,
        geometry=episode.geometry if episode.geometry.size else None,
        ground_truth=rendered.ground_truth,
        progress=False,
        **kwargs,
    )


def _identity(truth: Episode, tracked: Episode) -> np.ndarray:
    """Column of ``tracked`` that follows each robot of ``truth`` (matched on the first frame)."""
    distance = np.linalg.norm(truth.states[0, :, None, :2] - tracked.states[0, None, :, :2], axis=-1)
    return linear_sum_assignment(distance)[1]


def _constant_velocity(starts: np.ndarray, velocities: np.ndarray, frames: int) -> Episode:
    """Robots gliding at constant velocity (zero command) through the physics."""
    physics = Physics()
    state = torch.from_numpy(np.concatenate([starts, velocities], axis=1).astype(np.float32))
    states = [state]
    for _ in range(frames - 1):
        state = step(state, torch.zeros(len(starts), 2), physics)
        states.append(state)
    stacked = torch.stack(states).numpy()
    return Episode(stacked, stacked[-1, :, :2], np.zeros((frames, len(starts), 2)), "navigation")


@pytest.mark.parametrize(("condition", "scenario", "n"), CASES)
def test_tracking_meets_the_accuracy_targets(tmp_path, condition, scenario, n):
    truth = synthetic_episode(SceneConfig(scenario, n, 80, seed=n))
    rendered = render_episode(truth, tmp_path / f"{condition}.mp4", CONDITIONS[condition])
    episode, report = _convert(truth, rendered)

    max_rmse, min_idf1, switches = TARGETS[condition]
    assert report.position_rmse_m <= max_rmse
    assert report.idf1 >= min_idf1
    if switches is not None:
        assert report.id_switches == switches
    assert episode.states.shape == truth.states.shape
    assert episode.metadata["source"] == "video"
    assert episode.metadata["quality"]["position_rmse_m"] == report.position_rmse_m
    columns = _identity(truth, episode)
    position_error = np.linalg.norm(episode.states[:, columns, :2] - truth.states[..., :2], axis=-1)
    assert np.sqrt(np.mean(position_error**2)) <= max_rmse
    velocity_error = np.linalg.norm(episode.states[:, columns, 2:] - truth.states[..., 2:], axis=-1)
    assert np.sqrt(np.mean(velocity_error**2)) < 0.1
    np.testing.assert_allclose(episode.goals, episode.states[-1, :, :2])


def test_video_at_30_fps_is_resampled_to_20(tmp_path):
    truth = synthetic_episode(SceneConfig("navigation", 6, 80, seed=2))
    rendered = render_episode(truth, tmp_path / "v30.mp4", RenderConfig(fps=30))
    episode, report = _convert(truth, rendered, fps=20)
    assert rendered.n_frames == 119 and report.n_video_frames == 119
    assert episode.n_frames == 79
    columns = _identity(truth, episode)
    error = episode.states[:, columns] - truth.states[:79]
    assert np.abs(error[..., :2]).max() < 0.01
    assert np.sqrt(np.mean(error[..., 2:] ** 2)) < 0.05


def test_touching_robots_of_one_colour_are_split_and_keep_identities(tmp_path):
    # Two pairs: one pair glides side by side, touching; the other passes with overlapping discs.
    starts = np.array([[-1.5, -1.0], [-1.5, -0.81], [1.0, 1.2], [-1.0, 1.05]])
    velocities = np.array([[0.5, 0.0], [0.5, 0.0], [-0.5, 0.0], [0.5, 0.0]])
    truth = _constant_velocity(starts, velocities, 80)
    rendered = render_episode(truth, tmp_path / "touch.mp4", RenderConfig(distinct_colours=False))
    episode, report = _convert(truth, rendered)
    assert len(report.merged_frames) >= 60  # the side-by-side pair touches throughout
    assert report.id_switches == 0
    assert report.position_rmse_m < 0.01


@pytest.mark.parametrize("distinct_colours", [False, True])
def test_robots_crossing_through_each_other_are_flagged_and_followed(tmp_path, distinct_colours):
    # Head-on through the same point at frame 40: the discs cover each other completely.
    starts = np.array([[-1.0, 0.0], [1.0, 0.05]])
    velocities = np.array([[0.5, 0.0], [-0.5, -0.025]])
    truth = _constant_velocity(starts, velocities, 80)
    rendered = render_episode(truth, tmp_path / "cross.mp4", RenderConfig(distinct_colours=distinct_colours))
    episode, report = _convert(truth, rendered)
    assert report.colour_identity == distinct_colours
    assert report.id_switches == 0
    assert report.frames_missing_detections  # one disc hides the other
    if not distinct_colours:
        assert report.suspected_swaps
        assert all(30 <= swap["frame"] <= 50 for swap in report.suspected_swaps)
    assert report.position_rmse_m < 0.01


def test_missing_detections_are_bridged(tmp_path):
    truth = synthetic_episode(SceneConfig("navigation", 6, 80, seed=4))
    rendered = render_episode(truth, tmp_path / "full.mp4", RenderConfig())
    # Erase robot 0 from frames 30-35 of the real video and re-encode it.
    homography = world_to_image_homography(RenderConfig())
    capture = cv2.VideoCapture(str(rendered.video))
    erased = tmp_path / "erased.mp4"
    writer = cv2.VideoWriter(str(erased), cv2.VideoWriter_fourcc(*"mp4v"), 20, (700, 700))
    index = 0
    while True:
        ok, frame = capture.read()
        if not ok:
            break
        if 30 <= index <= 35:
            x, y = truth.states[index, 0, :2]
            u, v, w = homography @ np.array([x, y, 1.0])
            cv2.circle(frame, (round(u / w), round(v / w)), 20, FLOOR_BGR, -1)
        writer.write(frame)
        index += 1
    writer.release()
    rendered_erased = type(rendered)(erased, rendered.calibration, rendered.ground_truth, homography, index)
    episode, report = _convert(truth, rendered_erased)
    robot = _identity(truth, episode)[0]
    assert report.frames_missing_detections == list(range(30, 36))
    assert {"robot": int(robot), "start": 30, "end": 35} in report.bridged_gaps
    assert report.id_switches == 0
    assert report.position_rmse_m < 0.01


def test_a_robot_standing_still_most_of_the_clip_stays_detected(tmp_path):
    truth = synthetic_episode(SceneConfig("navigation", 6, 80, seed=5))
    # Robot 0 waits at its start for 60 of the 80 frames, then sets off as it did at frame 0.
    states = truth.states.copy()
    states[:60, 0] = states[0, 0] * [1, 1, 0, 0]
    states[60:, 0] = truth.states[:20, 0]
    still = Episode(states, truth.goals, truth.actions, "navigation")
    rendered = render_episode(still, tmp_path / "still.mp4", RenderConfig())
    episode, report = _convert(still, rendered)
    assert report.frames_missing_detections == []
    assert report.position_rmse_m < 0.01


def test_brightness_flicker_is_compensated(tmp_path):
    truth = synthetic_episode(SceneConfig("passage", 12, 80, seed=6))
    rendered = render_episode(truth, tmp_path / "flicker.mp4", RenderConfig(brightness_flicker=0.25))
    _, report = _convert(truth, rendered)
    assert report.frames_missing_detections == []
    assert report.position_rmse_m < 0.01
    assert report.id_switches == 0


def test_goals_come_from_final_positions_or_markers(tmp_path):
    truth = synthetic_episode(SceneConfig("navigation", 6, 160, seed=7))
    assert np.linalg.norm(truth.states[-1, :, :2] - truth.goals, axis=-1).max() < 0.02
    rendered = render_episode(truth, tmp_path / "goals.mp4", RenderConfig(draw_goals=True))
    from_markers, report = _convert(truth, rendered, goals="markers")
    columns = _identity(truth, from_markers)
    np.testing.assert_allclose(from_markers.goals[columns], truth.goals, atol=0.01)
    assert report.position_rmse_m < 0.01  # rings under the robots do not bias them
    final, _ = _convert(truth, rendered)
    np.testing.assert_allclose(final.goals, final.states[-1, :, :2])


def test_more_robots_than_the_video_shows_is_an_error(tmp_path):
    truth = synthetic_episode(SceneConfig("navigation", 6, 40, seed=8))
    rendered = render_episode(truth, tmp_path / "six.mp4", RenderConfig())
    with pytest.raises(ValueError, match="shows 7 separate robots"):
        video_to_episode(rendered.video, 7, rendered.calibration, "navigation", progress=False)
