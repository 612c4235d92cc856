"""Draw episodes as top-down video, with the calibration and ground truth that go with it.

Robots are filled anti-aliased discs; goals, when drawn, are thin rings (hollow, so a robot sitting
on its goal keeps a symmetric silhouette); passage walls are grey bars. Test conditions: a camera
tilt (a perspective warp), blur, pixel noise, brightness flicker, JPEG compression and any size.

Next to the video the renderer writes a calibration file of pixel/world pairs
(:mod:`cilm_data.video.calibration`) and a ground-truth CSV ``frame, robot_id, x_m, y_m``.
"""

from __future__ import annotations

import colorsys
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
from tqdm import tqdm

from cilm_data.episode import Episode
from cilm_data.physics import Physics
from cilm_data.video.calibration import apply_homography, write_calibration

FLOOR_BGR = (235, 235, 235)
WALL_BGR = (140, 140, 140)
GOAL_BGR = (90, 90, 90)
SAME_COLOUR_BGR = (150, 70, 20)
_SUBPIXEL_BITS = 4
_SUBPIXEL = 1 << _SUBPIXEL_BITS
GROUND_TRUTH_COLUMNS = ("frame", "robot_id", "x_m", "y_m")


@dataclass(frozen=True)
class RenderConfig:
    """How to draw an episode.

    Args:
        width_px: Video width, pixels.
        height_px: Video height, pixels.
        fps: Video frame rate; frames between the episode's are interpolated (the physics moves a
            robot in a straight line within a period).
        view_half_size_m: The top-down view shows ``[-h, h]`` metres around the origin (before tilt).

        distinct_colours: One colour per robot (else all robots in ``SAME_COLOUR_BGR``).
        draw_goals: Draw each goal as a thin ring of half the robot radius.
        draw_walls: Draw the passage wall (passage scenario only).

        tilt_deg: Camera tilt about the image's horizontal axis, degrees; 0 is straight down.
        blur_sigma_px: Gaussian blur of every frame, pixels (0: none).
        noise_std: Standard deviation of Gaussian pixel noise, grey levels (0: none).
        brightness_flicker: Peak relative change of brightness from frame to frame (0: none).
        jpeg_quality: Compress every frame as JPEG of this quality (1-100) before encoding; None: no.
        seed: Seed of the noise and flicker.
    """

    width_px: int = 700
    height_px: int = 700
    fps: float = 20.0
    view_half_size_m: float = 2.75

    distinct_colours: bool = True
    draw_goals: bool = False
    draw_walls: bool = True

    tilt_deg: float = 0.0
    blur_sigma_px: float = 0.0
    noise_std: float = 0.0
    brightness_flicker: float = 0.0
    jpeg_quality: int | None = None
    seed: int = 0

    def __post_init__(self) -> None:
        if self.width_px < 16 or self.height_px < 16:
            raise ValueError(
                f"video size must be at least 16 x 16 pixels, got {self.width_px} x {self.height_px}"
            )
        if not self.fps > 0 or not self.view_half_size_m > 0:
            raise ValueError(f"fps and view_half_size_m must be > 0, got {self.fps}, {self.view_half_size_m}")
        if not 0 <= abs(self.tilt_deg) < 60:
            raise ValueError(f"tilt_deg must be within (-60, 60) degrees, got {self.tilt_deg}")
        if self.blur_sigma_px < 0 or self.noise_std < 0 or not 0 <= self.brightness_flicker < 0.5:
            raise ValueError("blur_sigma_px and noise_std must be >= 0 and brightness_flicker in [0, 0.5)")
        if self.jpeg_quality is not None and not 1 <= self.jpeg_quality <= 100:
            raise ValueError(f"jpeg_quality must be in 1..100 or None, got {self.jpeg_quality}")


@dataclass(frozen=True)
class RenderedVideo:
    """The files :func:`render_episode` wrote.

    Args:
        video: The mp4 file.
        calibration: The calibration JSON (pixel/world pairs).
        ground_truth: The ground-truth CSV at video frames.
        world_to_image: ``(3, 3)`` the homography used, world metres to pixels.
        n_frames: Number of video frames.
    """

    video: Path
    calibration: Path
    ground_truth: Path
    world_to_image: np.ndarray
    n_frames: int


