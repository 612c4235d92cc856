"""Tracking scores against ground truth (motmetrics), ground-truth files, and the Markdown report."""

from __future__ import annotations

import numpy as np
import pytest

from cilm_data.video.quality import (
    QualityReport,
    compare_with_ground_truth,
    quality_markdown,
    read_ground_truth,
)
from cilm_data.video.render import write_ground_truth


def _two_robots(frames: int = 40) -> np.ndarray:
    t = np.linspace(0, 1, frames)
    return np.stack([np.stack([t, np.zeros_like(t)], -1), np.stack([t, np.ones_like(t)], -1)], axis=1)


def test_perfect_tracks_score_perfectly_whatever_their_order():
    truth = _two_robots()
    scores = compare_with_ground_truth(truth[:, ::-1] + 0.001, truth, match_radius_m=0.1)
    assert scores["position_rmse_m"] == pytest.approx(np.sqrt(2) * 0.001)
    assert scores["idf1"] == 1.0 and scores["mota"] == 1.0 and scores["id_switches"] == 0


def test_an_identity_swap_is_counted():
    truth = _two_robots()
    tracks = truth.copy()
    tracks[20:] = truth[20:, ::-1]
    scores = compare_with_ground_truth(tracks, truth, match_radius_m=0.1)
    assert scores["id_switches"] == 2
    assert scores["idf1"] == pytest.approx(0.5)
    assert scores["position_rmse_m"] == pytest.approx(np.sqrt(0.5))


def test_ground_truth_round_trips_and_is_checked(tmp_path):
    truth = _two_robots(10)
    path = write_ground_truth(tmp_path / "gt.csv", truth)
    np.testing.assert_allclose(read_ground_truth(path, 10, 2), truth, atol=1e-6)
    with pytest.raises(ValueError, match="2 robots but --n-robots is 3"):
        read_ground_truth(path, 10, 3)
    with pytest.raises(ValueError, match="the video has 12"):
        read_ground_truth(path, 12, 2)
    with pytest.raises(FileNotFoundError, match="--ground-truth"):
        read_ground_truth(tmp_path / "absent.csv", 10, 2)


def test_markdown_lists_the_frames_to_look_at():
    report = QualityReport(
        video="runs/a.mp4",
        n_robots=2,
        n_video_frames=40,
        video_fps=30.0,
        fps=20.0,
        init_frame=0,
        colour_identity=False,
        frames_missing_detections=[3, 4, 5, 9],
        bridged_gaps=[{"robot": 1, "start": 3, "end": 5}, {"robot": 0, "start": 9, "end": 9}],
        suspected_swaps=[{"frame": 4, "robots": [0, 1]}],
        position_rmse_m=0.004,
        idf1=1.0,
        mota=1.0,
        id_switches=0,
        match_radius_m=0.1,
    )
    page = quality_markdown([report])
    assert "| 0 | a.mp4 | 40 | 4 | 2 | 0 | 1 | 0.40 | 1.0000 | 0 |" in page
    assert "3-5, 9" in page and "frame 4 robots 0/1" in page and "robot 1 3-5" in page
    assert QualityReport.from_dict(report.to_dict()) == report
    assert report.summary()["bridged_gaps"] == 2
