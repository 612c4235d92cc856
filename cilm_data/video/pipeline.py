"""One video to one episode: detect, track, map to the world, smooth, resample, set goals, report."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from cilm_data.episode import Episode
from cilm_data.physics import Physics, finite_difference_accel
from cilm_data.schema import DEFAULT_FPS, GEOMETRY_NAMES, check_scenario
from cilm_data.video.calibration import Calibration
from cilm_data.video.detection import DetectorConfig, detect_video, probe_video
from cilm_data.video.goals import check_goal_source, detect_goal_markers, goals_from_markers
from cilm_data.video.quality import QualityReport, compare_with_ground_truth, read_ground_truth
from cilm_data.video.smoothing import SmootherConfig, bridge_gaps, check_fps, resample, smooth
from cilm_data.video.tracking import TrackerConfig, track


@dataclass(frozen=True)
class VideoConfig:
    """Settings of every stage of video conversion.

    Args:
        detector: Background subtraction and blob finding.
        tracker: Identities, prediction and assignment.
        smoother: Savitzky-Golay window and degree.
        robot_radius_m: Robot radius, metres (sizes blobs, splits touching robots).
        match_radius_m: With ground truth, a track within this distance of a robot counts as it,
            metres; None: the robot radius.
    """

    detector: DetectorConfig = field(default_factory=DetectorConfig)
    tracker: TrackerConfig = field(default_factory=TrackerConfig)
    smoother: SmootherConfig = field(default_factory=SmootherConfig)
    robot_radius_m: float = Physics().robot_radius_m
    match_radius_m: float | None = None

    def __post_init__(self) -> None:
        if not self.robot_radius_m > 0 or (self.match_radius_m is not None and not self.match_radius_m > 0):
            raise ValueError("robot_radius_m and match_radius_m must be > 0")


def load_calibration(calibration: Calibration | str | Path) -> Calibration:
    """A :class:`Calibration` as given, or read from a JSON file."""
    return calibration if isinstance(calibration, Calibration) else Calibration.from_file(calibration)


def check_geometry(scenario: str, geometry: np.ndarray | list[float] | None) -> np.ndarray:
    """``(E,)`` float32 geometry for ``scenario``, or a clear error if it is missing or has the wrong size."""
    names = GEOMETRY_NAMES[check_scenario(scenario)]
    values = np.zeros(0, np.float32) if geometry is None else np.asarray(geometry, np.float32).reshape(-1)
    if len(values) != len(names):
        if names:
            raise ValueError(f"scenario {scenario} needs --geometry {' '.join(n.upper() for n in names)}")
        raise ValueError(f"scenario {scenario} has no geometry; drop --geometry")
    return values


def video_to_episode(
    path: str | Path,
    n_robots: int,
    calibration: Calibration | str | Path,
    scenario: str,
    fps: float = DEFAULT_FPS,
    geometry: np.ndarray | list[float] | None = None,
    ground_truth: str | Path | None = None,
    progress: bool = True,
    goals: str = "final",
    config: VideoConfig | None = None,
) -> tuple[Episode, QualityReport]:
    """Convert a top-down video of ``n_robots`` robots into an episode at ``fps``.

    Args:
        path: The video file.
        n_robots: How many robots it shows.
        calibration: Image-to-world calibration, or its JSON file.
        scenario: Scenario name.
        fps: Dataset frame rate, at most the video's.
        geometry: ``(E,)`` the scenario geometry (passage: gap centre x, wall y, gap width, wall
            thickness, metres).
        ground_truth: Optional CSV ``frame, robot_id, x_m, y_m``, to score the tracking.
        progress: Show tqdm bars.
        goals: ``final`` (each robot's last position) or ``markers`` (ring markers on the floor).
        config: Settings of every stage.

    Returns:
        The episode (states and actions at ``fps``, metadata with the source and quality) and the
        quality report. Robots are numbered top to bottom, left to right as first seen apart.
    """
    config = config or VideoConfig()
    geometry_values = check_geometry(scenario, geometry)
    check_goal_source(goals)
    if n_robots < 1:
        raise ValueError(f"--n-robots must be >= 1, got {n_robots}")
    calib = load_calibration(calibration)
    info = probe_video(path)
    check_fps(fps, info.fps)
    if ground_truth is not None and not Path(ground_truth).is_file():
        raise FileNotFoundError(f"ground-truth file {ground_truth} not found; check --ground-truth")

    detections = detect_video(path, calib, config.robot_radius_m, config.detector, progress)
    tracks = track(detections, n_robots, calib, config.robot_radius_m, config.tracker)
    filled, gaps = bridge_gaps(tracks.positions_m)
    positions, velocities = smooth(filled, info.fps, config.smoother)
    states = resample(positions, velocities, info.fps, fps)
    physics = Physics(dt_s=1.0 / fps, robot_radius_m=config.robot_radius_m)
    actions = finite_difference_accel(torch.from_numpy(states), physics).numpy()
    final = states[-1, :, :2]
    if goals == "markers":
        markers = detect_goal_markers(detections.background, calib, config.robot_radius_m)
        goal_positions = goals_from_markers(markers, final, str(path))
    else:
        goal_positions = final

    speed = np.linalg.norm(states[..., 2:], axis=-1)
    accel = np.linalg.norm(actions[:-1], axis=-1)
    measured = tracks.measured
    report = QualityReport(
        video=str(path),
        n_robots=n_robots,
        n_video_frames=len(detections.frames),
        video_fps=info.fps,
        fps=float(fps),
        init_frame=tracks.init_frame,
        colour_identity=tracks.colour_identity,
        frames_missing_detections=np.flatnonzero(~measured.all(axis=1)).tolist(),
        bridged_gaps=[{"robot": r, "start": a, "end": b} for r, a, b in gaps],
        merged_frames=np.flatnonzero(tracks.merged.any(axis=1)).tolist(),
        suspected_swaps=[{"frame": f, "robots": [a, b]} for f, a, b in tracks.suspected_swaps],
        mean_speed_mps=float(speed.mean()),
        max_speed_mps=float(speed.max()),
        mean_accel_mps2=float(accel.mean()) if accel.size else 0.0,
        max_accel_mps2=float(accel.max()) if accel.size else 0.0,
    )
    if ground_truth is not None:
        truth = read_ground_truth(ground_truth, len(detections.frames), n_robots)
        scores = compare_with_ground_truth(positions, truth, config.match_radius_m or config.robot_radius_m)
        for name, value in scores.items():
            setattr(report, name, value)
    episode = Episode(
        states=states,
        goals=goal_positions,
        actions=actions,
        scenario=scenario,
        geometry=geometry_values,
        metadata={
            "source": "video",
            "video": str(path),
            "calibration": calib.to_dict(),
            "quality": report.to_dict(),
        },
    )
    return episode, report