def robot_colours(n: int, distinct: bool = True) -> np.ndarray:
    """``(n, 3)`` uint8 BGR colours: saturated hues evenly spaced, half bright and half dark, or one colour.

    Up to 24 robots every two colours differ by at least 60 grey levels (Euclidean, BGR).
    """
    if not distinct:
        return np.tile(np.array(SAME_COLOUR_BGR, np.uint8), (n, 1))
    hues = max(1, -(-n // 2))
    colours = []
    for i in range(n):
        value = 0.85 if i < hues else 0.5
        r, g, b = colorsys.hsv_to_rgb((i % hues) / hues, 1.0, value)
        colours.append((round(255 * b), round(255 * g), round(255 * r)))
    return np.array(colours, np.uint8)


def world_to_image_homography(config: RenderConfig) -> np.ndarray:
    """``(3, 3)`` homography from world metres to video pixels for ``config``'s view and tilt."""
    w, h, half = config.width_px, config.height_px, config.view_half_size_m
    scale = min(w, h) / (2 * half)
    # Top-down: x to the right, y up, the view centred in the frame; pixel centres at integers.
    top_down = np.array([[scale, 0, w / 2 - 0.5], [0, -scale, h / 2 - 0.5], [0, 0, 1]], np.float64)
    if config.tilt_deg == 0:
        return top_down
    # A camera rotated about its horizontal axis sees the top-down image through K R K^-1.
    focal = float(max(w, h))
    k = np.array([[focal, 0, w / 2], [0, focal, h / 2], [0, 0, 1]])
    angle = np.deg2rad(config.tilt_deg)
    rotation = np.array([[1, 0, 0], [0, np.cos(angle), -np.sin(angle)], [0, np.sin(angle), np.cos(angle)]])
    tilted = k @ rotation @ np.linalg.inv(k) @ top_down
    # Scale and centre the tilted view back into the frame.
    corners = np.array([[-half, -half], [half, -half], [half, half], [-half, half]])
    projected = apply_homography(tilted, corners)
    low, high = projected.min(axis=0), projected.max(axis=0)
    fit = min(w / (high[0] - low[0]), h / (high[1] - low[1]))
    centre = (low + high) / 2
    fit_matrix = np.array(
        [[fit, 0, w / 2 - 0.5 - fit * centre[0]], [0, fit, h / 2 - 0.5 - fit * centre[1]], [0, 0, 1]]
    )
    return fit_matrix @ tilted


def render_episode(
    episode: Episode,
    video_path: str | Path,
    config: RenderConfig | None = None,
    physics: Physics | None = None,
    progress: bool = False,
) -> RenderedVideo:
    """Draw ``episode`` as an mp4, with ``<stem>.calibration.json`` and ``<stem>.ground_truth.csv`` beside it.

    Args:
        episode: The trajectories to draw, sampled at ``physics.dt_s``.
        video_path: The mp4 file to write.
        config: Drawing and test conditions.
        physics: Gives the sampling period and the robot radius.
        progress: Show a tqdm bar.
    """
    config = config or RenderConfig()
    physics = physics or Physics()
    video_path = Path(video_path)
    video_path.parent.mkdir(parents=True, exist_ok=True)
    positions = video_frame_positions(episode.states[..., :2], physics.dt_s, config.fps)
    world_to_image = world_to_image_homography(config)
    top_down = world_to_image_homography(
        RenderConfig(config.width_px, config.height_px, view_half_size_m=config.view_half_size_m)
    )
    warp = world_to_image @ np.linalg.inv(top_down) if config.tilt_deg else None
    scale = top_down[0, 0]
    floor = _floor(episode, config, physics, top_down, scale)
    colours = robot_colours(episode.n_robots, config.distinct_colours)
    radius = round(physics.robot_radius_m * scale * _SUBPIXEL)
    rng = np.random.default_rng(config.seed)
    size = (config.width_px, config.height_px)
    writer = cv2.VideoWriter(str(video_path), cv2.VideoWriter_fourcc(*"mp4v"), config.fps, size)
    if not writer.isOpened():
        raise OSError(f"OpenCV cannot write mp4 video to {video_path}")
    try:
        for frame_positions in tqdm(positions, desc="rendering", disable=not progress):
            image = floor.copy()
            centres = np.round(apply_homography(top_down, frame_positions) * _SUBPIXEL).astype(np.int64)
            for (u, v), colour in zip(centres, colours, strict=True):
                cv2.circle(image, (int(u), int(v)), radius, colour.tolist(), -1, cv2.LINE_AA, _SUBPIXEL_BITS)
            writer.write(_degrade(image, config, warp, rng))
    finally:
        writer.release()

    stem = video_path.with_suffix("")
    grid = np.linspace(-physics.arena_half_size_m, physics.arena_half_size_m, 3)
    world_points = np.array([[x, y] for y in grid for x in grid])
    calibration = write_calibration(
        stem.with_name(stem.name + ".calibration.json"),
        apply_homography(world_to_image, world_points),
        world_points,
    )
    ground_truth = stem.with_name(stem.name + ".ground_truth.csv")
    write_ground_truth(ground_truth, positions)
    return RenderedVideo(video_path, calibration, ground_truth, world_to_image, len(positions))


def video_frame_positions(positions: np.ndarray, dt_s: float, fps: float) -> np.ndarray:
    """``(F, n, 2)`` positions at video frames ``j / fps`` from ``(K+1, n, 2)`` sampled every ``dt_s``."""
    duration = (positions.shape[0] - 1) * dt_s
    times = np.arange(int(np.floor(duration * fps + 1e-9)) + 1) / fps
    steps = times / dt_s
    low = np.minimum(np.floor(steps).astype(np.int64), positions.shape[0] - 2)
    frac = (steps - low)[:, None, None]
    return (1 - frac) * positions[low] + frac * positions[low + 1]


def write_ground_truth(path: str | Path, positions: np.ndarray) -> Path:
    """Write ``(F, n, 2)`` positions as the CSV ``frame, robot_id, x_m, y_m``."""
    frames, n = positions.shape[:2]
    table = pd.DataFrame(
        {
            "frame": np.repeat(np.arange(frames), n),
            "robot_id": np.tile(np.arange(n), frames),
            "x_m": positions[..., 0].reshape(-1),
            "y_m": positions[..., 1].reshape(-1),
        }
    )
    table.to_csv(path, index=False, float_format="%.6f")
    return Path(path)


def _floor(
    episode: Episode, config: RenderConfig, physics: Physics, top_down: np.ndarray, scale: float
) -> np.ndarray:
    """The static scene in the top-down frame: floor, walls and goal rings."""
    image = np.full((config.height_px, config.width_px, 3), FLOOR_BGR, np.uint8)
    if config.draw_walls and episode.geometry.size:
        gap_x, wall_y, gap_width, thickness = (float(g) for g in episode.geometry)
        half = config.view_half_size_m
        for x0, x1 in ((-half, gap_x - gap_width / 2), (gap_x + gap_width / 2, half)):
            corners = np.array(
                [
                    [x0, wall_y - thickness / 2],
                    [x1, wall_y - thickness / 2],
                    [x1, wall_y + thickness / 2],
                    [x0, wall_y + thickness / 2],
                ]
            )
            polygon = np.round(apply_homography(top_down, corners) * _SUBPIXEL).astype(np.int32)
            cv2.fillPoly(image, [polygon], WALL_BGR, cv2.LINE_AA, _SUBPIXEL_BITS)
    if config.draw_goals:
        ring = round(0.5 * physics.robot_radius_m * scale * _SUBPIXEL)
        for u, v in np.round(apply_homography(top_down, episode.goals) * _SUBPIXEL).astype(np.int64):
            cv2.circle(image, (int(u), int(v)), ring, GOAL_BGR, 1, cv2.LINE_AA, _SUBPIXEL_BITS)
    return image


def _degrade(
    image: np.ndarray, config: RenderConfig, warp: np.ndarray | None, rng: np.random.Generator
) -> np.ndarray:
    if warp is not None:
        image = cv2.warpPerspective(
            image, warp, (config.width_px, config.height_px), flags=cv2.INTER_LINEAR, borderValue=FLOOR_BGR
        )
    if config.blur_sigma_px > 0:
        image = cv2.GaussianBlur(image, (0, 0), config.blur_sigma_px)
    if config.brightness_flicker > 0 or config.noise_std > 0:
        gain = 1 + config.brightness_flicker * rng.uniform(-1, 1)
        noisy = image.astype(np.float32) * gain
        if config.noise_std > 0:
            noisy += rng.standard_normal(image.shape, dtype=np.float32) * config.noise_std
        image = np.clip(noisy, 0, 255).astype(np.uint8)
    if config.jpeg_quality is not None:
        ok, encoded = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, config.jpeg_quality])
        image = cv2.imdecode(encoded, cv2.IMREAD_COLOR)
    return image
